//! The loaded scenes: a map from id to `Arc<Scene>` behind a short-held lock.
//!
//! Registration builds the model (parse, contract, plan, warm-up) with no lock held, then persists the file and
//! swaps the map entry under one write lock, so the directory and the map agree and a failed upload changes
//! neither. Queries clone the `Arc` and finish on the model they started with.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, RwLock};
use std::time::SystemTime;

use sha2::{Digest, Sha256};

use super::{SceneId, SceneStore};
use crate::Error;
use crate::model::{BackendOptions, SceneModel};

/// What is known about a registered scene besides its model.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneInfo {
    /// Size of the ONNX file in bytes.
    pub size_bytes: u64,
    /// SHA-256 of the ONNX file, lowercase hex.
    pub sha256: String,
    /// When this model was loaded.
    pub loaded_at: SystemTime,
}

/// A registered scene.
#[derive(Debug)]
pub struct Scene {
    /// Its id.
    pub id: SceneId,
    /// The model that answers its queries.
    pub model: SceneModel,
    /// File facts.
    pub info: SceneInfo,
}

impl Scene {
    /// Builds a scene from the bytes of an ONNX file (see [`SceneModel::from_onnx_bytes`]).
    pub fn from_onnx_bytes(id: SceneId, bytes: &[u8], options: &BackendOptions) -> Result<Self, Error> {
        let model = SceneModel::from_onnx_bytes(bytes, options)?;
        let sha256 = Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect();
        let info = SceneInfo { size_bytes: bytes.len() as u64, sha256, loaded_at: SystemTime::now() };
        Ok(Self { id, model, info })
    }
}

/// The registered scenes and their store.
#[derive(Debug)]
pub struct SceneRegistry {
    store: SceneStore,
    backend: BackendOptions,
    scenes: RwLock<BTreeMap<SceneId, Arc<Scene>>>,
    /// Serialises persist-and-swap (and delete) so that file and map change together.
    writes: Mutex<()>,
}

fn poisoned<T>(_: T) -> Error {
    Error::Internal("scene registry lock poisoned by a panic".into())
}

impl SceneRegistry {
    /// Opens the store and loads every scene file in it. A file that does not load is reported in the second
    /// value and skipped (it stays on disk for an operator to inspect).
    pub fn open(store: SceneStore, backend: BackendOptions) -> Result<(Self, Vec<(SceneId, Error)>), Error> {
        let mut scenes = BTreeMap::new();
        let mut failures = Vec::new();
        for id in store.list()? {
            match store.read(&id).and_then(|bytes| Scene::from_onnx_bytes(id.clone(), &bytes, &backend)) {
                Ok(scene) => {
                    scenes.insert(id, Arc::new(scene));
                }
                Err(error) => failures.push((id, error)),
            }
        }
        let registry = Self { store, backend, scenes: RwLock::new(scenes), writes: Mutex::new(()) };
        Ok((registry, failures))
    }

    /// The store.
    pub fn store(&self) -> &SceneStore {
        &self.store
    }

    /// The scene registered as `id`.
    pub fn get(&self, id: &SceneId) -> Result<Arc<Scene>, Error> {
        let scenes = self.scenes.read().map_err(poisoned)?;
        scenes.get(id).cloned().ok_or_else(|| Error::SceneNotFound(id.to_string()))
    }

    /// All registered scenes, by id.
    pub fn list(&self) -> Result<Vec<Arc<Scene>>, Error> {
        Ok(self.scenes.read().map_err(poisoned)?.values().cloned().collect())
    }

    /// Number of registered scenes.
    pub fn len(&self) -> usize {
        self.scenes.read().map(|s| s.len()).unwrap_or(0)
    }

    /// Whether no scene is registered.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Builds the scene from `bytes` (blocking: plan building and warm-up take up to seconds), then persists
    /// it and swaps it in. Returns the scene and whether it replaced one. On error nothing changes.
    pub fn register(&self, id: SceneId, bytes: &[u8]) -> Result<(Arc<Scene>, bool), Error> {
        let scene = Arc::new(Scene::from_onnx_bytes(id.clone(), bytes, &self.backend)?);
        let _write = self.writes.lock().map_err(poisoned)?;
        self.store.write(&id, bytes)?;
        let replaced = self.scenes.write().map_err(poisoned)?.insert(id, scene.clone()).is_some();
        Ok((scene, replaced))
    }

    /// Removes a scene from the map and the directory.
    pub fn remove(&self, id: &SceneId) -> Result<(), Error> {
        let _write = self.writes.lock().map_err(poisoned)?;
        let in_map = self.scenes.read().map_err(poisoned)?.contains_key(id);
        if !in_map {
            return Err(Error::SceneNotFound(id.to_string()));
        }
        self.store.remove(id)?;
        self.scenes.write().map_err(poisoned)?.remove(id);
        Ok(())
    }
}
