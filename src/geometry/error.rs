//! Errors of the geometry layer: inputs that no solver can work with.
//!
//! A valid input for which no pose is found is not an error; see [`super::NoPoseReason`].

/// Invalid input to a geometry function. Each variant names what is wrong and where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// A camera parameter is not finite, or a focal length is not positive.
    #[error("invalid camera intrinsics: {0}")]
    InvalidIntrinsics(String),
    /// The 2D and 3D point lists differ in length.
    #[error("{pixels} image points but {points} scene points")]
    LengthMismatch {
        /// Number of 2D observations.
        pixels: usize,
        /// Number of 3D scene points.
        points: usize,
    },
    /// Correspondence `index` has a NaN or infinite coordinate.
    #[error("correspondence {index} has a non-finite coordinate")]
    NonFinite {
        /// Index into the correspondence list.
        index: usize,
    },
    /// Observation `index` lies where the lens model cannot be inverted (far outside its field of view).
    #[error("observation {index} cannot be undistorted with the camera's lens model")]
    Undistortion {
        /// Index into the correspondence list.
        index: usize,
    },
    /// A rotation given from outside is not orthonormal with determinant +1, or not finite.
    #[error("invalid rotation: {0}")]
    InvalidRotation(String),
    /// An estimator option is out of its documented range.
    #[error("invalid solver option: {0}")]
    InvalidOptions(String),
}
