//! The loaded scenes: a map from id to `Arc<Scene>` behind a short-held lock.
//!
//! Registration builds the model (parse, contract, plan, warm-up) with no lock held, then persists the file and
//! swaps the map entry under one write lock, so the directory and the map agree and a failed upload changes
//! neither. Queries clone the `Arc` and finish on the model they started with.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{SystemTime, UNIX_EPOCH};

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

impl SceneInfo {
    /// `loaded_at` as an RFC 3339 UTC timestamp with seconds.
    pub fn loaded_at_rfc3339(&self) -> String {
        rfc3339(self.loaded_at)
    }
}

/// RFC 3339 UTC timestamp with seconds (civil-from-days, Howard Hinnant's algorithm).
fn rfc3339(time: SystemTime) -> String {
    let secs = time.duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem % 3600 / 60, rem % 60)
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn rfc3339_matches_known_instants() {
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(UNIX_EPOCH + Duration::from_secs(951_782_400)), "2000-02-29T00:00:00Z");
        assert_eq!(rfc3339(UNIX_EPOCH + Duration::from_secs(1_796_000_000)), "2026-11-30T00:53:20Z");
    }
}
