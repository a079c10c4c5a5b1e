//! Scenes: validated ids ([`SceneId`]), the files on disk ([`SceneStore`]), the loaded models that queries
//! use ([`SceneRegistry`]) and the demo scenes bundled with the binary ([`bundled`]).
//!
//! A scene is one ONNX file `<id>.onnx` in the scene directory, with its contract embedded. Registration builds
//! and warms the model off any lock, persists the file atomically, then swaps the registry's `Arc`: queries that
//! hold the old `Arc` finish on the old model.

pub mod bundled;
mod id;
mod registry;
mod store;

pub use id::SceneId;
pub use registry::{Scene, SceneInfo, SceneRegistry};
pub use store::SceneStore;
