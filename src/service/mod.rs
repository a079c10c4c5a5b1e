//! The transport-free service: what every entry point calls. HTTP (`api`), the CLI and any later transport
//! extract their inputs, call one method here and map its result; none of them repeats a check, a metric or a
//! bound.
//!
//! It owns opening the state ([`Service::open`]: the scenes folder, the registry, metrics, the bounded compute
//! pool), authorization on token strings ([`Scope`]), the validated inputs of a query ([`input`]), localize with
//! admission, its time limit, metrics and the status page's record ([`Service::localize`]), and the scene
//! operations with their bookkeeping. Wire formats (JSON schemas, multipart, protobuf) stay with their transports.

mod auth;
pub mod input;
mod jobs;
mod localize;
mod scenes;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use tokio::sync::Semaphore;

use crate::Error;
use crate::compute::ComputePool;
use crate::config::{ScenesFolder, ServeConfig};
use crate::metrics::Metrics;
use crate::scene::{SceneRegistry, SceneStore, bundled};
use crate::status::RecentAnswers;

pub use auth::{Scope, bearer_token};
pub use jobs::{CaptureFile, CaptureRequest};
pub use localize::{LocalizeTarget, Transport};
pub use scenes::UploadPlace;

/// The state every transport shares. Cheap to clone (handles).
#[derive(Debug, Clone)]
pub struct Service {
    /// Registered scenes.
    pub registry: Arc<SceneRegistry>,
    /// Bounded blocking pool for CPU work.
    pub compute: ComputePool,
    /// Metrics.
    pub metrics: Metrics,
    /// Validated configuration.
    pub config: Arc<ServeConfig>,
    /// Set when shutdown begins: readiness turns false while in-flight requests drain.
    pub draining: Arc<AtomicBool>,
    /// The status page's counts and recent answers per scene.
    pub recent: Arc<RecentAnswers>,
    /// When the service was opened (the status page's uptime).
    pub started: Instant,
    /// Places for scene uploads being received or built (`max_concurrent_uploads`).
    uploads: Arc<Semaphore>,
    /// Capture jobs; `None` when no trainer is configured (uploads answer `captures_disabled`).
    jobs: Option<Arc<crate::jobs::Jobs>>,
}

impl Service {
    /// Opens the scenes folder (the default one is created and seeded on first use) and loads its scenes; scenes
    /// that fail to load are logged and skipped, but a runtime that cannot start stops the server.
    pub fn open(config: ServeConfig) -> Result<Self, Error> {
        if config.inference.kind == crate::model::BackendKind::Tract {
            crate::model::set_inference_threads(config.inference.threads);
        }
        let scenes_dir = match &config.scenes {
            ScenesFolder::Named(dir) => dir.clone(),
            ScenesFolder::Default => {
                let dir = bundled::default_scenes_dir(|key| std::env::var_os(key))?;
                let seeded = bundled::seed_new_folder(&dir)?;
                if !seeded.is_empty() {
                    tracing::info!(folder = %dir.display(), scenes = ?seeded, "new scenes folder: the bundled demo scenes copied in");
                }
                dir
            }
        };
        let store = SceneStore::open(scenes_dir)?;
        let (registry, failures) = SceneRegistry::open(store, config.inference.clone(), config.scene_budget)?;
        // A scene that does not load is skipped, but a runtime that cannot start (no ONNX Runtime library, no
        // CUDA provider) would fail every scene: that stops the server instead of serving nothing.
        if let Some((id, error)) = failures.iter().find(|(_, e)| e.code() == "invalid_config") {
            return Err(Error::Config(format!("scene {id}: {error}")));
        }
        for (id, error) in failures {
            tracing::error!(scene = %id, code = error.code(), %error, "scene not loaded");
        }
        let jobs = open_jobs(&config)?;
        let metrics = Metrics::new();
        metrics.set_scene_counts(registry.len(), registry.loaded());
        let compute =
            ComputePool::new(config.workers, config.queue_depth, config.retry_after_s, metrics.clone());
        Ok(Self {
            registry: Arc::new(registry),
            compute,
            metrics,
            recent: Arc::new(RecentAnswers::new(config.recent_answers)),
            started: Instant::now(),
            uploads: Arc::new(Semaphore::new(config.transport.max_concurrent_uploads)),
            jobs,
            config: Arc::new(config),
            draining: Arc::new(AtomicBool::new(false)),
        })
    }

    /// Whether shutdown has begun (readiness is then false).
    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Marks the start of shutdown; capture jobs that are running are stopped and queued again for the next
    /// start, without using one of their attempts ([`crate::jobs::Jobs::shut_down`]).
    pub fn begin_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
        if let Some(jobs) = &self.jobs {
            jobs.shut_down();
        }
    }
}

/// The jobs table when a trainer is configured: its folder (`jobs_dir`, or `ascore/jobs` beside the default
/// scenes folder in the user's data directory) read back, with the jobs a previous process left running dealt
/// with ([`crate::jobs::Jobs::open`]).
fn open_jobs(config: &ServeConfig) -> Result<Option<Arc<crate::jobs::Jobs>>, Error> {
    let jobs = &config.jobs;
    let (Some(command), Some(encoder)) = (&jobs.trainer, &jobs.encoder) else { return Ok(None) };
    if !encoder.is_file() {
        return Err(Error::Config(format!("jobs_encoder {}: no such file", encoder.display())));
    }
    // A trainer that cannot start would fail every upload with a 500: say so at start instead.
    let program = std::path::Path::new(&command[0]);
    let found = if program.components().count() > 1 {
        program.is_file()
    } else {
        std::env::var_os("PATH")
            .is_some_and(|path| std::env::split_paths(&path).any(|dir| dir.join(program).is_file()))
    };
    if !found {
        return Err(Error::Config(format!("jobs_trainer {:?}: no such program", command[0])));
    }
    let dir = match &jobs.dir {
        Some(dir) => dir.clone(),
        None => bundled::default_scenes_dir(|key| std::env::var_os(key))?.with_file_name("jobs"),
    };
    let runner = crate::jobs::LocalTrainer {
        command: command.clone(),
        encoder: encoder.clone(),
        threads: jobs.threads,
    };
    Ok(Some(Arc::new(crate::jobs::Jobs::open(dir, Arc::new(runner), jobs.max_attempts)?)))
}
