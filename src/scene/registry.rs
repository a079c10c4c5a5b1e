//! The registered scenes: every scene file of the store, each with its contract and, when loaded, its model,
//! behind a short-held lock.
//!
//! Registration builds the model (parse, contract, plan, warm-up) with no lock held, then persists the file and
//! swaps the entry under one write lock, so the directory and the registry agree and a failed upload changes
//! neither. Queries clone the model's `Arc` and finish on the model they started with.
//!
//! Memory budget (issue 15, [`LoadBudget`]): with a bound on loaded scenes or on their file bytes, scenes load at
//! start while they fit, the others on their first query ([`SceneRegistry::model`], blocking: run it on a compute
//! worker), and the least recently used loaded scenes are evicted to make room. An evicted scene keeps its entry
//! (contract and file facts) and reloads on its next query; its memory is freed when the last query holding it
//! finishes.
//!
//! A store shared with other servers (issue 15): [`SceneRegistry::sync`] compares the store's file stamps with the
//! registered ones and adds, replaces or drops what another server wrote or removed, building each new model off
//! the lock as an upload does, so queries in flight finish on the model they started with.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use sha2::{Digest, Sha256};

use super::store::FileStamp;
use super::{SceneId, SceneStore};
use crate::Error;
use crate::model::{BackendKind, BackendOptions, Contract, SceneModel, read_onnx};

/// Facts of a scene file.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneInfo {
    /// Size of the ONNX file in bytes.
    pub size_bytes: u64,
    /// SHA-256 of the ONNX file, lowercase hex.
    pub sha256: String,
}

impl SceneInfo {
    fn of(bytes: &[u8]) -> Self {
        let sha256 = Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect();
        Self { size_bytes: bytes.len() as u64, sha256 }
    }
}

/// RFC 3339 UTC timestamp with seconds (civil-from-days, Howard Hinnant's algorithm).
pub(crate) fn rfc3339(time: SystemTime) -> String {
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

/// A loaded scene: what a query runs on.
#[derive(Debug)]
pub struct Scene {
    /// Its id.
    pub id: SceneId,
    /// The model that answers its queries.
    pub model: SceneModel,
    /// File facts.
    pub info: SceneInfo,
    /// When this model was loaded.
    pub loaded_at: SystemTime,
    /// Declared last, so dropped after the model: hands its memory back (see [`release_freed_memory`]).
    _release: ReleaseOnDrop,
}

impl Scene {
    /// Builds a scene from the bytes of an ONNX file (see [`SceneModel::from_onnx_bytes`]).
    pub fn from_onnx_bytes(id: SceneId, bytes: &[u8], options: &BackendOptions) -> Result<Self, Error> {
        let model = SceneModel::from_onnx_bytes(bytes, options)?;
        Ok(Self {
            id,
            model,
            info: SceneInfo::of(bytes),
            loaded_at: SystemTime::now(),
            _release: ReleaseOnDrop,
        })
    }
}

/// Calls [`release_freed_memory`] when dropped: a scene's model is freed when the last query holding it ends
/// (after an eviction, a replacement or a delete), and this runs right after.
#[derive(Debug)]
struct ReleaseOnDrop;

impl Drop for ReleaseOnDrop {
    fn drop(&mut self) {
        release_freed_memory();
    }
}

/// Hands memory freed by dropped models back to the operating system. glibc's allocator keeps freed heap in
/// its arenas, so resident memory stays where it was after a model of tens of MiB is freed (measured: deleting 5
/// of 6 loaded demo scenes freed nothing; `tests/scene_budget.rs`); `malloc_trim(0)` returns the free pages of
/// every arena. Other allocators and platforms need nothing here.
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[allow(unsafe_code)]
    // SAFETY: malloc_trim takes no pointer and only walks the allocator's own free lists, under its locks.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Whether a registered scene's model is in memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneState {
    /// Loaded: queries run at once.
    Loaded,
    /// On the store only (not loaded yet, or evicted): the next query loads it.
    OnStore,
}

impl SceneState {
    /// `loaded` or `on_store`, as the APIs show it.
    pub fn label(self) -> &'static str {
        match self {
            SceneState::Loaded => "loaded",
            SceneState::OnStore => "on_store",
        }
    }
}

/// What the registry knows of a scene, loaded or not: what listings show.
#[derive(Debug, Clone)]
pub struct SceneEntry {
    /// Its id.
    pub id: SceneId,
    /// File facts.
    pub info: SceneInfo,
    /// Its validated contract.
    pub contract: Arc<Contract>,
    /// Runtime that serves (or will serve) it: `tract` or `ort`.
    pub backend: &'static str,
    /// Loaded or on the store only.
    pub state: SceneState,
    /// When its current model was loaded; `None` when it is not loaded.
    pub loaded_at: Option<SystemTime>,
}

impl SceneEntry {
    /// `loaded_at` as an RFC 3339 UTC timestamp with seconds.
    pub fn loaded_at_rfc3339(&self) -> Option<String> {
        self.loaded_at.map(rfc3339)
    }
}

/// Bounds on what is loaded at once; `None` is no bound. Defaults: none (every scene stays loaded).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoadBudget {
    /// Scenes loaded at once (`max_loaded_scenes`).
    pub max_scenes: Option<usize>,
    /// Sum of the loaded scenes' file sizes in bytes (`max_loaded_bytes`): a model holds its weights once, so its
    /// file size is its memory to within the plans' scratch, which depends on the workers, not the scene count.
    pub max_bytes: Option<u64>,
}

impl LoadBudget {
    fn fits(&self, scenes: usize, bytes: u64) -> bool {
        self.max_scenes.is_none_or(|n| scenes <= n) && self.max_bytes.is_none_or(|n| bytes <= n)
    }
}

/// What a query's load of an unloaded scene did (for its metrics and log).
#[derive(Debug, Clone, PartialEq)]
pub struct LoadReport {
    /// Time to read, build and warm the model.
    pub duration: Duration,
    /// Scenes evicted to make room, least recently used first.
    pub evicted: Vec<SceneId>,
}

/// What one [`SceneRegistry::sync`] changed.
#[derive(Debug, Default)]
pub struct SyncReport {
    /// Scenes whose files appeared.
    pub added: Vec<SceneId>,
    /// Scenes whose files were replaced with other bytes.
    pub replaced: Vec<SceneId>,
    /// Scenes whose files were removed.
    pub removed: Vec<SceneId>,
    /// Files that appeared or changed but do not load: left out (a replaced scene's previous model stays
    /// served) and not tried again until the file changes.
    pub rejected: Vec<(SceneId, Error)>,
}

impl SyncReport {
    /// Whether nothing changed.
    pub fn is_empty(&self) -> bool {
        self.added.is_empty()
            && self.replaced.is_empty()
            && self.removed.is_empty()
            && self.rejected.is_empty()
    }
}

#[derive(Debug)]
struct Slot {
    info: SceneInfo,
    contract: Arc<Contract>,
    model: Option<Arc<Scene>>,
    /// The registry's clock at the last query (or load): the eviction order.
    last_used: AtomicU64,
    /// The store's stamp of the file this slot was read from (`None`: unknown, so the next sync rereads it).
    stamp: Option<FileStamp>,
}

/// The registered scenes and their store.
#[derive(Debug)]
pub struct SceneRegistry {
    store: SceneStore,
    backend: BackendOptions,
    budget: LoadBudget,
    slots: RwLock<BTreeMap<SceneId, Slot>>,
    clock: AtomicU64,
    /// Serialises persist-and-swap (and delete) so that file and registry change together.
    writes: Mutex<()>,
    /// Serialises loads on query, so that concurrent queries of an unloaded scene load it once.
    loads: Mutex<()>,
    /// Stamps of files that sync found not to load, so that they are not read again until they change.
    rejected: Mutex<BTreeMap<SceneId, FileStamp>>,
}

/// How many scenes are loaded and the sum of their file sizes: what [`LoadBudget`] bounds.
fn loaded_totals(slots: &BTreeMap<SceneId, Slot>) -> (usize, u64) {
    let loaded = slots.values().filter(|s| s.model.is_some());
    loaded.fold((0, 0), |(n, b), s| (n + 1, b + s.info.size_bytes))
}

fn poisoned<T>(_: T) -> Error {
    Error::Internal("scene registry lock poisoned by a panic".into())
}

impl SceneRegistry {
    /// Opens the store and registers every scene file in it; the models are loaded in id order while `budget`
    /// allows, the rest are read for their contract only. A file that does not load (or whose contract does not
    /// read) is reported in the second value and skipped (it stays on disk for an operator to inspect).
    pub fn open(
        store: SceneStore,
        backend: BackendOptions,
        budget: LoadBudget,
    ) -> Result<(Self, Vec<(SceneId, Error)>), Error> {
        let mut slots = BTreeMap::new();
        let mut failures = Vec::new();
        let (mut loaded, mut loaded_bytes) = (0, 0);
        for id in store.list()? {
            let stamp = store.stamp(&id).ok().flatten();
            let bytes = match store.read(&id) {
                Ok(bytes) => bytes,
                Err(error) => {
                    failures.push((id, error));
                    continue;
                }
            };
            let slot = if budget.fits(loaded + 1, loaded_bytes + bytes.len() as u64) {
                Scene::from_onnx_bytes(id.clone(), &bytes, &backend).map(|scene| {
                    loaded += 1;
                    loaded_bytes += scene.info.size_bytes;
                    Slot::loaded(Arc::new(scene), 0)
                })
            } else {
                Slot::on_store(&bytes)
            };
            match slot {
                Ok(slot) => {
                    slots.insert(id, Slot { stamp, ..slot });
                }
                Err(error) => failures.push((id, error)),
            }
        }
        let registry = Self {
            store,
            backend,
            budget,
            slots: RwLock::new(slots),
            clock: AtomicU64::new(1),
            writes: Mutex::new(()),
            loads: Mutex::new(()),
            rejected: Mutex::new(BTreeMap::new()),
        };
        Ok((registry, failures))
    }

    /// The store.
    pub fn store(&self) -> &SceneStore {
        &self.store
    }

    fn backend_name(&self) -> &'static str {
        match self.backend.kind {
            BackendKind::Tract => "tract",
            BackendKind::Ort => "ort",
        }
    }

    fn tick(&self) -> u64 {
        self.clock.fetch_add(1, Ordering::Relaxed)
    }

    fn entry_of(&self, id: &SceneId, slot: &Slot) -> SceneEntry {
        SceneEntry {
            id: id.clone(),
            info: slot.info.clone(),
            contract: slot.contract.clone(),
            backend: slot.model.as_ref().map_or(self.backend_name(), |scene| scene.model.backend_name()),
            state: if slot.model.is_some() { SceneState::Loaded } else { SceneState::OnStore },
            loaded_at: slot.model.as_ref().map(|scene| scene.loaded_at),
        }
    }

    /// `scene_not_found` unless `id` is registered (loaded or not; loads nothing).
    pub fn require(&self, id: &SceneId) -> Result<(), Error> {
        if self.slots.read().map_err(poisoned)?.contains_key(id) {
            Ok(())
        } else {
            Err(Error::SceneNotFound(id.to_string()))
        }
    }

    /// The entry of scene `id`, loaded or not (loads nothing).
    pub fn entry(&self, id: &SceneId) -> Result<SceneEntry, Error> {
        let slots = self.slots.read().map_err(poisoned)?;
        let slot = slots.get(id).ok_or_else(|| Error::SceneNotFound(id.to_string()))?;
        Ok(self.entry_of(id, slot))
    }

    /// Every registered scene's entry, by id.
    pub fn list(&self) -> Result<Vec<SceneEntry>, Error> {
        Ok(self.slots.read().map_err(poisoned)?.iter().map(|(id, slot)| self.entry_of(id, slot)).collect())
    }

    /// Number of registered scenes.
    pub fn len(&self) -> usize {
        self.slots.read().map(|s| s.len()).unwrap_or(0)
    }

    /// Whether no scene is registered.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Number of scenes whose model is loaded.
    pub fn loaded(&self) -> usize {
        self.slots.read().map(|s| s.values().filter(|slot| slot.model.is_some()).count()).unwrap_or(0)
    }

    /// The model of scene `id` for a query, loading it when it is on the store only (blocking: reading,
    /// building and warming a model takes up to seconds) and evicting the least recently used scenes beyond the
    /// budget. The report is `Some` when this call loaded it.
    pub fn model(&self, id: &SceneId) -> Result<(Arc<Scene>, Option<LoadReport>), Error> {
        if let Some(scene) = self.loaded_model(id)? {
            return Ok((scene, None));
        }
        let _load = self.loads.lock().map_err(poisoned)?;
        if let Some(scene) = self.loaded_model(id)? {
            return Ok((scene, None)); // another query loaded it while this one waited
        }
        let started = Instant::now();
        // Room first, so that resident memory stays within the budget while the model is built. Should the build
        // fail, the scenes evicted for it reload on their next queries; nothing else is lost.
        let mut evicted = {
            let mut slots = self.slots.write().map_err(poisoned)?;
            let size = slots.get(id).ok_or_else(|| Error::SceneNotFound(id.to_string()))?.info.size_bytes;
            self.evict_to_fit(&mut slots, id, 1, size)
        };
        // The file can be replaced (and the upload's model evicted) between reading and installing it: then the
        // entry holds the new file's facts, and the load starts again from the new file.
        for _ in 0..3 {
            let bytes = self.store.read(id).map_err(|error| match error {
                // Deleted from a shared folder by another server since this one last looked.
                Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
                    Error::SceneNotFound(id.to_string())
                }
                other => Error::StoreUnavailable(other.to_string()),
            })?;
            let scene = Arc::new(Scene::from_onnx_bytes(id.clone(), &bytes, &self.backend)?);
            let _write = self.writes.lock().map_err(poisoned)?;
            let mut slots = self.slots.write().map_err(poisoned)?;
            let slot = slots.get_mut(id).ok_or_else(|| Error::SceneNotFound(id.to_string()))?;
            if let Some(current) = &slot.model {
                return Ok((current.clone(), None)); // replaced by an upload meanwhile, which loaded it
            }
            if slot.info.sha256 != scene.info.sha256 {
                continue;
            }
            slot.model = Some(scene.clone());
            slot.last_used.store(self.tick(), Ordering::Relaxed);
            // An upload may have loaded another scene meanwhile.
            evicted.extend(self.evict_to_fit(&mut slots, id, 0, 0));
            return Ok((scene, Some(LoadReport { duration: started.elapsed(), evicted })));
        }
        Err(Error::Internal(format!("scene {id} was replaced three times while it loaded")))
    }

    fn loaded_model(&self, id: &SceneId) -> Result<Option<Arc<Scene>>, Error> {
        let slots = self.slots.read().map_err(poisoned)?;
        let slot = slots.get(id).ok_or_else(|| Error::SceneNotFound(id.to_string()))?;
        if slot.model.is_some() {
            slot.last_used.store(self.tick(), Ordering::Relaxed);
        }
        Ok(slot.model.clone())
    }

    /// Unloads the least recently used scenes other than `keep` until the loaded ones, plus `extra_scenes` of
    /// `extra_bytes` about to load, fit the budget.
    fn evict_to_fit(
        &self,
        slots: &mut BTreeMap<SceneId, Slot>,
        keep: &SceneId,
        extra_scenes: usize,
        extra_bytes: u64,
    ) -> Vec<SceneId> {
        let mut evicted = Vec::new();
        loop {
            let (count, bytes) = loaded_totals(slots);
            if self.budget.fits(count + extra_scenes, bytes + extra_bytes) {
                return evicted;
            }
            let victim = slots
                .iter_mut()
                .filter(|(id, slot)| slot.model.is_some() && *id != keep)
                .min_by_key(|(_, slot)| slot.last_used.load(Ordering::Relaxed));
            match victim {
                Some((id, slot)) => {
                    slot.model = None;
                    evicted.push(id.clone());
                }
                None => return evicted, // `keep` alone is over the budget: it is served anyway
            }
        }
    }

    /// Builds the scene from `bytes` (blocking: plan building and warm-up take up to seconds), then persists
    /// it and swaps it in, loaded (evicting others beyond the budget). Returns its entry and whether it replaced
    /// one. On error nothing changes.
    pub fn register(&self, id: SceneId, bytes: &[u8]) -> Result<(SceneEntry, bool), Error> {
        let scene = Arc::new(Scene::from_onnx_bytes(id.clone(), bytes, &self.backend)?);
        let _write = self.writes.lock().map_err(poisoned)?;
        self.store.write(&id, bytes)?;
        let stamp = self.store.stamp(&id)?;
        let mut slots = self.slots.write().map_err(poisoned)?;
        let slot = Slot { stamp, ..Slot::loaded(scene, self.tick()) };
        let replaced = slots.insert(id.clone(), slot).is_some();
        self.evict_to_fit(&mut slots, &id, 0, 0);
        Ok((self.entry_of(&id, &slots[&id]), replaced))
    }

    /// Removes a scene from the registry and the directory.
    pub fn remove(&self, id: &SceneId) -> Result<(), Error> {
        let _write = self.writes.lock().map_err(poisoned)?;
        self.require(id)?;
        self.store.remove(id)?;
        self.slots.write().map_err(poisoned)?.remove(id);
        Ok(())
    }

    /// Brings the registry in line with the store: files that appeared are registered (loaded while the budget
    /// allows), files replaced with other bytes are rebuilt and swapped in, and scenes whose files are gone are
    /// dropped (blocking: run it on a worker). Models are built with no lock held; a file that changes again
    /// meanwhile is left for the next sync. An error is the store's (the directory cannot be listed); a file that
    /// does not load is a [`SyncReport::rejected`] entry.
    pub fn sync(&self) -> Result<SyncReport, Error> {
        let on_store = self.store.stamps()?;
        let known: BTreeMap<SceneId, (Option<FileStamp>, String)> = self
            .slots
            .read()
            .map_err(poisoned)?
            .iter()
            .map(|(id, slot)| (id.clone(), (slot.stamp, slot.info.sha256.clone())))
            .collect();
        let mut report = SyncReport::default();
        for id in known.keys().filter(|id| !on_store.contains_key(*id)) {
            let _write = self.writes.lock().map_err(poisoned)?;
            if self.store.stamp(id)?.is_none() && self.slots.write().map_err(poisoned)?.remove(id).is_some() {
                report.removed.push(id.clone());
            }
        }
        for (id, stamp) in &on_store {
            let previous = known.get(id);
            if previous.is_some_and(|(known, _)| *known == Some(*stamp))
                || self.rejected.lock().map_err(poisoned)?.get(id) == Some(stamp)
            {
                continue;
            }
            let Ok(bytes) = self.store.read(id) else {
                continue; // removed since the listing: the next sync drops it
            };
            // Equal bytes under a new stamp (a copy of the same file): only the stamp changes.
            let same_bytes = previous.is_some_and(|(_, sha)| *sha == SceneInfo::of(&bytes).sha256);
            let slot = if same_bytes {
                None
            } else {
                match self.build_slot(id, &bytes) {
                    Ok(slot) => Some(slot),
                    Err(error) => {
                        self.rejected.lock().map_err(poisoned)?.insert(id.clone(), *stamp);
                        report.rejected.push((id.clone(), error));
                        continue;
                    }
                }
            };
            let _write = self.writes.lock().map_err(poisoned)?;
            if self.store.stamp(id)? != Some(*stamp) {
                continue; // written again while this one was built: the next sync takes the newer file
            }
            self.rejected.lock().map_err(poisoned)?.remove(id);
            let mut slots = self.slots.write().map_err(poisoned)?;
            match slot {
                None => {
                    if let Some(current) = slots.get_mut(id) {
                        current.stamp = Some(*stamp);
                    }
                }
                Some(slot) => {
                    let replaced = slots.insert(id.clone(), Slot { stamp: Some(*stamp), ..slot }).is_some();
                    self.evict_to_fit(&mut slots, id, 0, 0);
                    if replaced { &mut report.replaced } else { &mut report.added }.push(id.clone());
                }
            }
        }
        Ok(report)
    }

    /// A slot for a file that sync found: loaded when the scene is loaded now or the budget has room for it,
    /// else its contract only.
    fn build_slot(&self, id: &SceneId, bytes: &[u8]) -> Result<Slot, Error> {
        let load = {
            let slots = self.slots.read().map_err(poisoned)?;
            let (count, total) = loaded_totals(&slots);
            slots.get(id).is_some_and(|slot| slot.model.is_some())
                || self.budget.fits(count + 1, total + bytes.len() as u64)
        };
        if load {
            Ok(Slot::loaded(Arc::new(Scene::from_onnx_bytes(id.clone(), bytes, &self.backend)?), self.tick()))
        } else {
            Slot::on_store(bytes)
        }
    }
}

impl Slot {
    fn loaded(scene: Arc<Scene>, clock: u64) -> Self {
        Self {
            info: scene.info.clone(),
            contract: Arc::new(scene.model.contract.clone()),
            model: Some(scene),
            last_used: AtomicU64::new(clock),
            stamp: None,
        }
    }

    /// Its contract and file facts only: the next query loads it.
    fn on_store(bytes: &[u8]) -> Result<Self, Error> {
        let (_, contract) = read_onnx(bytes)?;
        Ok(Self {
            info: SceneInfo::of(bytes),
            contract: Arc::new(contract),
            model: None,
            last_used: AtomicU64::new(0),
            stamp: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn demo_bytes() -> Vec<u8> {
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/models/redkitchen.onnx")).expect("bundled demo")
    }

    fn id(s: &str) -> SceneId {
        SceneId::parse(s).expect("valid id")
    }

    fn registry_of(ids: &[&str], budget: LoadBudget) -> (tempfile::TempDir, SceneRegistry) {
        let dir = tempfile::tempdir().expect("tempdir");
        for name in ids {
            std::fs::write(dir.path().join(format!("{name}.onnx")), demo_bytes()).expect("scene file");
        }
        let store = SceneStore::open(dir.path()).expect("store");
        let (registry, failures) =
            SceneRegistry::open(store, BackendOptions::default(), budget).expect("open");
        assert!(failures.is_empty(), "{failures:?}");
        (dir, registry)
    }

    fn states(registry: &SceneRegistry) -> Vec<&'static str> {
        registry.list().expect("list").iter().map(|e| e.state.label()).collect()
    }

    #[test]
    fn the_least_recently_queried_scene_is_evicted_first_and_reloads_on_its_next_query() {
        let budget = LoadBudget { max_scenes: Some(2), max_bytes: None };
        let (_dir, registry) = registry_of(&["a", "b", "c"], budget);
        assert_eq!(states(&registry), ["loaded", "loaded", "on_store"]);
        let (_, load) = registry.model(&id("a")).expect("a");
        assert!(load.is_none(), "a was loaded at start");
        let (_, load) = registry.model(&id("c")).expect("c");
        assert_eq!(load.expect("c loads").evicted, [id("b")], "b was used least recently");
        assert_eq!(states(&registry), ["loaded", "on_store", "loaded"]);
        let (scene, load) = registry.model(&id("b")).expect("b");
        assert_eq!(load.expect("b reloads").evicted, [id("a")]);
        assert_eq!(scene.id, id("b"));
        let entry = registry.entry(&id("a")).expect("entry");
        assert_eq!((entry.state, entry.loaded_at), (SceneState::OnStore, None));
        assert_eq!(entry.info.size_bytes, demo_bytes().len() as u64, "an evicted scene keeps its facts");
        assert_eq!((registry.len(), registry.loaded()), (3, 2));
        assert!(matches!(registry.model(&id("x")), Err(Error::SceneNotFound(_))));
    }

    #[test]
    fn a_byte_budget_counts_file_sizes_and_a_scene_over_it_alone_is_still_served() {
        let size = demo_bytes().len() as u64;
        let (_dir, registry) =
            registry_of(&["a", "b"], LoadBudget { max_scenes: None, max_bytes: Some(size) });
        assert_eq!(states(&registry), ["loaded", "on_store"]);
        registry.model(&id("b")).expect("b");
        assert_eq!(states(&registry), ["on_store", "loaded"]);
        let (_dir, tiny) = registry_of(&["a"], LoadBudget { max_scenes: None, max_bytes: Some(1) });
        assert_eq!(states(&tiny), ["on_store"]);
        let (_, load) = tiny.model(&id("a")).expect("served although over the budget alone");
        assert!(load.expect("loaded").evicted.is_empty());
    }

    #[test]
    fn an_upload_is_loaded_and_evicts_and_without_a_budget_everything_stays_loaded() {
        let (_dir, registry) = registry_of(&["a"], LoadBudget { max_scenes: Some(1), max_bytes: None });
        let (entry, replaced) = registry.register(id("b"), &demo_bytes()).expect("register");
        assert!(!replaced && entry.state == SceneState::Loaded && entry.loaded_at.is_some());
        assert_eq!(states(&registry), ["on_store", "loaded"]);
        registry.remove(&id("b")).expect("remove");
        assert_eq!(states(&registry), ["on_store"]);
        let (_dir, unbounded) = registry_of(&["a", "b", "c"], LoadBudget::default());
        assert_eq!(states(&unbounded), ["loaded", "loaded", "loaded"]);
    }

    fn sparse_bytes() -> Vec<u8> {
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/models/redkitchen-sparse.onnx"))
            .expect("sparse demo")
    }

    fn ids(scenes: &[SceneId]) -> Vec<&str> {
        scenes.iter().map(SceneId::as_str).collect()
    }

    #[test]
    fn sync_applies_another_servers_register_replace_and_delete_and_never_its_own() {
        let (dir, one) = registry_of(&[], LoadBudget::default());
        let two_store = SceneStore::open(dir.path()).expect("store");
        let (two, _) =
            SceneRegistry::open(two_store, BackendOptions::default(), LoadBudget::default()).expect("open");
        assert!(one.sync().expect("sync").is_empty() && two.sync().expect("sync").is_empty());

        let (entry, _) = one.register(id("k"), &demo_bytes()).expect("register");
        assert!(one.sync().expect("own write").is_empty(), "a server's own upload is not read back");
        let report = two.sync().expect("sync");
        assert_eq!(ids(&report.added), ["k"]);
        assert_eq!(two.entry(&id("k")).expect("entry").info.sha256, entry.info.sha256);
        assert!(two.sync().expect("again").is_empty());

        // A query in flight on the old model finishes on it.
        let (in_flight, _) = two.model(&id("k")).expect("model");
        let (replaced, _) = one.register(id("k"), &sparse_bytes()).expect("replace");
        let report = two.sync().expect("sync");
        assert_eq!(ids(&report.replaced), ["k"]);
        let (current, _) = two.model(&id("k")).expect("model");
        assert_eq!(current.info.sha256, replaced.info.sha256);
        assert_eq!(in_flight.info.sha256, entry.info.sha256);

        one.remove(&id("k")).expect("remove");
        assert_eq!(ids(&two.sync().expect("sync").removed), ["k"]);
        assert!(matches!(two.entry(&id("k")), Err(Error::SceneNotFound(_))));
    }

    #[test]
    fn a_file_that_does_not_load_is_rejected_once_and_the_previous_model_stays_served() {
        let (dir, registry) = registry_of(&["k"], LoadBudget::default());
        let served = registry.entry(&id("k")).expect("entry").info.sha256;
        let other = SceneStore::open(dir.path()).expect("store");
        other.write(&id("k"), b"not an onnx file").expect("write");
        let report = registry.sync().expect("sync");
        assert_eq!(report.rejected.len(), 1);
        assert!(report.replaced.is_empty());
        assert_eq!(registry.model(&id("k")).expect("still served").0.info.sha256, served);
        assert!(registry.sync().expect("again").is_empty(), "not read again until it changes");
        other.write(&id("k"), &sparse_bytes()).expect("write");
        assert_eq!(ids(&registry.sync().expect("sync").replaced), ["k"]);
    }

    #[test]
    fn a_scene_another_server_adds_beyond_the_budget_waits_on_the_store() {
        let (dir, registry) = registry_of(&["a"], LoadBudget { max_scenes: Some(1), max_bytes: None });
        SceneStore::open(dir.path()).expect("store").write(&id("b"), &demo_bytes()).expect("write");
        assert_eq!(ids(&registry.sync().expect("sync").added), ["b"]);
        assert_eq!(states(&registry), ["loaded", "on_store"]);
    }

    #[test]
    fn rfc3339_matches_known_instants() {
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(UNIX_EPOCH + Duration::from_secs(951_782_400)), "2000-02-29T00:00:00Z");
        assert_eq!(rfc3339(UNIX_EPOCH + Duration::from_secs(1_796_000_000)), "2026-11-30T00:53:20Z");
    }
}
