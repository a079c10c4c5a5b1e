//! Scene models, dense and sparse: the ONNX contract between trainer and server ([`Contract`]), the runtimes behind one backend
//! interface ([`InferenceBackend`]: tract by default, ONNX Runtime with the `ort` feature), and the preprocessing
//! that turns a decoded photo into the network's input ([`preprocess`]).
//!
//! [`SceneModel::from_onnx_bytes`] is the one way a model enters the server: parse, check the contract, build
//! the plans at the contract's fixed shapes (one for a dense scene; for a sparse one, the image graph and the
//! head), run a warm-up inference and check the output shapes.

mod backend;
mod contract;
mod graph;
mod keypoints;
#[cfg(feature = "ort")]
mod onnxruntime;
mod preprocess;
mod runtime;
mod tract;

pub use backend::{
    BackendKind, BackendOptions, Device, GraphSpec, InferenceBackend, build_backend, set_inference_threads,
};
pub use contract::{
    CONTRACT_FORMAT, CONTRACT_KEY, Contract, DetectorSpec, EncoderNotice, FeaturesSpec, HeadSpec, InputSpec,
    MappingCameras, OutputSpec, SparseSpec,
};
pub use graph::cut;
pub use keypoints::{sample_bilinear, select_keypoints};
pub use preprocess::{ModelInput, preprocess};
pub use runtime::{Correspondences, SceneModel, dense_graph, read_onnx};
pub use tract::{NodeProfile, OpProfile, Profile, TractBackend};
