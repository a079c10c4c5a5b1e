//! Geometry: cameras, rigid transforms, minimal solvers, robust estimation and refinement.
//!
//! Pure functions on nalgebra types; no I/O, no allocation-heavy state, no knowledge of models or HTTP.
//! Frames and units: scene points in metres in the world frame, pixels in the image, camera axes as in OpenCV.

pub mod absolute_pose;
pub mod camera;
pub mod correspondences;
mod error;
pub mod p3p;
pub mod plan;
pub mod ransac;
pub mod refine;
pub mod rng;
pub mod transform;

pub use absolute_pose::{
    AbsolutePoseOptions, DsacStarOptions, NoPoseReason, PoseEstimate, PoseMethod, PoseOutcome, SolveStats,
    estimate_absolute_pose,
};
pub use camera::{BrownConrady, Camera};
pub use correspondences::Correspondences;
pub use error::GeometryError;
pub use plan::PlanView;
pub use ransac::{RansacOptions, RansacStats, SprtOptions, StopReason};
pub use refine::{RefineOptions, RobustLoss};
pub use transform::{CameraFromWorld, Transform, WorldFromCamera, frame};
