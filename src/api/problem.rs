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
        Error::SceneNotFound(_) | Error::RouteNotFound(_) => StatusCode::NOT_FOUND,
        Error::BodyTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
        Error::ImageTooLarge { .. } | Error::InvalidModel(_) | Error::InvalidContract(_) => {
            StatusCode::UNPROCESSABLE_ENTITY
        }
        Error::Overloaded { .. } | Error::Timeout { .. } => StatusCode::SERVICE_UNAVAILABLE,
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
        if let Error::Overloaded { retry_after_s } = self.0 {
            headers.insert(header::RETRY_AFTER, HeaderValue::from(retry_after_s));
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
