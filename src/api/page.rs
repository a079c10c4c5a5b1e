//! The built-in status page: `GET /` (HTML), `GET /ui/{asset}` (its script and style sheet) and its data,
//! `GET /v1/status`.
//!
//! The assets are compiled into the binary (`include_str!` of `src/api/page/`), written by hand without a
//! build step or a third-party library, and refer to nothing outside this server: the page works offline, and
//! its Content-Security-Policy forbids anything else. The page and its assets hold no data and are served to
//! anyone, like `/openapi.json`; the data endpoint follows the query token, which the page asks for when the
//! endpoint answers 401 and sends as a bearer token (kept in the tab's `sessionStorage` only).

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Response};

use super::AppState;
use super::problem::{Problem, ProblemDetails};
use crate::Error;
use crate::status::StatusReport;

const INDEX_HTML: &str = include_str!("page/index.html");
const APP_JS: &str = include_str!("page/app.js");
const APP_CSS: &str = include_str!("page/app.css");

/// Only this server's own script, style sheet and API; photos picked in the form are read as `blob:` URLs.
const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
     connect-src 'self'; img-src 'self' blob: data:; form-action 'none'; base-uri 'none'; frame-ancestors 'none'";

fn static_response(content_type: &'static str, body: &'static str) -> Response {
    let mut response = body.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    // Assets change with the binary; `no-cache` revalidates them instead of keeping a stale page after an upgrade.
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    headers.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    headers.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CONTENT_SECURITY_POLICY));
    response
}

/// The page.
pub async fn index() -> Response {
    static_response("text/html; charset=utf-8", INDEX_HTML)
}

/// The page's script and style sheet.
pub async fn asset(Path(asset): Path<String>) -> Result<Response, Problem> {
    match asset.as_str() {
        "app.js" => Ok(static_response("text/javascript; charset=utf-8", APP_JS)),
        "app.css" => Ok(static_response("text/css; charset=utf-8", APP_CSS)),
        _ => {
            Err(Problem(Error::RouteNotFound(format!("/ui/{}", asset.chars().take(100).collect::<String>()))))
        }
    }
}

/// The status page's data: per scene, the mode, input size and contract accuracy, counts of answers, the last
/// answers (`recent_answers`) with their latency percentiles and camera positions, and the mapping cameras,
/// positions seen from above.
#[utoipa::path(get, path = "/v1/status", tag = "health", responses(
    (status = 200, description = "Scenes, counts and recent answers", body = StatusReport),
    (status = 401, description = "Missing or wrong query token", body = ProblemDetails, content_type = "application/problem+json"),
), security((), ("bearer" = [])))]
pub async fn status(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Json<StatusReport>, Problem> {
    Ok(Json(state.service.status(super::bearer(&headers))?))
}
