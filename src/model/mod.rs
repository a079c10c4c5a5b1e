//! Scene models: the ONNX contract between trainer and server ([`Contract`]), the runtime behind a small
//! backend interface ([`InferenceBackend`], with tract as [`TractBackend`]), and the preprocessing that turns a
//! decoded photo into the network's input ([`preprocess`]).
//!
//! [`SceneModel::from_onnx_bytes`] is the one way a model enters the server: parse, check the contract, build
//! a plan at the contract's fixed input size, run a warm-up inference and check its output shape.

mod contract;
mod preprocess;
mod runtime;

pub use contract::{CONTRACT_FORMAT, CONTRACT_KEY, Contract, InputSpec, OutputSpec};
pub use preprocess::{ModelInput, preprocess};
pub use runtime::{InferenceBackend, SceneModel, TractBackend, set_inference_threads};
