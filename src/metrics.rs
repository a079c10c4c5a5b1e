//! Prometheus metrics: every name, label and bucket in one place.
//!
//! Conventions (prometheus.io/docs/practices/naming): base units (`_seconds`), `_total` counters, the `ascore_`
//! prefix. Label values are bounded: `scene` only takes registered scene ids (and is removed with the scene),
//! `stage`, `outcome`, `operation` and `code` take values from fixed sets.

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts, Registry,
    TextEncoder,
};

use crate::localize::Localization;

/// Pipeline stages timed per query (the `stage` label).
pub const STAGES: [&str; 5] = ["decode", "preprocess", "inference", "ransac", "total"];

/// The transports a query arrives by (the `transport` label).
pub const TRANSPORTS: [&str; 2] = ["http", "grpc"];

/// Why a query was not localized (the `reason` label): the answer's `reason.code` values.
pub const NOT_LOCALIZED_REASONS: [&str; 5] =
    ["no_valid_coordinates", "too_few_correspondences", "no_hypothesis", "too_few_inliers", "low_confidence"];

/// Latency buckets in seconds: 1 ms to 10 s.
const LATENCY_BUCKETS_S: [f64; 14] =
    [0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 7.5, 10.0];

/// The server's metrics. Cheap to clone (handles into one registry).
#[derive(Debug, Clone)]
pub struct Metrics {
    registry: Registry,
    /// `ascore_localize_stage_duration_seconds{scene, stage}`.
    pub stage_seconds: HistogramVec,
    /// `ascore_localize_requests_total{scene, outcome, transport}`; outcome `localized`, `not_localized` or
    /// `error`, transport `http` or `grpc`.
    pub localize_total: IntCounterVec,
    /// `ascore_localize_inlier_ratio{scene}` of localized queries.
    pub inlier_ratio: HistogramVec,
    /// `ascore_localize_confidence{scene}`: the answer's confidence, of every answered query (a refused pose
    /// counts with its confidence, the others with 0).
    pub confidence: HistogramVec,
    /// `ascore_localize_not_localized_total{scene, reason}`: why queries were not localized.
    pub not_localized_total: IntCounterVec,
    /// `ascore_http_errors_total{code}`: problem responses by stable code.
    pub errors_total: IntCounterVec,
    /// `ascore_grpc_errors_total{code}`: gRPC calls ended with an error status, by stable code.
    pub grpc_errors_total: IntCounterVec,
    /// `ascore_scene_operations_total{operation, outcome}`; operation `register`, `replace`, `delete`, and
    /// `sync_register`, `sync_replace`, `sync_delete` for changes another server made to a shared folder (`sync`,
    /// `error`: the folder could not be read).
    pub scene_operations_total: IntCounterVec,
    /// `ascore_scenes_loaded`: scenes whose model is in memory.
    pub scenes_loaded: IntGauge,
    /// `ascore_scenes_registered`: scenes registered, loaded or on the store only (`max_loaded_scenes`).
    pub scenes_registered: IntGauge,
    /// `ascore_scene_load_seconds{scene}`: loads of a scene on the store only by a query (the wait an evicted
    /// scene's next query adds).
    pub scene_load_seconds: HistogramVec,
    /// `ascore_scene_evictions_total`: models unloaded to fit the memory budget.
    pub scene_evictions_total: IntCounter,
    /// `ascore_http_requests_in_flight`.
    pub in_flight: IntGauge,
    /// `ascore_compute_queue_depth`: jobs admitted and waiting for a worker.
    pub queue_depth: IntGauge,
    /// `ascore_http_request_duration_seconds`: all requests, end to end inside the server.
    pub request_seconds: Histogram,
    /// `ascore_jobs{state}`: capture jobs now `queued`, `running` or `validating` ([`JOB_ACTIVE_STATES`]).
    pub jobs: prometheus::IntGaugeVec,
    /// `ascore_jobs_total{outcome}`: capture uploads refused (`rejected`) and jobs ended `done`, `failed` or
    /// `cancelled`.
    pub jobs_total: IntCounterVec,
    /// `ascore_job_duration_seconds{outcome}`: from a job's acceptance to its end, by outcome.
    pub job_seconds: HistogramVec,
}

/// The states a job counts in `ascore_jobs` (the others are final).
pub const JOB_ACTIVE_STATES: [&str; 3] = ["queued", "running", "validating"];

/// The `outcome` label of `ascore_jobs_total` and `ascore_job_duration_seconds` (the latter without `rejected`).
pub const JOB_OUTCOMES: [&str; 4] = ["done", "failed", "cancelled", "rejected"];

fn registered<T: prometheus::core::Collector + Clone + 'static>(registry: &Registry, metric: T) -> T {
    registry
        .register(Box::new(metric.clone()))
        .unwrap_or_else(|e| unreachable!("metric names are unique: {e}"));
    metric
}

impl Metrics {
    /// Creates the metrics in a fresh registry.
    pub fn new() -> Self {
        let registry = Registry::new();
        let latency =
            |name: &str, help: &str| HistogramOpts::new(name, help).buckets(LATENCY_BUCKETS_S.to_vec());
        let build = || -> prometheus::Result<Self> {
            Ok(Self {
                stage_seconds: registered(
                    &registry,
                    HistogramVec::new(
                        latency(
                            "ascore_localize_stage_duration_seconds",
                            "Time per pipeline stage of localize queries.",
                        ),
                        &["scene", "stage"],
                    )?,
                ),
                localize_total: registered(
                    &registry,
                    IntCounterVec::new(
                        Opts::new(
                            "ascore_localize_requests_total",
                            "Localize queries by scene, outcome and transport.",
                        ),
                        &["scene", "outcome", "transport"],
                    )?,
                ),
                inlier_ratio: registered(
                    &registry,
                    HistogramVec::new(
                        HistogramOpts::new(
                            "ascore_localize_inlier_ratio",
                            "Inlier ratio of localized queries.",
                        )
                        .buckets(vec![0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]),
                        &["scene"],
                    )?,
                ),
                confidence: registered(
                    &registry,
                    HistogramVec::new(
                        HistogramOpts::new(
                            "ascore_localize_confidence",
                            "Confidence of answered queries (probability of 10 cm / 5 deg).",
                        )
                        .buckets(vec![0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 1.0]),
                        &["scene"],
                    )?,
                ),
                not_localized_total: registered(
                    &registry,
                    IntCounterVec::new(
                        Opts::new(
                            "ascore_localize_not_localized_total",
                            "Queries answered without a pose, by scene and reason.",
                        ),
                        &["scene", "reason"],
                    )?,
                ),
                errors_total: registered(
                    &registry,
                    IntCounterVec::new(
                        Opts::new("ascore_http_errors_total", "Problem responses by code."),
                        &["code"],
                    )?,
                ),
                grpc_errors_total: registered(
                    &registry,
                    IntCounterVec::new(
                        Opts::new("ascore_grpc_errors_total", "gRPC error statuses by code."),
                        &["code"],
                    )?,
                ),
                scene_operations_total: registered(
                    &registry,
                    IntCounterVec::new(
                        Opts::new("ascore_scene_operations_total", "Scene management operations by outcome."),
                        &["operation", "outcome"],
                    )?,
                ),
                scenes_loaded: registered(
                    &registry,
                    IntGauge::new("ascore_scenes_loaded", "Scenes whose model is loaded.")?,
                ),
                scenes_registered: registered(
                    &registry,
                    IntGauge::new("ascore_scenes_registered", "Scenes registered, loaded or not.")?,
                ),
                scene_load_seconds: registered(
                    &registry,
                    HistogramVec::new(
                        HistogramOpts::new(
                            "ascore_scene_load_seconds",
                            "Loads of a scene that was not in memory, made by its query.",
                        )
                        .buckets(vec![0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0]),
                        &["scene"],
                    )?,
                ),
                scene_evictions_total: registered(
                    &registry,
                    IntCounter::new(
                        "ascore_scene_evictions_total",
                        "Models unloaded to fit the memory budget.",
                    )?,
                ),
                in_flight: registered(
                    &registry,
                    IntGauge::new("ascore_http_requests_in_flight", "HTTP requests being served.")?,
                ),
                queue_depth: registered(
                    &registry,
                    IntGauge::new("ascore_compute_queue_depth", "Jobs waiting for a compute worker.")?,
                ),
                request_seconds: registered(
                    &registry,
                    Histogram::with_opts(latency(
                        "ascore_http_request_duration_seconds",
                        "HTTP request duration inside the server.",
                    ))?,
                ),
                jobs: registered(
                    &registry,
                    prometheus::IntGaugeVec::new(
                        Opts::new("ascore_jobs", "Capture jobs by state (queued, running, validating)."),
                        &["state"],
                    )?,
                ),
                jobs_total: registered(
                    &registry,
                    IntCounterVec::new(
                        Opts::new(
                            "ascore_jobs_total",
                            "Capture uploads rejected and jobs ended, by outcome.",
                        ),
                        &["outcome"],
                    )?,
                ),
                job_seconds: registered(
                    &registry,
                    HistogramVec::new(
                        HistogramOpts::new(
                            "ascore_job_duration_seconds",
                            "Capture jobs from acceptance to their end, by outcome.",
                        )
                        .buckets(vec![10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0]),
                        &["outcome"],
                    )?,
                ),
                registry: registry.clone(),
            })
        };
        let metrics = build().unwrap_or_else(|e| unreachable!("metric definitions are valid: {e}"));
        // Every job series exists from the start at 0, with or without a trainer: a dashboard panel and an alert
        // read "no jobs" rather than "no data".
        for state in JOB_ACTIVE_STATES {
            metrics.jobs.with_label_values(&[state]).set(0);
        }
        for outcome in JOB_OUTCOMES {
            metrics.jobs_total.with_label_values(&[outcome]).inc_by(0);
        }
        for outcome in &JOB_OUTCOMES[..3] {
            let _ = metrics.job_seconds.with_label_values(&[outcome]);
        }
        metrics
    }

    /// Records a localize answer that came by `transport` (one of [`TRANSPORTS`]).
    pub fn observe_localization(&self, answer: &Localization, transport: &str) {
        let t = &answer.timings_ms;
        for (stage, value_ms) in STAGES.iter().zip([t.decode, t.preprocess, t.inference, t.ransac, t.total]) {
            self.stage_seconds.with_label_values(&[answer.scene.as_str(), stage]).observe(value_ms / 1e3);
        }
        let outcome = if answer.localized { "localized" } else { "not_localized" };
        self.localize_total.with_label_values(&[answer.scene.as_str(), outcome, transport]).inc();
        if answer.localized {
            self.inlier_ratio.with_label_values(&[answer.scene.as_str()]).observe(answer.inlier_ratio);
        }
        self.confidence.with_label_values(&[answer.scene.as_str()]).observe(answer.confidence);
        if let Some(reason) = &answer.reason {
            self.not_localized_total.with_label_values(&[answer.scene.as_str(), reason.code.as_str()]).inc();
        }
    }

    /// The scene gauges: registered scenes and those loaded.
    pub fn set_scene_counts(&self, registered: usize, loaded: usize) {
        self.scenes_registered.set(registered as i64);
        self.scenes_loaded.set(loaded as i64);
    }

    /// A query's load of `scene`: its duration and the evictions it made.
    pub fn observe_scene_load(&self, scene: &str, seconds: f64, evicted: usize) {
        self.scene_load_seconds.with_label_values(&[scene]).observe(seconds);
        self.scene_evictions_total.inc_by(evicted as u64);
    }

    /// Drops every series labelled with a deleted scene, so labels stay bounded by the registered scenes.
    pub fn forget_scene(&self, scene: &str) {
        // `remove_label_values` fails only for series that never existed (a scene never queried): nothing to do.
        for stage in STAGES {
            let _ = self.stage_seconds.remove_label_values(&[scene, stage]);
        }
        for outcome in ["localized", "not_localized", "error"] {
            for transport in TRANSPORTS {
                let _ = self.localize_total.remove_label_values(&[scene, outcome, transport]);
            }
        }
        let _ = self.inlier_ratio.remove_label_values(&[scene]);
        let _ = self.confidence.remove_label_values(&[scene]);
        let _ = self.scene_load_seconds.remove_label_values(&[scene]);
        for reason in NOT_LOCALIZED_REASONS {
            let _ = self.not_localized_total.remove_label_values(&[scene, reason]);
        }
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut buffer = Vec::new();
        // Encoding into a Vec cannot fail for well-formed metric families.
        let _ = TextEncoder::new().encode(&self.registry.gather(), &mut buffer);
        String::from_utf8(buffer).unwrap_or_default()
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}
