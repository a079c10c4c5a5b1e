//! The HTTP mapping of [`Error`]: RFC 9457 problem details (`application/problem+json`) with the error's
//! stable `code`, a status per code, `Retry-After` on 503 and `WWW-Authenticate` on 401.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::Error;

/// Problem details as sent (RFC 9457 section 3, with the `code` extension member).
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ProblemDetails {
    /// URI identifying the problem type: `urn:ascore:problem:<code>`.
    #[serde(rename = "type")]
    pub kind: String,
    /// Short summary of the problem type.
    pub title: String,
    /// HTTP status code.
    pub status: u16,
    /// What went wrong in this occurrence.
    pub detail: String,
    /// Stable machine-readable code (the same as in `type`).
    pub code: String,
}

/// An error on its way out as an HTTP response.
#[derive(Debug)]
pub struct Problem(pub Error);

impl From<Error> for Problem {
    fn from(error: Error) -> Self {
        Self(error)
    }
}

/// HTTP status of each error.
pub fn status(error: &Error) -> StatusCode {
    match error {
        Error::Geometry(_)
        | Error::InvalidRequest(_)
        | Error::InvalidSceneId { .. }
        | Error::InvalidImage(_) => StatusCode::BAD_REQUEST,
        Error::Unauthorized => StatusCode::UNAUTHORIZED,
        Error::ManagementDisabled => StatusCode::FORBIDDEN,
        Error::SceneNotFound(_) | Error::RouteNotFound(_) | Error::JobNotFound(_) => StatusCode::NOT_FOUND,
        Error::JobEnded { .. } => StatusCode::CONFLICT,
        Error::CapturesDisabled => StatusCode::NOT_IMPLEMENTED,
        Error::MethodNotAllowed(_) => StatusCode::METHOD_NOT_ALLOWED,
        Error::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        Error::BodyTimeout { .. } => StatusCode::REQUEST_TIMEOUT,
        Error::TooManyRequests { .. } => StatusCode::TOO_MANY_REQUESTS,
        Error::BodyTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
        Error::ImageTooLarge { .. }
        | Error::ImageShape { .. }
        | Error::InvalidModel(_)
        | Error::InvalidContract(_)
        | Error::InvalidCapture(_) => StatusCode::UNPROCESSABLE_ENTITY,
        Error::Overloaded { .. } | Error::Timeout { .. } | Error::StoreUnavailable(_) => {
            StatusCode::SERVICE_UNAVAILABLE
        }
        Error::Io { .. }
        | Error::Format { .. }
        | Error::Config(_)
        | Error::Inference(_)
        | Error::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

impl Problem {
    /// The problem details body.
    pub fn details(&self) -> ProblemDetails {
        let status = status(&self.0);
        let code = self.0.code();
        ProblemDetails {
            kind: format!("urn:ascore:problem:{code}"),
            title: status.canonical_reason().unwrap_or("Error").to_owned(),
            status: status.as_u16(),
            detail: self.0.to_string(),
            code: code.to_owned(),
        }
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let details = self.details();
        if details.status >= 500 {
            tracing::error!(code = details.code, detail = details.detail, "request failed");
        } else {
            tracing::debug!(code = details.code, detail = details.detail, "request refused");
        }
        let body = serde_json::to_vec(&details).unwrap_or_default();
        let mut response = (status(&self.0), body).into_response();
        let headers = response.headers_mut();
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static("application/problem+json"));
        if let Error::Overloaded { retry_after_s } | Error::TooManyRequests { retry_after_s } = self.0 {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(retry_after_s));
        }
        if let Error::BodyTimeout { .. } = self.0 {
            // The connection's framing is unknown after a cut-off body: the client must reconnect.
            headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        if let Error::Timeout { .. } = self.0 {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(1));
        }
        if let Error::Unauthorized = self.0 {
            headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        // The error-counting middleware reads the code back from here.
        response.extensions_mut().insert(ErrorCode(self.0.code()));
        response
    }
}

/// The stable code of a problem response, attached for the metrics middleware.
#[derive(Debug, Clone, Copy)]
pub struct ErrorCode(pub &'static str);

/// Largest body of a router-made error response read back to become a problem's `detail`.
const ROUTER_DETAIL_BYTES: usize = 1024;

/// A response the router or an extractor made for an error (405 for a method a route lacks, 400 for an
/// unparsable path, 415, ...: empty or plain text) as problem+json like every other error, its headers
/// (`Allow`) kept. Successes, problems, and error answers a handler made on purpose with a typed body (the JSON
/// of `/readyz` while draining) pass unchanged.
pub async fn as_problem(response: Response, method: &axum::http::Method) -> Response {
    let status = response.status();
    let typed_body = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| !v.starts_with("text/plain"));
    if !(status.is_client_error() || status.is_server_error())
        || response.extensions().get::<ErrorCode>().is_some()
        || typed_body
    {
        return response;
    }
    let (parts, body) = response.into_parts();
    let text = axum::body::to_bytes(body, ROUTER_DETAIL_BYTES)
        .await
        .map(|bytes| String::from_utf8_lossy(&bytes).trim().to_owned())
        .unwrap_or_default();
    let detail = if text.is_empty() { status.canonical_reason().unwrap_or("error").to_owned() } else { text };
    let error = match status {
        StatusCode::METHOD_NOT_ALLOWED => Error::MethodNotAllowed(method.to_string()),
        StatusCode::NOT_FOUND => Error::RouteNotFound(detail),
        StatusCode::UNSUPPORTED_MEDIA_TYPE => Error::UnsupportedMediaType(detail),
        status if status.is_client_error() => Error::InvalidRequest(detail),
        _ => Error::Internal(detail),
    };
    let mut problem = Problem(error).into_response();
    for (name, value) in &parts.headers {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            problem.headers_mut().insert(name.clone(), value.clone());
        }
    }
    problem
}
