//! A scene's network ready to serve: [`SceneModel::from_onnx_bytes`] parses the file, checks its contract, builds
//! the backend's plans at the contract's fixed shapes and runs a warm-up inference; [`SceneModel::correspondences`]
//! turns a preprocessed image into 2D-3D correspondences for either mode.

use nalgebra::{Vector2, Vector3};
use tract_onnx::prelude::Framework;

use super::Contract;
use super::backend::{BackendOptions, GraphSpec, InferenceBackend, build_backend, short};
use super::contract::{CONTRACT_KEY, SparseSpec};
use super::graph::cut;
use super::keypoints::{sample_bilinear, select_keypoints};
use crate::Error;

/// The plans of one scene.
enum Network {
    /// Image -> scene coordinates per cell.
    Dense(Box<dyn InferenceBackend>),
    /// Image -> (keypoint scores, descriptor map); descriptors at the keypoints -> scene coordinates.
    Sparse { image: Box<dyn InferenceBackend>, head: Box<dyn InferenceBackend> },
}

/// A scene's network and its contract.
pub struct SceneModel {
    /// The validated contract.
    pub contract: Contract,
    network: Network,
}

impl std::fmt::Debug for SceneModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneModel")
            .field("backend", &self.backend_name())
            .field("contract", &self.contract)
            .finish()
    }
}

/// 2D-3D correspondences from one image, in the model input's pixels and the world frame (metres).
#[derive(Debug, Clone, Default)]
pub struct Correspondences {
    /// Pixel positions in the resized input image.
    pub pixels: Vec<Vector2<f64>>,
    /// Their scene coordinates.
    pub points_world: Vec<Vector3<f64>>,
}

impl Correspondences {
    fn push(&mut self, pixel: Vector2<f64>, point: Vector3<f64>) {
        if point.iter().all(|v| v.is_finite()) {
            self.pixels.push(pixel);
            self.points_world.push(point);
        }
    }
}

/// The sparse image graph: the image in, the detector's scores and the descriptor map out.
fn sparse_image_graph(contract: &Contract, sparse: &SparseSpec) -> GraphSpec {
    let input = &contract.input;
    GraphSpec {
        input: (input.name.clone(), vec![1, input.channels, input.height, input.width]),
        outputs: vec![
            (sparse.detector.output.clone(), vec![1, 1, input.height, input.width]),
            (sparse.features.name.clone(), sparse.features.shape.clone()),
        ],
    }
}

/// The sparse head graph: descriptors in, scene coordinates out.
fn sparse_head_graph(contract: &Contract, sparse: &SparseSpec) -> GraphSpec {
    GraphSpec {
        input: (sparse.head.input.clone(), sparse.head.shape.clone()),
        outputs: vec![(contract.output.name.clone(), contract.output.shape.clone())],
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
    /// Parses an ONNX file, checks its contract, builds the plans with the backend `options` choose and runs a
    /// warm-up inference whose outputs must have the contract's shapes. Everything a registration must check
    /// happens here.
    pub fn from_onnx_bytes(bytes: &[u8], options: &BackendOptions) -> Result<Self, Error> {
        let (proto, contract) = read_onnx(bytes)?;
        let network = match &contract.sparse {
            None => Network::Dense(build_backend(&proto, &dense_graph(&contract), options)?),
            Some(sparse) => {
                let image_spec = sparse_image_graph(&contract, sparse);
                let head_spec = sparse_head_graph(&contract, sparse);
                let outputs: Vec<&str> = image_spec.outputs.iter().map(|(n, _)| n.as_str()).collect();
                let image_proto = cut(&proto, &image_spec.input.0, &outputs)?;
                let head_proto = cut(&proto, &head_spec.input.0, &[head_spec.outputs[0].0.as_str()])?;
                Network::Sparse {
                    image: build_backend(&image_proto, &image_spec, options)?,
                    head: build_backend(&head_proto, &head_spec, options)?,
                }
            }
        };
        let model = Self { contract, network };
        model.warm_up()?;
        Ok(model)
    }

    /// Runs every plan on a mid-grey input (and, for a sparse scene, the head on zero descriptors); the backends
    /// check the output shapes, this their finiteness.
    fn warm_up(&self) -> Result<(), Error> {
        let input = &self.contract.input;
        let grey = vec![0.0_f32; input.height * input.width * input.channels];
        let warm = |e: Error| Error::InvalidModel(format!("warm-up inference: {e}"));
        let outputs = match &self.network {
            Network::Dense(backend) => backend.run(&grey).map_err(warm)?,
            Network::Sparse { image, head } => {
                let mut outputs = image.run(&grey).map_err(warm)?;
                let zeros = vec![0.0_f32; head_input_len(&self.contract)];
                outputs.extend(head.run(&zeros).map_err(warm)?);
                outputs
            }
        };
        if !outputs.iter().flatten().all(|v| v.is_finite()) {
            return Err(Error::InvalidModel("warm-up inference gave non-finite outputs".into()));
        }
        Ok(())
    }

    /// The backend's name.
    pub fn backend_name(&self) -> &'static str {
        match &self.network {
            Network::Dense(backend) => backend.name(),
            Network::Sparse { image, .. } => image.name(),
        }
    }

    /// Runs a dense network: `input_b1hw` in the contract's input shape; returns `coords_b3hw` (metres, world
    /// frame). A sparse scene has no per-cell output: use [`SceneModel::correspondences`].
    pub fn infer(&self, input_b1hw: &[f32]) -> Result<Vec<f32>, Error> {
        let Network::Dense(backend) = &self.network else {
            return Err(Error::Inference("a sparse scene has no per-cell coordinates".into()));
        };
        let mut outputs = backend.run(input_b1hw)?;
        outputs.pop().ok_or_else(|| Error::Inference("the backend returned no output".into()))
    }

    /// The 2D-3D correspondences of one preprocessed image. Dense: every cell centre (8j + 4, 8i + 4) with its
    /// coordinate. Sparse: the detector's keypoints (score order), their descriptors sampled bilinearly from the
    /// descriptor map, and the head's coordinates for them. Non-finite coordinates are dropped.
    pub fn correspondences(&self, input_b1hw: &[f32]) -> Result<Correspondences, Error> {
        let contract = &self.contract;
        let (rows, cols) = contract.cells_hw();
        let stride = contract.stride;
        let mut found = Correspondences::default();
        match (&self.network, &contract.sparse) {
            (Network::Sparse { image, head }, Some(sparse)) => {
                let mut outputs = image.run(input_b1hw)?.into_iter();
                let (Some(scores_hw), Some(features_dhw)) = (outputs.next(), outputs.next()) else {
                    return Err(Error::Inference("the image graph returned too few outputs".into()));
                };
                let keypoints =
                    select_keypoints(&scores_hw, contract.input.width, sparse.detector.max_keypoints);
                let dim = sparse.descriptor_dim();
                let mut descriptors = sample_bilinear(&features_dhw, dim, rows, cols, stride, &keypoints);
                // The head's batch is fixed at max_keypoints: unused rows are zeros, their outputs ignored.
                descriptors.resize(head_input_len(contract), 0.0);
                let coords_n3 = head
                    .run(&descriptors)?
                    .pop()
                    .ok_or_else(|| Error::Inference("the head returned no output".into()))?;
                for (n, [x, y]) in keypoints.iter().enumerate() {
                    let point = Vector3::new(coords_n3[3 * n], coords_n3[3 * n + 1], coords_n3[3 * n + 2]);
                    found.push(Vector2::new(f64::from(*x), f64::from(*y)), point.cast());
                }
            }
            _ => {
                let coords_b3hw = self.infer(input_b1hw)?;
                let cells = rows * cols;
                for i in 0..rows {
                    for j in 0..cols {
                        let k = i * cols + j;
                        let point =
                            Vector3::new(coords_b3hw[k], coords_b3hw[cells + k], coords_b3hw[2 * cells + k]);
                        // Cell (i, j) is input pixel (8j + 4, 8i + 4), the trainer's convention.
                        let pixel =
                            Vector2::new((j * stride + stride / 2) as f64, (i * stride + stride / 2) as f64);
                        found.push(pixel, point.cast());
                    }
                }
            }
        }
        Ok(found)
    }

    /// The detector's keypoints of one preprocessed image, `[x, y]` in input pixels, in score order (empty for a
    /// dense scene).
    pub fn keypoints(&self, input_b1hw: &[f32]) -> Result<Vec<[f32; 2]>, Error> {
        let (Network::Sparse { image, .. }, Some(sparse)) = (&self.network, &self.contract.sparse) else {
            return Ok(Vec::new());
        };
        let scores_hw = image.run(input_b1hw)?.into_iter().next().unwrap_or_default();
        Ok(select_keypoints(&scores_hw, self.contract.input.width, sparse.detector.max_keypoints))
    }
}

fn head_input_len(contract: &Contract) -> usize {
    contract.sparse.as_ref().map_or(0, |s| s.head.shape.iter().product())
}
