//! A scene's network ready to serve: [`SceneModel::from_onnx_bytes`] parses the file, checks its contract, builds
//! the backend's plan at the contract's fixed shapes and runs a warm-up inference.

use tract_onnx::prelude::Framework;

use super::Contract;
use super::backend::{BackendOptions, GraphSpec, InferenceBackend, build_backend, short};
use super::contract::CONTRACT_KEY;
use crate::Error;

/// A scene's network and its contract.
pub struct SceneModel {
    /// The validated contract.
    pub contract: Contract,
    backend: Box<dyn InferenceBackend>,
}

impl std::fmt::Debug for SceneModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneModel")
            .field("backend", &self.backend.name())
            .field("contract", &self.contract)
            .finish()
    }
}

/// The dense graph: the image in, the scene coordinates out.
pub fn dense_graph(contract: &Contract) -> GraphSpec {
    let input = &contract.input;
    GraphSpec {
        input: (input.name.clone(), vec![1, input.channels, input.height, input.width]),
        outputs: vec![(contract.output.name.clone(), contract.output.shape.clone())],
    }
}

/// Parses an ONNX file and reads its contract.
pub fn read_onnx(bytes: &[u8]) -> Result<(tract_onnx::pb::ModelProto, Contract), Error> {
    let proto = tract_onnx::onnx()
        .proto_model_for_read(&mut &bytes[..])
        .map_err(|e| Error::InvalidModel(format!("not an ONNX model: {}", short(e))))?;
    let json =
        proto.metadata_props.iter().find(|p| p.key == CONTRACT_KEY).map(|p| p.value.as_str()).ok_or_else(
            || Error::InvalidContract(format!("no {CONTRACT_KEY:?} metadata; not an ascore scene model")),
        )?;
    let contract = Contract::from_json(json)?;
    Ok((proto, contract))
}

impl SceneModel {
    /// Parses an ONNX file, checks its contract, builds the plan with the backend `options` choose and runs a
    /// warm-up inference whose output must have the contract's shape. Everything a registration must check
    /// happens here.
    pub fn from_onnx_bytes(bytes: &[u8], options: &BackendOptions) -> Result<Self, Error> {
        let (proto, contract) = read_onnx(bytes)?;
        let backend = build_backend(&proto, &dense_graph(&contract), options)?;
        let model = Self { contract, backend };
        model.warm_up()?;
        Ok(model)
    }

    /// Runs the network on a mid-grey input; the backend checks the output's shape, this its finiteness.
    fn warm_up(&self) -> Result<(), Error> {
        let input = &self.contract.input;
        let grey = vec![0.0_f32; input.height * input.width * input.channels];
        let output = self.infer(&grey).map_err(|e| Error::InvalidModel(format!("warm-up inference: {e}")))?;
        if !output.iter().all(|v| v.is_finite()) {
            return Err(Error::InvalidModel("warm-up inference gave non-finite scene coordinates".into()));
        }
        Ok(())
    }

    /// The backend's name.
    pub fn backend_name(&self) -> &'static str {
        self.backend.name()
    }

    /// Runs the network: `input_b1hw` in the contract's input shape; returns `coords_b3hw` (metres, world frame).
    pub fn infer(&self, input_b1hw: &[f32]) -> Result<Vec<f32>, Error> {
        let mut outputs = self.backend.run(input_b1hw)?;
        outputs.pop().ok_or_else(|| Error::Inference("the backend returned no output".into()))
    }
}
