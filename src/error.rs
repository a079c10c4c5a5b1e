//! The crate's error type: every fault a caller can see, each with a stable machine-readable code.
//!
//! Transports map it once: the command line prints `error[code]: message` and exits non-zero, HTTP answers RFC 9457
//! problem+json (`api::problem`). A valid query that finds no pose is not an error; see
//! [`crate::geometry::PoseOutcome`] and [`crate::localize::Localization`].

use std::path::PathBuf;

use crate::geometry::GeometryError;

/// A fault with a stable code (see [`Error::code`]).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Input to the geometry layer is invalid (intrinsics, correspondences, options).
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A file does not have the expected format.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The configuration is invalid (file, environment or flags).
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A request is malformed: a missing or unparsable field, an unknown option.
    #[error("{0}")]
    InvalidRequest(String),
    /// The route exists but not for this method.
    #[error("method {0} is not allowed on this route; see /openapi.json")]
    MethodNotAllowed(String),
    /// The request's media type is not one the route reads.
    #[error("unsupported media type: {0}")]
    UnsupportedMediaType(String),
    /// The client did not send the request body within the configured time.
    #[error("the request body did not arrive within {timeout_ms} ms")]
    BodyTimeout {
        /// The configured limit in milliseconds.
        timeout_ms: u64,
    },
    /// This client address has as many requests in flight as the server allows one client.
    #[error("too many requests in flight from this client; retry after {retry_after_s} s")]
    TooManyRequests {
        /// Suggested wait before retrying, in seconds.
        retry_after_s: u64,
    },
    /// No route matches the request path.
    #[error("no route for {0}; see /openapi.json")]
    RouteNotFound(String),
    /// A scene id does not match the safe pattern (see [`crate::scene::SceneId`]).
    #[error("invalid scene id {id:?}: {reason}")]
    InvalidSceneId {
        /// The rejected id, as given.
        id: String,
        /// Why it is rejected.
        reason: &'static str,
    },
    /// No scene is registered under this id.
    #[error("scene {0:?} is not registered")]
    SceneNotFound(String),
    /// The uploaded bytes are not a decodable JPEG or PNG image.
    #[error("invalid image: {0}")]
    InvalidImage(String),
    /// The image decodes to more pixels than allowed (decompression bombs).
    #[error("image is {width}x{height} = {pixels} pixels, more than the limit of {max_pixels}", pixels = u64::from(*width) * u64::from(*height))]
    ImageTooLarge {
        /// Width in pixels (after EXIF orientation).
        width: u32,
        /// Height in pixels.
        height: u32,
        /// The configured limit.
        max_pixels: u64,
    },
    /// The image's shape is outside what the pipeline serves (too elongated to resize within bounded memory).
    #[error("image is {width}x{height}: the longer side may be at most {max_aspect_ratio} times the shorter")]
    ImageShape {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// The configured limit.
        max_aspect_ratio: f64,
    },
    /// A request body is larger than the route allows.
    #[error("request body is larger than the limit of {limit_bytes} bytes")]
    BodyTooLarge {
        /// The route's limit in bytes.
        limit_bytes: usize,
    },
    /// An uploaded model is not a usable ONNX graph (not ONNX, unsupported ops, wrong output shape).
    #[error("invalid model: {0}")]
    InvalidModel(String),
    /// An uploaded model has no ascore contract or one the server cannot serve.
    #[error("invalid model contract: {0}")]
    InvalidContract(String),
    /// A bearer token is missing or wrong.
    #[error("missing or invalid bearer token")]
    Unauthorized,
    /// Management is disabled because no admin token is configured.
    #[error("scene management is disabled: no admin token is configured (set ASCORE_ADMIN_TOKEN)")]
    ManagementDisabled,
    /// All workers are busy and the queue is full; retry later.
    #[error("server is overloaded; retry after {retry_after_s} s")]
    Overloaded {
        /// Suggested wait before retrying, in seconds.
        retry_after_s: u64,
    },
    /// The request did not finish within the configured time.
    #[error("request did not finish within {timeout_ms} ms")]
    Timeout {
        /// The configured limit in milliseconds.
        timeout_ms: u64,
    },
    /// The scenes store could not be read while a query needed a scene from it (a shared volume unmounted or
    /// unreachable): the query may succeed once the store is back.
    #[error("the scenes store is unavailable: {0}")]
    StoreUnavailable(String),
    /// An uploaded capture archive is refused (issue 17): an entry outside the capture folder, a link, more
    /// entries or expanded bytes than allowed, an image over the pixel limit, a truncated archive, or a layout,
    /// pose or intrinsics the trainer's check rejects.
    #[error("invalid capture: {0}")]
    InvalidCapture(String),
    /// The server runs no mapping jobs: no trainer is configured (`jobs_trainer`).
    #[error("capture uploads are disabled: no trainer is configured (set jobs_trainer, ASCORE_JOBS_TRAINER)")]
    CapturesDisabled,
    /// No job has this id.
    #[error("job {0:?} does not exist")]
    JobNotFound(String),
    /// The job has already ended, so it cannot be cancelled.
    #[error("job {id:?} has already ended ({state})")]
    JobEnded {
        /// The job.
        id: String,
        /// Its final state.
        state: &'static str,
    },
    /// The model runtime failed on a valid input (a bug or a resource problem, not the client's fault).
    #[error("inference failed: {0}")]
    Inference(String),
    /// An unexpected internal failure (a worker panicked, a lock was poisoned).
    #[error("internal error: {0}")]
    Internal(String),
}

impl Error {
    /// Stable snake_case code, part of the public contract (scripts and clients match on it).
    pub fn code(&self) -> &'static str {
        match self {
            Error::Geometry(GeometryError::InvalidIntrinsics(_)) => "invalid_intrinsics",
            Error::Geometry(GeometryError::LengthMismatch { .. }) => "correspondence_length_mismatch",
            Error::Geometry(GeometryError::NonFinite { .. }) => "non_finite_correspondence",
            Error::Geometry(GeometryError::Undistortion { .. }) => "undistortion_failed",
            Error::Geometry(GeometryError::InvalidRotation(_)) => "invalid_rotation",
            Error::Geometry(GeometryError::InvalidOptions(_)) => "invalid_solver_options",
            Error::Io { .. } => "io_error",
            Error::Format { .. } => "invalid_file_format",
            Error::Config(_) => "invalid_config",
            Error::InvalidRequest(_) => "invalid_request",
            Error::RouteNotFound(_) => "route_not_found",
            Error::MethodNotAllowed(_) => "method_not_allowed",
            Error::UnsupportedMediaType(_) => "unsupported_media_type",
            Error::BodyTimeout { .. } => "body_timeout",
            Error::TooManyRequests { .. } => "too_many_requests",
            Error::InvalidSceneId { .. } => "invalid_scene_id",
            Error::SceneNotFound(_) => "scene_not_found",
            Error::InvalidImage(_) => "invalid_image",
            Error::ImageTooLarge { .. } => "image_too_large",
            Error::ImageShape { .. } => "unsupported_image_shape",
            Error::BodyTooLarge { .. } => "body_too_large",
            Error::InvalidModel(_) => "invalid_model",
            Error::InvalidContract(_) => "invalid_contract",
            Error::Unauthorized => "unauthorized",
            Error::ManagementDisabled => "management_disabled",
            Error::Overloaded { .. } => "overloaded",
            Error::Timeout { .. } => "timeout",
            Error::StoreUnavailable(_) => "store_unavailable",
            Error::InvalidCapture(_) => "invalid_capture",
            Error::CapturesDisabled => "captures_disabled",
            Error::JobNotFound(_) => "job_not_found",
            Error::JobEnded { .. } => "job_ended",
            Error::Inference(_) => "inference_failed",
            Error::Internal(_) => "internal",
        }
    }

    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }

    /// A format error in `path`.
    pub fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Format { path: path.into(), message: message.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_stable_snake_case() {
        let errors = [
            Error::from(GeometryError::NonFinite { index: 3 }),
            Error::from(GeometryError::InvalidOptions("x".into())),
            Error::io("a.json", std::io::Error::from(std::io::ErrorKind::NotFound)),
            Error::format("a.json", "bad"),
            Error::SceneNotFound("kitchen".into()),
            Error::ImageTooLarge { width: 20000, height: 20000, max_pixels: 1 << 26 },
            Error::StoreUnavailable("scenes: input/output error".into()),
        ];
        let codes: Vec<&str> = errors.iter().map(Error::code).collect();
        assert_eq!(
            codes,
            [
                "non_finite_correspondence",
                "invalid_solver_options",
                "io_error",
                "invalid_file_format",
                "scene_not_found",
                "image_too_large",
                "store_unavailable"
            ]
        );
        assert!(errors[2].to_string().starts_with("a.json: "));
        assert!(errors[5].to_string().contains("400000000 pixels"));
    }
}
