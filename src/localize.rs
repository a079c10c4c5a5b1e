//! The localization pipeline, the one function every entry point calls (HTTP, the CLI's `localize` and `eval`):
//! decode, preprocess, infer, pair each cell's scene coordinate with its pixel, PnP-RANSAC, answer.
//!
//! It is synchronous and CPU-bound; async callers run it on the bounded blocking pool (`compute`). A valid query
//! that cannot be localized is an answer ([`Localization`] with `localized: false` and a typed reason), not an
//! error. Frames: the pose maps between the scene's world frame (metres) and the camera, whose axes are OpenCV's
//! (x right, y down, z forward) unless the request asks for OpenGL/ARKit axes (x right, y up, z backward).

use std::time::{Duration, Instant};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::decode::{DecodeLimits, decode_image};
use crate::geometry::estimate_absolute_pose;
use crate::geometry::{
    AbsolutePoseOptions, Camera, CameraFromWorld, PoseOutcome, StopReason, WorldFromCamera,
};
use crate::model::{SceneModel, preprocess};

/// Camera axis convention of the returned poses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AxisConvention {
    /// x right, y down, z forward (OpenCV, COLMAP, 7-Scenes).
    #[default]
    Opencv,
    /// x right, y up, z backward (OpenGL, ARKit, ARCore).
    Opengl,
}

impl AxisConvention {
    /// Parses `opencv`, `opengl` or its alias `arkit`.
    pub fn parse(value: &str) -> Result<Self, Error> {
        match value {
            "opencv" => Ok(Self::Opencv),
            "opengl" | "arkit" => Ok(Self::Opengl),
            other => Err(Error::InvalidRequest(format!("axes {other:?}: expected opencv, opengl or arkit"))),
        }
    }
}

/// Which pose directions the answer carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoseDirections {
    /// Include `world_from_camera` (camera to world).
    pub world_from_camera: bool,
    /// Include `camera_from_world` (world to camera).
    pub camera_from_world: bool,
}

impl Default for PoseDirections {
    fn default() -> Self {
        Self { world_from_camera: true, camera_from_world: true }
    }
}

impl PoseDirections {
    /// Parses a comma-separated list of `world_from_camera` and `camera_from_world`.
    pub fn parse(value: &str) -> Result<Self, Error> {
        let mut directions = Self { world_from_camera: false, camera_from_world: false };
        for name in value.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            match name {
                "world_from_camera" => directions.world_from_camera = true,
                "camera_from_world" => directions.camera_from_world = true,
                other => {
                    return Err(Error::InvalidRequest(format!(
                        "pose direction {other:?}: expected world_from_camera or camera_from_world"
                    )));
                }
            }
        }
        if !(directions.world_from_camera || directions.camera_from_world) {
            return Err(Error::InvalidRequest("no pose direction requested".into()));
        }
        Ok(directions)
    }
}

/// Per-query options.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LocalizeOptions {
    /// Axis convention of the returned camera frame.
    pub axes: AxisConvention,
    /// Directions returned.
    pub directions: PoseDirections,
}

/// Maps the pose's inlier count and ratio to the probability that the pose is within 10 cm / 5 deg:
/// `sigmoid(intercept + per_log_inlier * ln(inliers) + per_inlier_ratio * inlier_ratio)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ConfidenceModel {
    /// Intercept.
    pub intercept: f64,
    /// Weight of the natural log of the inlier count.
    pub per_log_inlier: f64,
    /// Weight of the inlier ratio in [0, 1].
    pub per_inlier_ratio: f64,
}

impl ConfidenceModel {
    /// Probability in [0, 1].
    pub fn confidence(&self, inliers: usize, inlier_ratio: f64) -> f64 {
        let z = self.intercept
            + self.per_log_inlier * (inliers.max(1) as f64).ln()
            + self.per_inlier_ratio * inlier_ratio;
        1.0 / (1.0 + (-z).exp())
    }
}

/// Pipeline settings shared by all queries of a server or a CLI run.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineConfig {
    /// Bounds on the uploaded image, checked from its header.
    pub decode: DecodeLimits,
    /// PnP-RANSAC options; the threshold is in pixels of the model's input image (as the trainer's
    /// `evaluate`, whose 10 px is the DSAC*/ACE convention at the network's input resolution).
    pub solver: AbsolutePoseOptions,
    /// Confidence calibration.
    pub confidence: ConfidenceModel,
    /// A pose whose confidence is below this is answered `localized: false` with reason `low_confidence`:
    /// RANSAC finds some consensus in any image (a black frame gets dozens of inliers from a network that
    /// answers one region for every cell), and a pose the server itself rates as unlikely is not one a client
    /// should act on (issue 18). Dense scenes only: the confidence is fitted on the dense demo, and sparse
    /// scenes, with a tenth of the correspondences, would all fall below it (`sparse_min_confidence`).
    pub min_confidence: f64,
    /// The same rule for sparse scenes; 0 (off) until a confidence is fitted on a sparse scene.
    pub sparse_min_confidence: f64,
    /// PnP-RANSAC threshold for sparse scenes, in pixels of a 640 px wide image (A-SCoRe's sparse setting is
    /// 12 px at 640x480), scaled to the model input's width; dense scenes use `solver`'s threshold.
    pub sparse_threshold_px_at_640: f64,
}

impl PipelineConfig {
    /// The solver options for a scene: `solver`, with the sparse threshold scaled to the input for sparse scenes.
    pub fn solver_for(&self, contract: &crate::model::Contract) -> AbsolutePoseOptions {
        if contract.sparse.is_none() {
            return self.solver.clone();
        }
        let threshold_px = self.sparse_threshold_px_at_640 * contract.input.width as f64 / 640.0;
        self.solver.clone().with_threshold(threshold_px)
    }

    /// The confidence below which a scene's poses are refused: `min_confidence` for dense scenes,
    /// `sparse_min_confidence` for sparse ones.
    pub fn min_confidence_for(&self, contract: &crate::model::Contract) -> f64 {
        if contract.sparse.is_none() { self.min_confidence } else { self.sparse_min_confidence }
    }
}

/// A rigid transform as a unit quaternion and a translation (metres).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct PoseJson {
    /// Unit quaternion (w, x, y, z), w >= 0.
    pub rotation_wxyz: [f64; 4],
    /// Translation in metres.
    pub translation: [f64; 3],
}

/// Why a valid query was not localized.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct NotLocalizedReason {
    /// Stable code: `no_valid_coordinates`, `too_few_correspondences`, `no_hypothesis`, `too_few_inliers` or
    /// `low_confidence`.
    pub code: String,
    /// Human-readable detail.
    pub message: String,
}

/// Wall time of each stage in milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, utoipa::ToSchema)]
pub struct StageTimings {
    /// Image decoding (and EXIF orientation).
    pub decode: f64,
    /// Grayscale, resize, normalisation.
    pub preprocess: f64,
    /// The network.
    pub inference: f64,
    /// PnP-RANSAC with refinement.
    pub ransac: f64,
    /// The whole pipeline.
    pub total: f64,
}

/// Solver counters, for diagnosis.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct SolverDiagnostics {
    /// Minimal samples drawn.
    pub iterations: usize,
    /// Local optimisations run.
    pub local_optimizations: usize,
    /// Final refinement iterations.
    pub refinement_iterations: usize,
    /// Why sampling stopped: `confident`, `max_iterations`, `time_budget` or `too_few_data`.
    #[schema(value_type = String)]
    pub stop_reason: StopReason,
    /// Inlier threshold in model-input pixels.
    pub threshold_px: f64,
}

/// The answer to a query. `localized: false` comes with a `reason` and null poses.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Localization {
    /// The scene queried.
    pub scene: String,
    /// The scene's mode: `dense` (coordinates per 8x8 cell) or `sparse` (coordinates at detected keypoints).
    pub mode: String,
    /// Whether a pose was found.
    pub localized: bool,
    /// Why not, when `localized` is false.
    pub reason: Option<NotLocalizedReason>,
    /// Camera axes of the returned poses: `opencv` or `opengl`.
    pub axes: AxisConvention,
    /// Camera-to-world transform (the camera's pose in the scene), when localized and requested.
    pub world_from_camera: Option<PoseJson>,
    /// World-to-camera transform (extrinsics), when localized and requested.
    pub camera_from_world: Option<PoseJson>,
    /// Camera centre in world coordinates (metres), when localized.
    pub camera_center: Option<[f64; 3]>,
    /// Correspondences that went into PnP-RANSAC (cells, or keypoints, with finite coordinates).
    pub correspondences: usize,
    /// Inliers of the returned pose (of the best hypothesis when not localized).
    pub inliers: usize,
    /// `inliers / correspondences`.
    pub inlier_ratio: f64,
    /// RMS reprojection error of the inliers, in pixels of the uploaded image; null when not localized.
    pub reprojection_rmse_px: Option<f64>,
    /// Probability in [0, 1] that the pose is within 10 cm and 5 deg of the truth (calibrated). When not
    /// localized: the refused pose's confidence for `low_confidence`, else 0.
    pub confidence: f64,
    /// Stage timings in milliseconds.
    pub timings_ms: StageTimings,
    /// Solver counters.
    pub solver: SolverDiagnostics,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

impl<To, Fr> From<&crate::geometry::Transform<To, Fr>> for PoseJson {
    fn from(transform: &crate::geometry::Transform<To, Fr>) -> Self {
        Self { rotation_wxyz: transform.quaternion_wxyz(), translation: transform.translation().into() }
    }
}

/// `camera_from_world` with the camera axes of `axes`: for OpenGL, the camera frame's y and z flip
/// (camera_gl_from_camera_cv = diag(1, -1, -1)); the world frame stays the scene's.
fn with_axes(camera_from_world: &CameraFromWorld, axes: AxisConvention) -> CameraFromWorld {
    match axes {
        AxisConvention::Opencv => *camera_from_world,
        AxisConvention::Opengl => {
            let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
            let (r, t) = (camera_from_world.rotation_matrix(), camera_from_world.translation());
            CameraFromWorld::try_from_matrix(flip * r, flip * t)
                .unwrap_or_else(|_| unreachable!("a reflection of two axes times a rotation is a rotation"))
        }
    }
}

/// Localizes one photo. `camera` holds the intrinsics of the uploaded (EXIF-oriented) image.
pub fn localize(
    scene_id: &str,
    model: &SceneModel,
    image_bytes: &[u8],
    camera: &Camera,
    options: &LocalizeOptions,
    config: &PipelineConfig,
) -> Result<Localization, Error> {
    let started = Instant::now();
    let image = decode_image(image_bytes, &config.decode)?;
    let decoded = Instant::now();
    let input = preprocess(&image, camera, &model.contract)?;
    let preprocessed = Instant::now();
    let found = model.correspondences(&input.image_b1hw)?;
    let inferred = Instant::now();
    let (pixels, points_world) = (found.pixels, found.points_world);
    let solver_options = config.solver_for(&model.contract);
    let outcome = estimate_absolute_pose(&input.camera, &pixels, &points_world, &solver_options)?;
    let solved = Instant::now();

    let stats = outcome.stats();
    let timings_ms = StageTimings {
        decode: ms(decoded - started),
        preprocess: ms(preprocessed - decoded),
        inference: ms(inferred - preprocessed),
        ransac: ms(solved - inferred),
        total: ms(solved - started),
    };
    let solver = SolverDiagnostics {
        iterations: stats.ransac.iterations,
        local_optimizations: stats.ransac.local_optimizations,
        refinement_iterations: stats.refinement_iterations,
        stop_reason: stats.ransac.stop,
        threshold_px: solver_options.ransac.threshold,
    };
    let mut answer = Localization {
        scene: scene_id.to_owned(),
        mode: model.contract.mode.clone(),
        localized: false,
        reason: None,
        axes: options.axes,
        world_from_camera: None,
        camera_from_world: None,
        camera_center: None,
        correspondences: pixels.len(),
        inliers: stats.ransac.num_inliers,
        inlier_ratio: stats.ransac.inlier_ratio,
        reprojection_rmse_px: None,
        confidence: 0.0,
        timings_ms,
        solver,
    };
    match outcome {
        PoseOutcome::Found(estimate) => {
            let confidence = config.confidence.confidence(estimate.num_inliers, estimate.inlier_ratio);
            answer.inliers = estimate.num_inliers;
            answer.inlier_ratio = estimate.inlier_ratio;
            answer.confidence = confidence;
            let min_confidence = config.min_confidence_for(&model.contract);
            if confidence < min_confidence {
                answer.reason = Some(NotLocalizedReason {
                    code: "low_confidence".to_owned(),
                    message: format!(
                        "the best pose ({} inliers, ratio {:.3}) has confidence {confidence:.3}, below the \
                         server's minimum of {min_confidence}",
                        estimate.num_inliers, estimate.inlier_ratio
                    ),
                });
                return Ok(answer);
            }
            let camera_from_world = with_axes(&estimate.camera_from_world, options.axes);
            let world_from_camera: WorldFromCamera = camera_from_world.inverse();
            if options.directions.camera_from_world {
                answer.camera_from_world = Some(PoseJson::from(&camera_from_world));
            }
            if options.directions.world_from_camera {
                answer.world_from_camera = Some(PoseJson::from(&world_from_camera));
            }
            // Residuals were measured in the resized input; report them in the uploaded image's pixels.
            let input_per_upload_px =
                (input.camera.fx() / camera.fx() * input.camera.fy() / camera.fy()).sqrt();
            answer.localized = true;
            answer.camera_center = Some(world_from_camera.translation().into());
            answer.reprojection_rmse_px = Some(estimate.reprojection_rmse_px / input_per_upload_px);
        }
        PoseOutcome::NotFound { reason, .. } => {
            // No finite coordinate at all is the network's failure, not the solver's: its own code.
            let code = if pixels.is_empty() { "no_valid_coordinates" } else { reason.code() };
            answer.reason = Some(NotLocalizedReason { code: code.to_owned(), message: reason.to_string() });
        }
    }
    Ok(answer)
}
