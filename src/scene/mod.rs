//! Scenes: validated ids ([`SceneId`]), the files on disk ([`SceneStore`]), the registered scenes with the
//! models that queries use, loaded within a memory budget ([`SceneRegistry`], [`LoadBudget`]), and the demo scenes
//! bundled with the binary ([`bundled`]).
//!
//! A scene is one ONNX file `<id>.onnx` in the scene directory, with its contract embedded. Registration builds
//! and warms the model off any lock, persists the file atomically, then swaps the registry's `Arc`: queries that
//! hold the old `Arc` finish on the old model.

pub mod bundled;
mod id;
mod registry;
mod store;

pub use id::SceneId;
pub(crate) use registry::rfc3339;
pub use registry::{
    LoadBudget, LoadReport, Scene, SceneEntry, SceneInfo, SceneRegistry, SceneState, SyncReport,
};
pub use store::{FileStamp, SceneStore};
