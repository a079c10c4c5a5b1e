//! The gRPC mapping of [`Error`]: a status code per error (the gRPC counterpart of its HTTP status), the error's
//! message, and its stable `code` both as a `google.rpc.ErrorInfo` in the status details (reason = the code,
//! domain `ascore`) and as the `ascore-code` metadata entry; overload carries a `google.rpc.RetryInfo`.

use std::time::Duration;

use tonic::{Code, Status};
use tonic_types::{ErrorDetails, StatusExt};

use crate::Error;

/// The domain of the `ErrorInfo` details.
pub const ERROR_DOMAIN: &str = "ascore";
/// The metadata entry holding the stable code.
pub const CODE_METADATA: &str = "ascore-code";

/// gRPC status code of each error (the same classes as the HTTP statuses of `api::problem::status`).
pub fn code(error: &Error) -> Code {
    match error {
        Error::Geometry(_)
        | Error::InvalidRequest(_)
        | Error::InvalidSceneId { .. }
        | Error::InvalidImage(_)
        | Error::ImageTooLarge { .. }
        | Error::ImageShape { .. }
        | Error::InvalidModel(_)
        | Error::InvalidContract(_)
        | Error::InvalidCapture(_)
        | Error::UnsupportedMediaType(_) => Code::InvalidArgument,
        Error::Unauthorized => Code::Unauthenticated,
        Error::ManagementDisabled => Code::PermissionDenied,
        Error::SceneNotFound(_) | Error::RouteNotFound(_) | Error::JobNotFound(_) => Code::NotFound,
        Error::MethodNotAllowed(_) | Error::CapturesDisabled => Code::Unimplemented,
        Error::JobEnded { .. } => Code::FailedPrecondition,
        Error::BodyTooLarge { .. } | Error::Overloaded { .. } | Error::TooManyRequests { .. } => {
            Code::ResourceExhausted
        }
        Error::BodyTimeout { .. } | Error::Timeout { .. } => Code::DeadlineExceeded,
        Error::StoreUnavailable(_) => Code::Unavailable,
        Error::Io { .. }
        | Error::Format { .. }
        | Error::Config(_)
        | Error::Inference(_)
        | Error::Internal(_) => Code::Internal,
    }
}

/// The status sent for `error`, counted in `ascore_grpc_errors_total`.
pub fn counted(metrics: &crate::metrics::Metrics, error: Error) -> Status {
    metrics.grpc_errors_total.with_label_values(&[error.code()]).inc();
    status(error)
}

/// The status sent for `error`.
pub fn status(error: Error) -> Status {
    let stable = error.code();
    let mut details = ErrorDetails::with_error_info(stable, ERROR_DOMAIN, []);
    if let Error::Overloaded { retry_after_s } | Error::TooManyRequests { retry_after_s } = error {
        details.set_retry_info(Some(Duration::from_secs(retry_after_s)));
    }
    let mut status = Status::with_error_details(code(&error), error.to_string(), details);
    if let Ok(value) = stable.parse() {
        status.metadata_mut().insert(CODE_METADATA, value);
    }
    status
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stable_code_travels_in_the_details_and_the_metadata() {
        let sent = status(Error::Overloaded { retry_after_s: 2 });
        assert_eq!(sent.code(), Code::ResourceExhausted);
        let details = sent.get_error_details();
        let info = details.error_info().expect("ErrorInfo");
        assert_eq!((info.reason.as_str(), info.domain.as_str()), ("overloaded", ERROR_DOMAIN));
        assert_eq!(details.retry_info().and_then(|r| r.retry_delay), Some(Duration::from_secs(2)));
        assert_eq!(sent.metadata().get(CODE_METADATA).and_then(|v| v.to_str().ok()), Some("overloaded"));
        assert_eq!(status(Error::SceneNotFound("x".into())).code(), Code::NotFound);
        assert_eq!(status(Error::StoreUnavailable("x".into())).code(), Code::Unavailable);
    }
}
