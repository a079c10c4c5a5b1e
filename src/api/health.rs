//! Liveness, readiness, metrics exposition and the OpenAPI document.

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;

use super::AppState;
use super::problem::Problem;
use crate::Error;
use crate::service::Scope;

/// Readiness answer.
#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct Readiness {
    /// `ready` or `draining`.
    pub status: String,
    /// Scenes loaded.
    pub scenes: usize,
}

/// The process is alive.
#[utoipa::path(get, path = "/healthz", tag = "health", responses((status = 200, description = "Alive", body = String)))]
pub async fn healthz() -> &'static str {
    "ok\n"
}

/// The server accepts queries (503 while shutting down).
#[utoipa::path(get, path = "/readyz", tag = "health", responses(
    (status = 200, description = "Ready", body = Readiness),
    (status = 503, description = "Draining before shutdown", body = Readiness),
))]
pub async fn readyz(State(state): State<AppState>) -> impl IntoResponse {
    let draining = state.service.is_draining();
    let body = Readiness {
        status: if draining { "draining" } else { "ready" }.into(),
        scenes: state.service.registry.len(),
    };
    (if draining { StatusCode::SERVICE_UNAVAILABLE } else { StatusCode::OK }, Json(body))
}

/// Prometheus text exposition.
#[utoipa::path(get, path = "/metrics", tag = "health", responses(
    (status = 200, description = "Prometheus text format", body = String, content_type = "text/plain"),
    (status = 401, description = "Missing or wrong metrics token (or query token when no metrics token is set)", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
), security((), ("bearer" = [])))]
pub async fn metrics(
    State(state): State<AppState>,
    headers: axum::http::HeaderMap,
) -> Result<impl IntoResponse, Problem> {
    state.service.authorize(Scope::Metrics, super::bearer(&headers))?;
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], state.service.metrics.render()))
}

/// This API's OpenAPI 3.1 document.
pub async fn openapi() -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "application/json")], super::openapi::spec_json())
}

/// Unknown routes, answered as problem+json too.
pub async fn not_found(uri: axum::http::Uri) -> Problem {
    Problem(Error::RouteNotFound(uri.path().chars().take(200).collect()))
}
