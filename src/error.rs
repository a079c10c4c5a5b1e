//! The crate's error type: every fault a caller can see, each with a stable machine-readable code.
//!
//! Transports map it once (the command line prints `error[code]: message` and exits non-zero). A valid query
//! that finds no pose is not an error; see [`crate::geometry::PoseOutcome`].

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
        ];
        let codes: Vec<&str> = errors.iter().map(Error::code).collect();
        assert_eq!(
            codes,
            ["non_finite_correspondence", "invalid_solver_options", "io_error", "invalid_file_format"]
        );
        assert!(errors[2].to_string().starts_with("a.json: "));
    }
}
