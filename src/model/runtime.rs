//! The model runtime: a small backend interface ([`InferenceBackend`]) and its default implementation on
//! tract-onnx ([`TractBackend`]), one optimized plan per scene at the contract's fixed input shape (symbolic
//! shapes run 2-3x slower in tract 0.23; stack-notes.md).

use std::sync::Arc;

use tract_onnx::pb::ModelProto;
use tract_onnx::prelude::{Framework, InferenceModelExt, Tensor, TypedSimplePlan, tract_ndarray, tvec};

use super::Contract;
use super::contract::CONTRACT_KEY;
use crate::Error;

/// Longest runtime error message kept (tract's error chains can be long).
const MAX_MESSAGE_CHARS: usize = 600;

/// Runs one scene's network on a preprocessed input.
pub trait InferenceBackend: Send + Sync {
    /// Short name for logs and metrics (`tract`).
    fn name(&self) -> &'static str;
    /// `input_b1hw` has the contract's input shape; returns the `1 x 3 x rows x cols` output, row-major.
    fn run(&self, input_b1hw: &[f32]) -> Result<Vec<f32>, Error>;
}

fn short(error: impl std::fmt::Display) -> String {
    let message = error.to_string();
    if message.chars().count() <= MAX_MESSAGE_CHARS {
        return message;
    }
    message.chars().take(MAX_MESSAGE_CHARS).chain("...".chars()).collect()
}

/// Sets the number of threads tract's matrix products use, process-wide (1 = single-threaded). The server
/// runs several queries at once, so this multiplies with its worker count.
pub fn set_inference_threads(threads: usize) {
    use tract_linalg::multithread::{Executor, set_default_executor};
    set_default_executor(if threads > 1 { Executor::multithread(threads) } else { Executor::SingleThread });
}

/// tract-onnx with one optimized plan at a fixed input shape.
pub struct TractBackend {
    plan: Arc<TypedSimplePlan>,
    input_shape: [usize; 4],
    output_shape: Vec<usize>,
}

impl TractBackend {
    /// Builds the plan for `proto` at the contract's input shape.
    pub fn new(proto: &ModelProto, contract: &Contract) -> Result<Self, Error> {
        let input_shape = [1, contract.input.channels, contract.input.height, contract.input.width];
        let invalid = |stage: &str, e: tract_onnx::prelude::TractError| {
            Error::InvalidModel(format!("{stage}: {}", short(format!("{e:#}"))))
        };
        let model = tract_onnx::onnx()
            .model_for_proto_model(proto)
            .map_err(|e| invalid("cannot translate graph", e))?;
        let inputs = model.input_outlets().map_err(|e| invalid("inputs", e))?.len();
        let outputs = model.output_outlets().map_err(|e| invalid("outputs", e))?.len();
        if inputs != 1 || outputs != 1 {
            return Err(Error::InvalidModel(format!(
                "graph has {inputs} inputs and {outputs} outputs, expected 1 and 1"
            )));
        }
        use tract_onnx::prelude::{DatumExt, InferenceFact, IntoRunnable};
        let fact: InferenceFact = f32::fact(input_shape).into();
        let plan = model
            .with_input_fact(0, fact)
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable())
            .map_err(|e| invalid("cannot build a plan at the contract's input size", e))?;
        Ok(Self { plan, input_shape, output_shape: contract.output.shape.clone() })
    }
}

impl InferenceBackend for TractBackend {
    fn name(&self) -> &'static str {
        "tract"
    }

    fn run(&self, input_b1hw: &[f32]) -> Result<Vec<f32>, Error> {
        let input =
            tract_ndarray::Array4::from_shape_vec(self.input_shape, input_b1hw.to_vec()).map_err(|e| {
                Error::Inference(format!("input does not have shape {:?}: {e}", self.input_shape))
            })?;
        let outputs =
            self.plan.run(tvec!(Tensor::from(input).into())).map_err(|e| Error::Inference(short(e)))?;
        let view = outputs[0].to_plain_array_view::<f32>().map_err(|e| Error::Inference(short(e)))?;
        if view.shape() != self.output_shape.as_slice() {
            return Err(Error::Inference(format!(
                "output has shape {:?}, the contract says {:?}",
                view.shape(),
                self.output_shape
            )));
        }
        Ok(view.iter().copied().collect())
    }
}

/// A scene's network and its contract, ready to serve.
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

impl SceneModel {
    /// Parses an ONNX file, checks its contract, builds the plan and runs a warm-up inference whose output
    /// must have the contract's shape. Everything a registration must check happens here.
    pub fn from_onnx_bytes(bytes: &[u8]) -> Result<Self, Error> {
        let proto = tract_onnx::onnx()
            .proto_model_for_read(&mut &bytes[..])
            .map_err(|e| Error::InvalidModel(format!("not an ONNX model: {}", short(e))))?;
        let json = proto
            .metadata_props
            .iter()
            .find(|p| p.key == CONTRACT_KEY)
            .map(|p| p.value.as_str())
            .ok_or_else(|| {
                Error::InvalidContract(format!("no {CONTRACT_KEY:?} metadata; not an ascore scene model"))
            })?;
        let contract = Contract::from_json(json)?;
        let backend = TractBackend::new(&proto, &contract)?;
        let model = Self { contract, backend: Box::new(backend) };
        model.warm_up()?;
        Ok(model)
    }

    /// Runs the network on a mid-grey input; the backend checks the output's shape, this its finiteness.
    fn warm_up(&self) -> Result<(), Error> {
        let input = &self.contract.input;
        let grey = vec![0.0_f32; input.height * input.width * input.channels];
        let output =
            self.backend.run(&grey).map_err(|e| Error::InvalidModel(format!("warm-up inference: {e}")))?;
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
        self.backend.run(input_b1hw)
    }
}
