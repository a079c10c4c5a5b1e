//! Server configuration: defaults, then a TOML file, then `ASCORE_*` environment variables, then command-line
//! flags, each overriding the one before. Parsed raw (every field optional), then validated once into
//! [`ServeConfig`], whose fields carry their units.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::Error;
use crate::decode::DecodeLimits;
use crate::geometry::AbsolutePoseOptions;
use crate::localize::{ConfidenceModel, PipelineConfig};
use crate::model::{BackendKind, BackendOptions, Device};
use crate::scene::LoadBudget;

/// Logistic confidence fitted by `benches/fit_confidence.py` on `ascore eval` (with `min_confidence` 0, so that
/// every pose RANSAC finds is scored) of the bundled demo scene over every other of its 200 held-out RedKitchen
/// frames, checked on the other half (README, "Confidence"; refitted for the unbiased demo of issue 21).
pub const DEFAULT_CONFIDENCE: ConfidenceModel =
    ConfidenceModel { intercept: -7.0229, per_log_inlier: 0.4614, per_inlier_ratio: 5.8797 };

/// One layer of settings; every field optional. Also the schema of the TOML file.
#[derive(Debug, Default, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawConfig {
    /// Listen address, `ADDR:PORT`.
    pub listen: Option<String>,
    /// gRPC listen address, `ADDR:PORT` (default: none, gRPC off).
    pub grpc_listen: Option<String>,
    /// Scene directory.
    pub scenes: Option<PathBuf>,
    /// Bearer token for scene management (`ASCORE_ADMIN_TOKEN`); without one, management is refused.
    pub admin_token: Option<String>,
    /// Bearer token for queries (`ASCORE_QUERY_TOKEN`); without one, queries are open.
    pub query_token: Option<String>,
    /// Concurrent pipeline runs (default: available CPU cores).
    pub workers: Option<usize>,
    /// Queries that may wait for a worker before the server answers 503 (default 16).
    pub queue_depth: Option<usize>,
    /// Threads one inference uses (default: cores / workers, at least 1; see [`BackendOptions::threads`]).
    pub inference_threads: Option<usize>,
    /// Inference runtime, `tract` (default) or `ort` (ONNX Runtime, cargo feature `ort`).
    pub inference_backend: Option<String>,
    /// `libonnxruntime.so` for the `ort` backend (default: `ORT_DYLIB_PATH`).
    pub ort_library: Option<PathBuf>,
    /// ONNX Runtime's device, `cpu` (default) or `cuda`.
    pub inference_device: Option<String>,
    /// Largest localize request body in bytes (default 32 MiB).
    pub max_image_bytes: Option<usize>,
    /// Largest scene upload in bytes (default 512 MiB).
    pub max_model_bytes: Option<usize>,
    /// Largest decoded image in pixels (default 40 000 000).
    pub max_image_pixels: Option<u64>,
    /// Time limit of one request in milliseconds (default 30 000).
    pub request_timeout_ms: Option<u64>,
    /// Seconds a client should wait after a 503 (default 1).
    pub retry_after_s: Option<u64>,
    /// PnP-RANSAC inlier threshold in model-input pixels (default 10).
    pub ransac_threshold_px: Option<f64>,
    /// PnP-RANSAC inlier threshold for sparse scenes, pixels at 640 px image width (default 12, A-SCoRe's).
    pub sparse_ransac_threshold_px: Option<f64>,
    /// PnP-RANSAC time budget per query in milliseconds (default 200).
    pub ransac_time_budget_ms: Option<u64>,
    /// Fewest inliers of a localized pose (default 10, as the trainer's `evaluate`).
    pub min_inliers: Option<usize>,
    /// Confidence calibration (default [`DEFAULT_CONFIDENCE`]).
    pub confidence: Option<ConfidenceModel>,
    /// Poses with a lower confidence are answered `localized: false`, reason `low_confidence` (default
    /// [`DEFAULT_MIN_CONFIDENCE`]; 0 keeps every pose RANSAC finds).
    pub min_confidence: Option<f64>,
    /// The same for sparse scenes (default 0: off, no confidence is fitted on a sparse scene yet).
    pub sparse_min_confidence: Option<f64>,
    /// Largest ratio of an image's longer side to its shorter one (default 4).
    pub max_image_aspect_ratio: Option<f64>,
    /// Bearer token for `/metrics` (default: none, and `/metrics` then needs the query token when one is set).
    pub metrics_token: Option<String>,
    /// Time for a client to send a request's headers, in milliseconds (default 10 000).
    pub header_timeout_ms: Option<u64>,
    /// Time for a client to send a localize body, in milliseconds (default 10 000).
    pub body_timeout_ms: Option<u64>,
    /// Time for a client to send a scene upload, in milliseconds (default 300 000).
    pub upload_timeout_ms: Option<u64>,
    /// Time in-flight requests get to finish after SIGTERM before connections are closed (default 10 000 ms).
    pub drain_timeout_ms: Option<u64>,
    /// Open connections (default 1024); beyond, new connections are closed at once.
    pub max_connections: Option<usize>,
    /// Open connections per client IP address (default 64; 0: no bound).
    pub max_connections_per_client: Option<usize>,
    /// Requests in flight per client IP address (default 16; 0: no bound); beyond, 429.
    pub max_requests_per_client: Option<usize>,
    /// Localize bodies being received at once (default 32); beyond, 503.
    pub max_body_reads: Option<usize>,
    /// Scene uploads being received or built at once (default 1); beyond, 503.
    pub max_concurrent_uploads: Option<usize>,
    /// Last answers kept in memory per scene for the status page (default 100, at most 10 000; 0: none, so no
    /// camera position is held).
    pub recent_answers: Option<usize>,
    /// Scenes loaded in memory at once (default: no bound; 0: no bound); beyond, the least recently queried are
    /// evicted and reload on their next query.
    pub max_loaded_scenes: Option<usize>,
    /// Sum of the loaded scenes' file sizes in bytes (default: no bound; 0: no bound); as `max_loaded_scenes`.
    pub max_loaded_bytes: Option<u64>,
    /// How often to look for scene files written or removed by another server sharing the scenes folder, in
    /// milliseconds (default 0: never; at least 100 otherwise).
    pub store_poll_interval_ms: Option<u64>,
    /// Folder of the capture jobs' state and work folders (default: `ascore/jobs` in the user's data directory).
    pub jobs_dir: Option<PathBuf>,
    /// The trainer command the jobs run, as words (`/venv/bin/ascore-train`, or `python3 -m ascore_train.cli`);
    /// default: none, and capture uploads are refused (`captures_disabled`).
    pub jobs_trainer: Option<String>,
    /// The frozen encoder's weights the jobs map with (an ALIKE `.pth` with its LICENSE beside it); required
    /// with `jobs_trainer`.
    pub jobs_encoder: Option<PathBuf>,
    /// Jobs running at once (default 1); the others wait in order.
    pub jobs_concurrency: Option<usize>,
    /// Longest run of one job's mapping in seconds (default 3600); a longer one is stopped and fails.
    pub jobs_time_budget_s: Option<u64>,
    /// Runs of a job the server interrupted by stopping (default 2: one restart after a crash; 1: none).
    pub jobs_max_attempts: Option<u32>,
    /// Share of held-out frames within 10 cm / 5 deg a job's scene needs to be registered, percent (default 50).
    pub jobs_min_accuracy_pct: Option<f64>,
    /// Torch threads of a job's mapping (default: the trainer's).
    pub jobs_threads: Option<usize>,
    /// Largest capture archive in bytes (default 2 GiB).
    pub capture_max_bytes: Option<u64>,
    /// Most bytes a capture archive may expand to (default 4 GiB); extraction stops at the limit.
    pub capture_max_expanded_bytes: Option<u64>,
    /// Most entries (files and folders) in a capture archive (default 20 000).
    pub capture_max_entries: Option<usize>,
}

impl RawConfig {
    /// Reads a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, Error> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        toml::from_str(&text).map_err(|e| Error::Config(format!("{}: {e}", path.display())))
    }

    /// Reads `ASCORE_*` variables through `get` (the process environment in the server).
    pub fn from_env(get: impl Fn(&str) -> Option<String>) -> Result<Self, Error> {
        fn parsed<T: std::str::FromStr>(
            get: &impl Fn(&str) -> Option<String>,
            key: &str,
        ) -> Result<Option<T>, Error>
        where
            T::Err: std::fmt::Display,
        {
            get(key)
                .map(|v| v.trim().parse::<T>().map_err(|e| Error::Config(format!("{key}={v:?}: {e}"))))
                .transpose()
        }
        Ok(Self {
            listen: get("ASCORE_LISTEN"),
            grpc_listen: get("ASCORE_GRPC_LISTEN"),
            scenes: get("ASCORE_SCENES").map(PathBuf::from),
            admin_token: get("ASCORE_ADMIN_TOKEN"),
            query_token: get("ASCORE_QUERY_TOKEN"),
            workers: parsed(&get, "ASCORE_WORKERS")?,
            queue_depth: parsed(&get, "ASCORE_QUEUE_DEPTH")?,
            inference_threads: parsed(&get, "ASCORE_INFERENCE_THREADS")?,
            inference_backend: get("ASCORE_INFERENCE_BACKEND"),
            ort_library: get("ASCORE_ORT_LIBRARY").map(PathBuf::from),
            inference_device: get("ASCORE_INFERENCE_DEVICE"),
            max_image_bytes: parsed(&get, "ASCORE_MAX_IMAGE_BYTES")?,
            max_model_bytes: parsed(&get, "ASCORE_MAX_MODEL_BYTES")?,
            max_image_pixels: parsed(&get, "ASCORE_MAX_IMAGE_PIXELS")?,
            request_timeout_ms: parsed(&get, "ASCORE_REQUEST_TIMEOUT_MS")?,
            retry_after_s: parsed(&get, "ASCORE_RETRY_AFTER_S")?,
            ransac_threshold_px: parsed(&get, "ASCORE_RANSAC_THRESHOLD_PX")?,
            sparse_ransac_threshold_px: parsed(&get, "ASCORE_SPARSE_RANSAC_THRESHOLD_PX")?,
            ransac_time_budget_ms: parsed(&get, "ASCORE_RANSAC_TIME_BUDGET_MS")?,
            min_inliers: parsed(&get, "ASCORE_MIN_INLIERS")?,
            confidence: None,
            min_confidence: parsed(&get, "ASCORE_MIN_CONFIDENCE")?,
            sparse_min_confidence: parsed(&get, "ASCORE_SPARSE_MIN_CONFIDENCE")?,
            max_image_aspect_ratio: parsed(&get, "ASCORE_MAX_IMAGE_ASPECT_RATIO")?,
            metrics_token: get("ASCORE_METRICS_TOKEN"),
            header_timeout_ms: parsed(&get, "ASCORE_HEADER_TIMEOUT_MS")?,
            body_timeout_ms: parsed(&get, "ASCORE_BODY_TIMEOUT_MS")?,
            upload_timeout_ms: parsed(&get, "ASCORE_UPLOAD_TIMEOUT_MS")?,
            drain_timeout_ms: parsed(&get, "ASCORE_DRAIN_TIMEOUT_MS")?,
            max_connections: parsed(&get, "ASCORE_MAX_CONNECTIONS")?,
            max_connections_per_client: parsed(&get, "ASCORE_MAX_CONNECTIONS_PER_CLIENT")?,
            max_requests_per_client: parsed(&get, "ASCORE_MAX_REQUESTS_PER_CLIENT")?,
            max_body_reads: parsed(&get, "ASCORE_MAX_BODY_READS")?,
            max_concurrent_uploads: parsed(&get, "ASCORE_MAX_CONCURRENT_UPLOADS")?,
            recent_answers: parsed(&get, "ASCORE_RECENT_ANSWERS")?,
            max_loaded_scenes: parsed(&get, "ASCORE_MAX_LOADED_SCENES")?,
            max_loaded_bytes: parsed(&get, "ASCORE_MAX_LOADED_BYTES")?,
            store_poll_interval_ms: parsed(&get, "ASCORE_STORE_POLL_INTERVAL_MS")?,
            jobs_dir: get("ASCORE_JOBS_DIR").map(PathBuf::from),
            jobs_trainer: get("ASCORE_JOBS_TRAINER"),
            jobs_encoder: get("ASCORE_JOBS_ENCODER").map(PathBuf::from),
            jobs_concurrency: parsed(&get, "ASCORE_JOBS_CONCURRENCY")?,
            jobs_time_budget_s: parsed(&get, "ASCORE_JOBS_TIME_BUDGET_S")?,
            jobs_max_attempts: parsed(&get, "ASCORE_JOBS_MAX_ATTEMPTS")?,
            jobs_min_accuracy_pct: parsed(&get, "ASCORE_JOBS_MIN_ACCURACY_PCT")?,
            jobs_threads: parsed(&get, "ASCORE_JOBS_THREADS")?,
            capture_max_bytes: parsed(&get, "ASCORE_CAPTURE_MAX_BYTES")?,
            capture_max_expanded_bytes: parsed(&get, "ASCORE_CAPTURE_MAX_EXPANDED_BYTES")?,
            capture_max_entries: parsed(&get, "ASCORE_CAPTURE_MAX_ENTRIES")?,
        })
    }

    /// `self` with every field that `over` sets replaced.
    pub fn overridden_by(self, over: RawConfig) -> Self {
        Self {
            listen: over.listen.or(self.listen),
            grpc_listen: over.grpc_listen.or(self.grpc_listen),
            scenes: over.scenes.or(self.scenes),
            admin_token: over.admin_token.or(self.admin_token),
            query_token: over.query_token.or(self.query_token),
            workers: over.workers.or(self.workers),
            queue_depth: over.queue_depth.or(self.queue_depth),
            inference_threads: over.inference_threads.or(self.inference_threads),
            inference_backend: over.inference_backend.or(self.inference_backend),
            ort_library: over.ort_library.or(self.ort_library),
            inference_device: over.inference_device.or(self.inference_device),
            max_image_bytes: over.max_image_bytes.or(self.max_image_bytes),
            max_model_bytes: over.max_model_bytes.or(self.max_model_bytes),
            max_image_pixels: over.max_image_pixels.or(self.max_image_pixels),
            request_timeout_ms: over.request_timeout_ms.or(self.request_timeout_ms),
            retry_after_s: over.retry_after_s.or(self.retry_after_s),
            ransac_threshold_px: over.ransac_threshold_px.or(self.ransac_threshold_px),
            sparse_ransac_threshold_px: over.sparse_ransac_threshold_px.or(self.sparse_ransac_threshold_px),
            ransac_time_budget_ms: over.ransac_time_budget_ms.or(self.ransac_time_budget_ms),
            min_inliers: over.min_inliers.or(self.min_inliers),
            confidence: over.confidence.or(self.confidence),
            min_confidence: over.min_confidence.or(self.min_confidence),
            sparse_min_confidence: over.sparse_min_confidence.or(self.sparse_min_confidence),
            max_image_aspect_ratio: over.max_image_aspect_ratio.or(self.max_image_aspect_ratio),
            metrics_token: over.metrics_token.or(self.metrics_token),
            header_timeout_ms: over.header_timeout_ms.or(self.header_timeout_ms),
            body_timeout_ms: over.body_timeout_ms.or(self.body_timeout_ms),
            upload_timeout_ms: over.upload_timeout_ms.or(self.upload_timeout_ms),
            drain_timeout_ms: over.drain_timeout_ms.or(self.drain_timeout_ms),
            max_connections: over.max_connections.or(self.max_connections),
            max_connections_per_client: over.max_connections_per_client.or(self.max_connections_per_client),
            max_requests_per_client: over.max_requests_per_client.or(self.max_requests_per_client),
            max_body_reads: over.max_body_reads.or(self.max_body_reads),
            max_concurrent_uploads: over.max_concurrent_uploads.or(self.max_concurrent_uploads),
            recent_answers: over.recent_answers.or(self.recent_answers),
            max_loaded_scenes: over.max_loaded_scenes.or(self.max_loaded_scenes),
            max_loaded_bytes: over.max_loaded_bytes.or(self.max_loaded_bytes),
            store_poll_interval_ms: over.store_poll_interval_ms.or(self.store_poll_interval_ms),
            jobs_dir: over.jobs_dir.or(self.jobs_dir),
            jobs_trainer: over.jobs_trainer.or(self.jobs_trainer),
            jobs_encoder: over.jobs_encoder.or(self.jobs_encoder),
            jobs_concurrency: over.jobs_concurrency.or(self.jobs_concurrency),
            jobs_time_budget_s: over.jobs_time_budget_s.or(self.jobs_time_budget_s),
            jobs_max_attempts: over.jobs_max_attempts.or(self.jobs_max_attempts),
            jobs_min_accuracy_pct: over.jobs_min_accuracy_pct.or(self.jobs_min_accuracy_pct),
            jobs_threads: over.jobs_threads.or(self.jobs_threads),
            capture_max_bytes: over.capture_max_bytes.or(self.capture_max_bytes),
            capture_max_expanded_bytes: over.capture_max_expanded_bytes.or(self.capture_max_expanded_bytes),
            capture_max_entries: over.capture_max_entries.or(self.capture_max_entries),
        }
    }
}

/// Where the server keeps its scenes (`scenes`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ScenesFolder {
    /// A folder the user named: served as it is, never seeded.
    Named(PathBuf),
    /// The default folder in the user's data directory, found when the server opens it (so that commands
    /// without a scenes folder never need one) and created on first start with the bundled demo scenes
    /// ([`crate::scene::bundled`]).
    Default,
}

/// The validated server configuration.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Listen address.
    pub listen: SocketAddr,
    /// gRPC's listen address; `None` serves no gRPC.
    pub grpc_listen: Option<SocketAddr>,
    /// Where the scenes are kept.
    pub scenes: ScenesFolder,
    /// Management token; `None` refuses management.
    pub admin_token: Option<String>,
    /// Query token; `None` leaves queries open.
    pub query_token: Option<String>,
    /// Concurrent pipeline runs.
    pub workers: usize,
    /// Waiting queries before 503.
    pub queue_depth: usize,
    /// The inference runtime and its threads (`threads` per inference, `sessions` = `workers`).
    pub inference: BackendOptions,
    /// Localize body limit in bytes.
    pub max_image_bytes: usize,
    /// Scene upload limit in bytes.
    pub max_model_bytes: usize,
    /// Request time limit.
    pub request_timeout: Duration,
    /// Retry-After of 503 answers, in seconds.
    pub retry_after_s: u64,
    /// The localization pipeline's settings.
    pub pipeline: PipelineConfig,
    /// Bearer token of `/metrics`; `None` applies the query token's rule.
    pub metrics_token: Option<String>,
    /// Connection and body bounds against slow or greedy clients.
    pub transport: TransportLimits,
    /// Last answers kept per scene for the status page (0: none).
    pub recent_answers: usize,
    /// What may be loaded at once (`max_loaded_scenes`, `max_loaded_bytes`).
    pub scene_budget: LoadBudget,
    /// How often the scenes folder is compared with the registry (`store_poll_interval_ms`); `None`: never.
    pub store_poll_interval: Option<Duration>,
    /// Capture uploads and their mapping jobs (issue 17).
    pub jobs: JobsConfig,
}

/// Capture jobs: where they live, what they run and the bounds on what they accept (`jobs_*`, `capture_*`).
#[derive(Debug, Clone, PartialEq)]
pub struct JobsConfig {
    /// The jobs folder; `None`: `ascore/jobs` in the user's data directory, found when the service opens.
    pub dir: Option<PathBuf>,
    /// The trainer command as words; `None` refuses capture uploads.
    pub trainer: Option<Vec<String>>,
    /// The frozen encoder file the mapping uses (set whenever `trainer` is).
    pub encoder: Option<PathBuf>,
    /// Jobs running at once (1).
    pub concurrency: usize,
    /// Longest mapping run (3600 s).
    pub time_budget: Duration,
    /// Runs of a job across server restarts (2).
    pub max_attempts: u32,
    /// Default minimum share of held-out frames within 10 cm / 5 deg, percent (50).
    pub min_accuracy_pct: f64,
    /// Torch threads of a mapping run; `None`: the trainer's default.
    pub threads: Option<usize>,
    /// What a capture archive may hold.
    pub limits: crate::jobs::CaptureLimits,
}

/// Bounds that keep slow, stalled or greedy clients from holding the server (issue 18). Defaults in
/// [`TransportLimits::default`]; a per-client bound of `None` is no bound (behind a proxy every request has the
/// proxy's address).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TransportLimits {
    /// Time to receive a request's headers, also of the next request on a kept-alive connection (10 s).
    pub header_timeout: Duration,
    /// Time to receive a localize body, from the handler's start (10 s).
    pub body_timeout: Duration,
    /// Time to receive a scene upload (300 s: 512 MiB at 1.7 MB/s).
    pub upload_timeout: Duration,
    /// After SIGTERM, time for requests in flight before the remaining connections are closed (10 s).
    pub drain_timeout: Duration,
    /// Open connections (1024).
    pub max_connections: usize,
    /// Open connections per client IP address (64).
    pub max_connections_per_client: Option<usize>,
    /// Requests in flight per client IP address (16).
    pub max_requests_per_client: Option<usize>,
    /// Localize bodies being received at once (32; with the 32 MiB body limit, at most 1 GiB buffered).
    pub max_body_reads: usize,
    /// Scene uploads received or built at once (1).
    pub max_concurrent_uploads: usize,
}

impl Default for TransportLimits {
    fn default() -> Self {
        Self {
            header_timeout: Duration::from_secs(10),
            body_timeout: Duration::from_secs(10),
            upload_timeout: Duration::from_secs(300),
            drain_timeout: Duration::from_secs(10),
            max_connections: 1024,
            max_connections_per_client: Some(64),
            max_requests_per_client: Some(16),
            max_body_reads: 32,
            max_concurrent_uploads: 1,
        }
    }
}

/// Dense scenes' poses below this confidence are not answered as localized. On the bundled demo (issue 21's, with
/// [`DEFAULT_CONFIDENCE`]), blank, noise and 1x1 images got poses of confidence 0.009-0.011 and the 12 frames of
/// another scene (7-Scenes Stairs) at most 0.015; 15 of its 200 held-out RedKitchen frames are below 0.04, none of
/// them within 10 cm / 5 deg, and the held-out poses within 10 cm / 5 deg got at least 0.18 (RELIABILITY.md).
pub const DEFAULT_MIN_CONFIDENCE: f64 = 0.04;

/// Answers the status page keeps per scene: enough for stable percentiles (the p99 of 100 is the second
/// slowest), few enough that the view from above shows recent traffic rather than a day's.
pub const DEFAULT_RECENT_ANSWERS: usize = 100;

/// The shortest `store_poll_interval_ms` other than 0 (off).
pub const MIN_STORE_POLL_INTERVAL_MS: u64 = 100;

fn token(value: Option<String>, name: &str) -> Result<Option<String>, Error> {
    match value {
        None => Ok(None),
        // An empty variable is a mistake (an unset secret in a deployment), not a request for open access.
        Some(t) if t.is_empty() => {
            Err(Error::Config(format!("{name} is set but empty; unset it or give a token")))
        }
        Some(t) if t.len() < 16 || t.chars().any(|c| c.is_whitespace() || c.is_control()) => {
            Err(Error::Config(format!(
                "{name} must be at least 16 characters without spaces or control characters"
            )))
        }
        Some(t) => Ok(Some(t)),
    }
}

fn millis(value: Option<u64>, default: Duration, name: &str) -> Result<Duration, Error> {
    value.map_or(Ok(default), |ms| positive(ms, name).map(Duration::from_millis))
}

fn positive<T: PartialOrd + Default + std::fmt::Display>(value: T, name: &str) -> Result<T, Error> {
    if value > T::default() {
        Ok(value)
    } else {
        Err(Error::Config(format!("{name} must be positive, got {value}")))
    }
}

/// The jobs' settings of a merged raw configuration; `max_image_pixels` also bounds every image of a capture.
fn jobs_config(raw: &RawConfig, max_image_pixels: u64) -> Result<JobsConfig, Error> {
    let trainer = raw
        .jobs_trainer
        .as_ref()
        .map(|words| words.split_whitespace().map(str::to_owned).collect::<Vec<_>>())
        .filter(|words| !words.is_empty());
    if trainer.is_some() && raw.jobs_encoder.is_none() {
        return Err(Error::Config(
            "jobs_trainer is set but jobs_encoder is not: capture jobs map with a frozen encoder (an ALIKE .pth \
             file with its LICENSE beside it); set jobs_encoder (ASCORE_JOBS_ENCODER)"
                .into(),
        ));
    }
    let min_accuracy_pct = raw.jobs_min_accuracy_pct.unwrap_or(50.0);
    if !(0.0..=100.0).contains(&min_accuracy_pct) {
        return Err(Error::Config(format!(
            "jobs_min_accuracy_pct must be in [0, 100], got {min_accuracy_pct}"
        )));
    }
    Ok(JobsConfig {
        dir: raw.jobs_dir.clone(),
        trainer,
        encoder: raw.jobs_encoder.clone(),
        concurrency: positive(raw.jobs_concurrency.unwrap_or(1), "jobs_concurrency")?,
        time_budget: Duration::from_secs(positive(
            raw.jobs_time_budget_s.unwrap_or(3600),
            "jobs_time_budget_s",
        )?),
        max_attempts: positive(raw.jobs_max_attempts.unwrap_or(2), "jobs_max_attempts")?,
        min_accuracy_pct,
        threads: raw.jobs_threads.map(|n| positive(n, "jobs_threads")).transpose()?,
        limits: crate::jobs::CaptureLimits {
            max_archive_bytes: positive(raw.capture_max_bytes.unwrap_or(2 << 30), "capture_max_bytes")?,
            max_expanded_bytes: positive(
                raw.capture_max_expanded_bytes.unwrap_or(4 << 30),
                "capture_max_expanded_bytes",
            )?,
            max_entries: positive(raw.capture_max_entries.unwrap_or(20_000), "capture_max_entries")?,
            max_image_pixels,
        },
    })
}

impl ServeConfig {
    /// Validates a merged raw configuration, filling defaults.
    pub fn from_raw(raw: RawConfig) -> Result<Self, Error> {
        let max_image_pixels = positive(raw.max_image_pixels.unwrap_or(40_000_000), "max_image_pixels")?;
        let jobs = jobs_config(&raw, max_image_pixels)?;
        let listen_text = raw.listen.unwrap_or_else(|| "127.0.0.1:8080".into());
        let listen = listen_text
            .parse()
            .map_err(|e| Error::Config(format!("listen {listen_text:?} is not ADDR:PORT: {e}")))?;
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let threshold_px = raw.ransac_threshold_px.unwrap_or(10.0);
        if !(threshold_px.is_finite() && threshold_px > 0.0) {
            return Err(Error::Config(format!("ransac_threshold_px must be positive, got {threshold_px}")));
        }
        let sparse_threshold_px = raw.sparse_ransac_threshold_px.unwrap_or(12.0);
        if !(sparse_threshold_px.is_finite() && sparse_threshold_px > 0.0) {
            return Err(Error::Config(format!(
                "sparse_ransac_threshold_px must be positive, got {sparse_threshold_px}"
            )));
        }
        let mut solver = AbsolutePoseOptions::default().with_threshold(threshold_px);
        solver.ransac.max_duration = Some(Duration::from_millis(positive(
            raw.ransac_time_budget_ms.unwrap_or(200),
            "ransac_time_budget_ms",
        )?));
        solver.min_inliers = positive(raw.min_inliers.unwrap_or(10), "min_inliers")?;
        solver.validate().map_err(|e| Error::Config(e.to_string()))?;
        let confidence = raw.confidence.unwrap_or(DEFAULT_CONFIDENCE);
        let min_confidence = raw.min_confidence.unwrap_or(DEFAULT_MIN_CONFIDENCE);
        let sparse_min_confidence = raw.sparse_min_confidence.unwrap_or(0.0);
        for (name, value) in
            [("min_confidence", min_confidence), ("sparse_min_confidence", sparse_min_confidence)]
        {
            if !(0.0..1.0).contains(&value) {
                return Err(Error::Config(format!("{name} must be in [0, 1), got {value}")));
            }
        }
        let max_aspect_ratio = raw.max_image_aspect_ratio.unwrap_or(DecodeLimits::default().max_aspect_ratio);
        if !(max_aspect_ratio.is_finite() && max_aspect_ratio >= 1.0) {
            return Err(Error::Config(format!(
                "max_image_aspect_ratio must be at least 1, got {max_aspect_ratio}"
            )));
        }
        let defaults = TransportLimits::default();
        let workers = positive(raw.workers.unwrap_or(cores), "workers")?;
        if ![confidence.intercept, confidence.per_log_inlier, confidence.per_inlier_ratio]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(Error::Config("confidence coefficients must be finite".into()));
        }
        let grpc_listen = raw
            .grpc_listen
            .map(|text| {
                text.parse::<SocketAddr>()
                    .map_err(|e| Error::Config(format!("grpc_listen {text:?} is not ADDR:PORT: {e}")))
            })
            .transpose()?;
        if grpc_listen.is_some_and(|grpc| grpc == listen && grpc.port() != 0) {
            return Err(Error::Config(format!(
                "grpc_listen and listen are both {listen}: give gRPC its own port"
            )));
        }
        // A URL is not a folder name: without this check `s3://bucket` would quietly become a local folder `s3:`.
        if let Some(url) = raw.scenes.as_ref().and_then(|s| s.to_str()).filter(|s| s.contains("://")) {
            return Err(Error::Config(format!(
                "scenes {url:?} is a URL; scenes are served from a folder (a local path, or a shared volume with \
                 store_poll_interval_ms): object storage is not supported yet"
            )));
        }
        Ok(Self {
            listen,
            grpc_listen,
            scenes: raw.scenes.map_or(ScenesFolder::Default, ScenesFolder::Named),
            admin_token: token(raw.admin_token, "admin_token (ASCORE_ADMIN_TOKEN)")?,
            query_token: token(raw.query_token, "query_token (ASCORE_QUERY_TOKEN)")?,
            workers,
            queue_depth: raw.queue_depth.unwrap_or(16),
            inference: BackendOptions {
                kind: match BackendKind::parse(raw.inference_backend.as_deref().unwrap_or("tract"))? {
                    BackendKind::Ort if !cfg!(feature = "ort") => {
                        return Err(Error::Config(
                            "inference_backend \"ort\" needs a build with `--features ort`".into(),
                        ));
                    }
                    kind => kind,
                },
                // By default the cores are shared out: `workers` queries at once, each using cores / workers
                // threads (1 with the default workers = cores).
                threads: positive(
                    raw.inference_threads.unwrap_or((cores / workers).max(1)),
                    "inference_threads",
                )?,
                sessions: workers,
                ort_library: raw.ort_library,
                device: match raw.inference_device.as_deref().unwrap_or("cpu") {
                    "cpu" => Device::Cpu,
                    "cuda" => Device::Cuda,
                    other => {
                        return Err(Error::Config(format!("inference_device {other:?}: use cpu or cuda")));
                    }
                },
            },
            max_image_bytes: positive(raw.max_image_bytes.unwrap_or(32 << 20), "max_image_bytes")?,
            max_model_bytes: positive(raw.max_model_bytes.unwrap_or(512 << 20), "max_model_bytes")?,
            request_timeout: Duration::from_millis(positive(
                raw.request_timeout_ms.unwrap_or(30_000),
                "request_timeout_ms",
            )?),
            retry_after_s: raw.retry_after_s.unwrap_or(1),
            pipeline: PipelineConfig {
                decode: DecodeLimits { max_pixels: max_image_pixels, max_aspect_ratio },
                solver,
                confidence,
                min_confidence,
                sparse_min_confidence,
                sparse_threshold_px_at_640: sparse_threshold_px,
            },
            metrics_token: token(raw.metrics_token, "metrics_token (ASCORE_METRICS_TOKEN)")?,
            transport: TransportLimits {
                header_timeout: millis(raw.header_timeout_ms, defaults.header_timeout, "header_timeout_ms")?,
                body_timeout: millis(raw.body_timeout_ms, defaults.body_timeout, "body_timeout_ms")?,
                upload_timeout: millis(raw.upload_timeout_ms, defaults.upload_timeout, "upload_timeout_ms")?,
                drain_timeout: millis(raw.drain_timeout_ms, defaults.drain_timeout, "drain_timeout_ms")?,
                max_connections: positive(
                    raw.max_connections.unwrap_or(defaults.max_connections),
                    "max_connections",
                )?,
                max_connections_per_client: raw
                    .max_connections_per_client
                    .map_or(defaults.max_connections_per_client, |n| (n > 0).then_some(n)),
                max_requests_per_client: raw
                    .max_requests_per_client
                    .map_or(defaults.max_requests_per_client, |n| (n > 0).then_some(n)),
                max_body_reads: positive(
                    raw.max_body_reads.unwrap_or(defaults.max_body_reads),
                    "max_body_reads",
                )?,
                max_concurrent_uploads: positive(
                    raw.max_concurrent_uploads.unwrap_or(defaults.max_concurrent_uploads),
                    "max_concurrent_uploads",
                )?,
            },
            recent_answers: match raw.recent_answers.unwrap_or(DEFAULT_RECENT_ANSWERS) {
                n if n <= crate::status::MAX_RECENT_ANSWERS => n,
                n => {
                    return Err(Error::Config(format!(
                        "recent_answers must be at most {}, got {n}",
                        crate::status::MAX_RECENT_ANSWERS
                    )));
                }
            },
            scene_budget: LoadBudget {
                max_scenes: raw.max_loaded_scenes.filter(|&n| n > 0),
                max_bytes: raw.max_loaded_bytes.filter(|&n| n > 0),
            },
            store_poll_interval: match raw.store_poll_interval_ms.unwrap_or(0) {
                0 => None,
                // Each poll lists the folder and stats every file: on a network volume, more often than ten
                // times a second is load without benefit.
                ms if ms < MIN_STORE_POLL_INTERVAL_MS => {
                    return Err(Error::Config(format!(
                        "store_poll_interval_ms must be 0 (off) or at least {MIN_STORE_POLL_INTERVAL_MS}, got {ms}"
                    )));
                }
                ms => Some(Duration::from_millis(ms)),
            },
            jobs,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layers_override_in_order_and_defaults_fill_the_rest() {
        let file: RawConfig =
            toml::from_str("listen = \"0.0.0.0:9000\"\nworkers = 3\nqueue_depth = 5").expect("toml");
        let env = RawConfig::from_env(|k| (k == "ASCORE_WORKERS").then(|| "4".to_owned())).expect("env");
        let flags = RawConfig { scenes: Some("scenes".into()), ..RawConfig::default() };
        let config = ServeConfig::from_raw(file.overridden_by(env).overridden_by(flags)).expect("valid");
        assert_eq!(config.listen.to_string(), "0.0.0.0:9000");
        assert_eq!((config.workers, config.queue_depth), (4, 5));
        assert_eq!(config.scenes, ScenesFolder::Named(PathBuf::from("scenes")));
        assert_eq!(config.admin_token, None);
        assert_eq!(config.pipeline.solver.min_inliers, 10);
        assert_eq!(config.inference.kind, BackendKind::Tract);
        let file: RawConfig =
            toml::from_str("workers = 1\ninference_backend = \"ort\"\ninference_device = \"cuda\"")
                .expect("toml");
        if !cfg!(feature = "ort") {
            let error = ServeConfig::from_raw(file).expect_err("no ONNX Runtime in this build");
            assert!(error.to_string().contains("--features ort"), "{error}");
            return;
        }
        let config = ServeConfig::from_raw(file).expect("valid");
        assert_eq!((config.inference.kind, config.inference.device), (BackendKind::Ort, Device::Cuda));
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        assert_eq!(
            (config.inference.threads, config.inference.sessions),
            (cores, 1),
            "one worker gets every core"
        );
    }

    #[test]
    fn rejects_bad_values_with_the_key_named() {
        let bad = [
            RawConfig { listen: Some("localhost".into()), ..RawConfig::default() },
            RawConfig { workers: Some(0), ..RawConfig::default() },
            RawConfig { admin_token: Some("short".into()), ..RawConfig::default() },
            RawConfig { ransac_threshold_px: Some(f64::NAN), ..RawConfig::default() },
            RawConfig { inference_backend: Some("onnx".into()), ..RawConfig::default() },
            RawConfig { inference_device: Some("gpu".into()), ..RawConfig::default() },
            RawConfig { store_poll_interval_ms: Some(10), ..RawConfig::default() },
            RawConfig { scenes: Some("s3://bucket/scenes".into()), ..RawConfig::default() },
            RawConfig { min_confidence: Some(1.0), ..RawConfig::default() },
            RawConfig { max_image_aspect_ratio: Some(0.5), ..RawConfig::default() },
            RawConfig { body_timeout_ms: Some(0), ..RawConfig::default() },
            // A trainer without the encoder it maps with, a minimum that is not a percentage, no place for jobs.
            RawConfig { jobs_trainer: Some("ascore-train".into()), ..RawConfig::default() },
            RawConfig { jobs_min_accuracy_pct: Some(101.0), ..RawConfig::default() },
            RawConfig { jobs_concurrency: Some(0), ..RawConfig::default() },
            RawConfig { capture_max_expanded_bytes: Some(0), ..RawConfig::default() },
        ];
        for raw in bad {
            assert_eq!(ServeConfig::from_raw(raw).expect_err("invalid").code(), "invalid_config");
        }
        let error =
            RawConfig::from_env(|k| (k == "ASCORE_WORKERS").then(|| "many".to_owned())).expect_err("bad");
        assert!(error.to_string().contains("ASCORE_WORKERS"), "{error}");
        assert!(toml::from_str::<RawConfig>("listne = \"x\"").is_err(), "unknown keys are refused");
    }

    #[test]
    fn capture_jobs_are_off_by_default_and_the_trainer_command_is_split_into_words() {
        let config = ServeConfig::from_raw(RawConfig::default()).expect("defaults");
        assert_eq!((config.jobs.trainer, config.jobs.concurrency, config.jobs.max_attempts), (None, 1, 2));
        assert_eq!(config.jobs.limits.max_image_pixels, 40_000_000, "captures share the image pixel limit");
        let raw = RawConfig::from_env(|key| match key {
            "ASCORE_JOBS_TRAINER" => Some("python3  -m ascore_train.cli".to_owned()),
            "ASCORE_JOBS_ENCODER" => Some("/weights/alike-n.pth".to_owned()),
            _ => None,
        })
        .expect("env");
        let jobs = ServeConfig::from_raw(raw).expect("valid").jobs;
        assert_eq!(jobs.trainer, Some(vec!["python3".into(), "-m".into(), "ascore_train.cli".into()]));
        assert_eq!(jobs.encoder.as_deref(), Some(Path::new("/weights/alike-n.pth")));
    }

    /// Regression (issue 18): `ASCORE_QUERY_TOKEN=` (set but empty) silently left queries open.
    #[test]
    fn an_empty_token_is_refused_not_read_as_no_token() {
        for key in ["ASCORE_QUERY_TOKEN", "ASCORE_ADMIN_TOKEN", "ASCORE_METRICS_TOKEN"] {
            let raw = RawConfig::from_env(|k| (k == key).then(String::new)).expect("env");
            let error = ServeConfig::from_raw(raw).expect_err("empty token");
            assert!(error.to_string().contains("empty"), "{key}: {error}");
        }
    }

    #[test]
    fn transport_limits_default_and_zero_lifts_a_per_client_bound() {
        let config = ServeConfig::from_raw(RawConfig::default()).expect("valid");
        assert_eq!(config.transport, TransportLimits::default());
        let raw = RawConfig {
            max_requests_per_client: Some(0),
            max_connections_per_client: Some(3),
            drain_timeout_ms: Some(250),
            ..RawConfig::default()
        };
        let config = ServeConfig::from_raw(raw).expect("valid");
        assert_eq!(config.transport.max_requests_per_client, None);
        assert_eq!(config.transport.max_connections_per_client, Some(3));
        assert_eq!(config.transport.drain_timeout, Duration::from_millis(250));
    }
}
