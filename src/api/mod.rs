//! The HTTP transport, and the only code that knows axum: the router ([`app`]), shared state, authentication,
//! body limits, the per-client bound and metrics middleware, and the connection loop with its bounded drain
//! ([`serve`], `transport`).
//!
//! Handlers stay thin: extract, validate at the edge, call one library function on the compute pool, map the
//! result. Errors leave through [`problem::Problem`] as RFC 9457 problem+json.

mod health;
mod localize;
pub mod openapi;
mod page;
pub mod problem;
mod scenes;
mod transport;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use axum::Router;
use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::HeaderMap;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};

use crate::Error;
use crate::compute::{ComputePool, GaugeGuard};
use crate::config::{ScenesFolder, ServeConfig};
use crate::metrics::Metrics;
use crate::scene::{SceneRegistry, SceneStore, bundled};
use crate::status::RecentAnswers;
use problem::{ErrorCode, Problem};
use tokio::sync::Semaphore;

/// What every handler shares.
#[derive(Debug, Clone)]
pub struct AppState {
    /// Registered scenes.
    pub registry: Arc<SceneRegistry>,
    /// Bounded blocking pool for CPU work.
    pub compute: ComputePool,
    /// Metrics.
    pub metrics: Metrics,
    /// Validated configuration.
    pub config: Arc<ServeConfig>,
    /// Set when shutdown begins: `/readyz` answers 503 while in-flight requests drain.
    pub draining: Arc<AtomicBool>,
    /// The status page's counts and recent answers per scene.
    pub recent: Arc<RecentAnswers>,
    /// When the state was opened (the status page's uptime).
    pub started: Instant,
    /// Places for localize bodies being received (`max_body_reads`): bodies arrive before a compute place is
    /// taken, so that a slow client holds one of these and never a worker or a queue slot (issue 18).
    body_reads: Arc<Semaphore>,
    /// Places for scene uploads being received or built (`max_concurrent_uploads`).
    uploads: Arc<Semaphore>,
    /// Requests in flight per client address (`max_requests_per_client`).
    client_requests: transport::PerClient,
}

impl AppState {
    /// Opens the scene directory and loads its scenes; scenes that fail to load are logged and skipped.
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
        let (registry, failures) = SceneRegistry::open(store, config.inference.clone())?;
        // A scene that does not load is skipped, but a runtime that cannot start (no ONNX Runtime library, no
        // CUDA provider) would fail every scene: that stops the server instead of serving nothing.
        if let Some((id, error)) = failures.iter().find(|(_, e)| e.code() == "invalid_config") {
            return Err(Error::Config(format!("scene {id}: {error}")));
        }
        for (id, error) in failures {
            tracing::error!(scene = %id, code = error.code(), %error, "scene not loaded");
        }
        let metrics = Metrics::new();
        metrics.scenes_loaded.set(registry.len() as i64);
        let compute =
            ComputePool::new(config.workers, config.queue_depth, config.retry_after_s, metrics.clone());
        Ok(Self {
            registry: Arc::new(registry),
            compute,
            metrics,
            body_reads: Arc::new(Semaphore::new(config.transport.max_body_reads)),
            uploads: Arc::new(Semaphore::new(config.transport.max_concurrent_uploads)),
            client_requests: transport::PerClient::default(),
            recent: Arc::new(RecentAnswers::new(config.recent_answers)),
            started: Instant::now(),
            config: Arc::new(config),
            draining: Arc::new(AtomicBool::new(false)),
        })
    }
}

/// Constant-time comparison, so that response timing does not reveal how much of a token matched.
fn tokens_equal(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token of an `Authorization: Bearer <token>` header. The scheme is case-insensitive (RFC 9110 section
/// 11.1), the token is not.
fn bearer(headers: &HeaderMap) -> Option<&str> {
    let value = headers.get(axum::http::header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim_start_matches(' '))
}

/// The request carries `expected` as its bearer token.
fn require_bearer(headers: &HeaderMap, expected: &str) -> Result<(), Error> {
    match bearer(headers) {
        Some(given) if tokens_equal(given, expected) => Ok(()),
        _ => Err(Error::Unauthorized),
    }
}

/// Management routes need the admin token; with none configured, management is refused.
pub(crate) fn require_admin(state: &AppState, headers: &HeaderMap) -> Result<(), Error> {
    require_bearer(headers, state.config.admin_token.as_deref().ok_or(Error::ManagementDisabled)?)
}

/// Query and read routes need the query token when one is configured.
pub(crate) fn require_query(state: &AppState, headers: &HeaderMap) -> Result<(), Error> {
    state.config.query_token.as_deref().map_or(Ok(()), |expected| require_bearer(headers, expected))
}

/// `/metrics` needs the metrics token when one is configured, else the query token's rule: scene ids are in
/// its labels, and they are no more public there than in `GET /v1/scenes`.
pub(crate) fn require_metrics(state: &AppState, headers: &HeaderMap) -> Result<(), Error> {
    match state.config.metrics_token.as_deref() {
        Some(expected) => require_bearer(headers, expected),
        None => require_query(state, headers),
    }
}

/// Refuses a body whose declared `Content-Length` is over `limit_bytes` before any of it is read, so that a
/// client sending `Expect: 100-continue` gets the 413 without uploading. Bodies without a length are cut off
/// at the limit while they are read.
pub(crate) fn check_declared_length(headers: &HeaderMap, limit_bytes: usize) -> Result<(), Error> {
    let declared = headers
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    match declared {
        Some(length) if length > limit_bytes as u64 => Err(Error::BodyTooLarge { limit_bytes }),
        _ => Ok(()),
    }
}

/// Longest time spent discarding the body of a refused request.
const DRAIN_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(5);

/// Reads and discards up to `limit_bytes` of a body that will not be used, chunk by chunk (no buffering), so
/// that a client still uploading when it is refused (unknown scene, bad token) reads the answer instead of a
/// reset connection. Gives up at the limit or after [`DRAIN_TIMEOUT`]. A client that sent `Expect:
/// 100-continue` is waiting for leave to upload: reading its body would give that leave (hyper sends `100
/// Continue` on the first read), so its body is left alone and the refusal goes out at once.
pub(crate) async fn drain(request: Request, limit_bytes: usize) {
    use http_body_util::BodyExt;
    let expects_continue = request
        .headers()
        .get(axum::http::header::EXPECT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("100-continue"));
    if expects_continue {
        return;
    }
    let mut body = request.into_body();
    let mut seen = 0usize;
    let _ = tokio::time::timeout(DRAIN_TIMEOUT, async {
        while let Some(Ok(frame)) = body.frame().await {
            seen += frame.data_ref().map_or(0, |d| d.len());
            if seen > limit_bytes {
                break;
            }
        }
    })
    .await;
}

/// Bounds requests in flight per client address, counts in-flight requests, times them, turns the router's own
/// error responses into problems and counts problem responses by code.
async fn observe(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let _in_flight = GaugeGuard::inc(&state.metrics.in_flight);
    let started = Instant::now();
    let client = transport::client_address(&request);
    let place = client.map(|address| {
        state.client_requests.try_take(address.ip(), state.config.transport.max_requests_per_client)
    });
    let response = if let Some(None) = place {
        // Drained like every refusal before the body (see `drain`), so that the client reads the 429.
        drain(request, state.config.max_image_bytes).await;
        Problem(Error::TooManyRequests { retry_after_s: state.config.retry_after_s }).into_response()
    } else {
        let method = request.method().clone();
        problem::as_problem(next.run(request).await, &method).await
    };
    drop(place);
    state.metrics.request_seconds.observe(started.elapsed().as_secs_f64());
    if let Some(ErrorCode(code)) = response.extensions().get::<ErrorCode>() {
        state.metrics.errors_total.with_label_values(&[code]).inc();
    }
    response
}

/// The router with every route and layer; tests can serve it on any listener.
pub fn app(state: AppState) -> Router {
    let image_limit = state.config.max_image_bytes;
    let model_limit = state.config.max_model_bytes;
    Router::new()
        .route(
            "/v1/scenes/{scene}/localize",
            post(localize::localize).layer(DefaultBodyLimit::max(image_limit)),
        )
        .route("/v1/scenes", get(scenes::list))
        .route(
            "/v1/scenes/{scene}",
            get(scenes::show)
                .put(scenes::register)
                .delete(scenes::remove)
                .layer(DefaultBodyLimit::max(model_limit)),
        )
        .route("/v1/status", get(page::status))
        .route("/", get(page::index))
        .route("/ui/{asset}", get(page::asset))
        .route("/metrics", get(health::metrics))
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/openapi.json", get(health::openapi))
        .fallback(health::not_found)
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .with_state(state)
}

/// Serves `app` on `listener` until `shutdown` resolves, then stops accepting and lets in-flight requests
/// finish for at most `drain_timeout`; connections still open then are closed.
pub async fn serve(
    state: AppState,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    let draining = state.draining.clone();
    let limits = state.config.transport.clone();
    let drain_timeout_ms = limits.drain_timeout.as_millis() as u64;
    let address = listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;
    tracing::info!(%address, scenes = state.registry.len(), "serving");
    let on_shutdown = move || {
        draining.store(true, Ordering::SeqCst);
        tracing::info!(drain_timeout_ms, "shutting down: draining in-flight requests");
    };
    let closed = transport::serve_connections(listener, app(state), &limits, shutdown, on_shutdown).await;
    tracing::info!(closed, "stopped");
    Ok(())
}
