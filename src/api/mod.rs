//! The HTTP transport, and the only code that knows axum: the router ([`app`]), the HTTP state around the
//! [`Service`], the bearer token's extraction (its check is the service's), body limits, the per-client bound and
//! metrics middleware, the status page, capture jobs (`jobs`), and the connection loop with its bounded drain ([`serve`], `transport`).
//!
//! Handlers stay thin: extract (headers, path, query, the body's wire format), call one [`Service`] method, map
//! the result. Errors leave through [`problem::Problem`] as RFC 9457 problem+json.

mod health;
mod jobs;
mod localize;
pub mod openapi;
mod page;
pub mod problem;
mod scenes;
mod transport;

use std::sync::Arc;
use std::time::Instant;

use axum::Router;
use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::HeaderMap;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};

use crate::Error;
use crate::compute::GaugeGuard;
use crate::config::ServeConfig;
use crate::service::Service;
use problem::{ErrorCode, Problem};
use tokio::sync::Semaphore;

/// What every handler shares: the transport-free [`Service`] and the HTTP transport's own bounds.
#[derive(Debug, Clone)]
pub struct AppState {
    /// Scenes, compute, metrics, configuration and the operations on them.
    pub service: Service,
    /// Places for localize bodies being received (`max_body_reads`): bodies arrive before a compute place is
    /// taken, so that a slow client holds one of these and never a worker or a queue slot (issue 18).
    body_reads: Arc<Semaphore>,
    /// Requests in flight per client address (`max_requests_per_client`).
    client_requests: transport::PerClient,
}

impl AppState {
    /// Opens the service ([`Service::open`]) and the HTTP transport's bounds around it.
    pub fn open(config: ServeConfig) -> Result<Self, Error> {
        Ok(Self::new(Service::open(config)?))
    }

    /// The HTTP state around an opened service.
    pub fn new(service: Service) -> Self {
        Self {
            body_reads: Arc::new(Semaphore::new(service.config.transport.max_body_reads)),
            client_requests: transport::PerClient::default(),
            service,
        }
    }
}

/// The token of an `Authorization: Bearer <token>` header.
pub(crate) fn bearer(headers: &HeaderMap) -> Option<&str> {
    crate::service::bearer_token(headers.get(axum::http::header::AUTHORIZATION)?.to_str().ok()?)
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
    let (config, metrics) = (&state.service.config, &state.service.metrics);
    let _in_flight = GaugeGuard::inc(&metrics.in_flight);
    let started = Instant::now();
    let client = transport::client_address(&request);
    let place = client.map(|address| {
        state.client_requests.try_take(address.ip(), config.transport.max_requests_per_client)
    });
    let response = if let Some(None) = place {
        // Drained like every refusal before the body (see `drain`), so that the client reads the 429.
        drain(request, config.max_image_bytes).await;
        Problem(Error::TooManyRequests { retry_after_s: config.retry_after_s }).into_response()
    } else {
        let method = request.method().clone();
        problem::as_problem(next.run(request).await, &method).await
    };
    drop(place);
    metrics.request_seconds.observe(started.elapsed().as_secs_f64());
    if let Some(ErrorCode(code)) = response.extensions().get::<ErrorCode>() {
        metrics.errors_total.with_label_values(&[code]).inc();
    }
    response
}

/// The router with every route and layer; tests can serve it on any listener.
pub fn app(state: AppState) -> Router {
    let image_limit = state.service.config.max_image_bytes;
    let model_limit = state.service.config.max_model_bytes;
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
        .route("/v1/scenes/{scene}/captures", post(jobs::submit))
        .route("/v1/jobs", get(jobs::list))
        .route("/v1/jobs/{job}", get(jobs::show).delete(jobs::cancel))
        .route("/v1/jobs/{job}/events", get(jobs::events))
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
    let service = state.service.clone();
    let limits = service.config.transport.clone();
    let drain_timeout_ms = limits.drain_timeout.as_millis() as u64;
    let address = listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;
    tracing::info!(%address, scenes = service.registry.len(), "serving");
    let on_shutdown = move || {
        service.begin_draining();
        tracing::info!(drain_timeout_ms, "shutting down: draining in-flight requests");
    };
    let closed = transport::serve_connections(listener, app(state), &limits, shutdown, on_shutdown).await;
    tracing::info!(closed, "stopped");
    Ok(())
}
