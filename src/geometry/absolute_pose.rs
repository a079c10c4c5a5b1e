//! Absolute pose from 2D-3D correspondences: the solver every pose the server returns comes from.
//!
//! Two methods share the input validation, the P3P minimal solver and the refinement:
//! - [`PoseMethod::LoRansac`] (default): LO-RANSAC with SPRT verification ([`super::ransac`]), local optimisation
//!   by truncated-loss Levenberg-Marquardt in shrinking bands, and a final Cauchy-loss refinement on the inliers
//!   with a scale set from the measured inlier noise.
//! - [`PoseMethod::DsacStar`]: the DSAC*/ACE test-time RANSAC (64 hypotheses from 4-point-consistent P3P samples,
//!   soft inlier count, arg-max, re-fitting on hard inliers until the inlier set stops growing), to reproduce the
//!   paper's pipeline side by side. Unlike the original, its resampling is bounded by the time budget.

use std::time::{Duration, Instant};

use nalgebra::{Vector2, Vector3};

use super::correspondences::{Columns, Correspondences};
use super::p3p::p3p;
use super::ransac::{self, Estimator, RansacOptions, RansacStats, StopReason, serialize_ms};
use super::refine::{RefineOptions, RobustLoss, refine_pose};
use super::rng::Rng;
use super::transform::CameraFromWorld;
use super::{Camera, GeometryError};

/// Correspondences needed by P3P plus one to tell its roots apart.
pub const MIN_CORRESPONDENCES: usize = 4;

/// Which robust estimator to run.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum PoseMethod {
    /// LO-RANSAC with SPRT and nonlinear refinement.
    #[default]
    LoRansac,
    /// The DSAC*/ACE test-time scheme.
    DsacStar(DsacStarOptions),
}

/// Options of the DSAC*-compatible mode (defaults are DSAC*'s and ACE's test-time values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DsacStarOptions {
    /// Number of hypotheses. Default 64.
    pub hypotheses: usize,
    /// Soft inlier count `sum(1 - sigmoid(beta (e - tau)))` uses `beta = inlier_beta_scale / tau`. Default 5.
    pub inlier_beta_scale: f64,
    /// Reprojection errors are clamped at this value (px) when scoring. Default 100.
    pub max_reprojection_px: f64,
    /// Upper bound of refinement rounds (re-fit on hard inliers). Default 100.
    pub max_refinement_rounds: usize,
    /// Upper bound of 4-point samples per hypothesis (DSAC* allows 1e6). Default 1 000 000.
    pub max_tries_per_hypothesis: usize,
}

impl Default for DsacStarOptions {
    fn default() -> Self {
        Self {
            hypotheses: 64,
            inlier_beta_scale: 5.0,
            max_reprojection_px: 100.0,
            max_refinement_rounds: 100,
            max_tries_per_hypothesis: 1_000_000,
        }
    }
}

/// Options of [`estimate_absolute_pose`]. Defaults in [`AbsolutePoseOptions::default`].
#[derive(Debug, Clone, PartialEq)]
pub struct AbsolutePoseOptions {
    /// Robust loop options; `ransac.threshold` is the inlier threshold in pixels (default 10 px, the DSAC*/ACE
    /// convention for scene coordinate regression), `ransac.max_duration` the time budget of the whole solve.
    pub ransac: RansacOptions,
    /// Refinement run as local optimisation on each hypothesis that beats the best so far, in four stages whose
    /// loss is the reprojection error truncated at 3x, 1.5x, 1x and again 1x the inlier threshold (the `loss`
    /// field is ignored). Default: at most 5 iterations per stage, relative tolerances 1e-6.
    pub local_refinement: RefineOptions,
    /// Refinement of the winner on its inliers. Default: Cauchy loss, 25 iterations; its scale is replaced by
    /// the noise-adapted one below when that is set.
    pub final_refinement: RefineOptions,
    /// When set, the final Cauchy scale is this multiple of the inlier noise `sigma`, estimated from the median
    /// inlier residual (the norm of a 2D isotropic Gaussian has median `1.1774 sigma`) and clamped to
    /// `[0.5 px, threshold / 2]`. Default 3: a fixed 1 px scale (PoseLib's default) down-weights ordinary 1 px
    /// inliers as much as outliers and cost 20-30 % in rotation accuracy on the dense benchmark, measured against
    /// 2 and 4; a scale tied to the measured noise keeps that balance at other noise levels.
    pub final_scale_noise_multiple: Option<f64>,
    /// A pose with fewer inliers is reported as not found. Default 12.
    pub min_inliers: usize,
    /// Which estimator runs. Default LO-RANSAC.
    pub method: PoseMethod,
}

impl Default for AbsolutePoseOptions {
    fn default() -> Self {
        let ransac = RansacOptions::default();
        Self {
            // Local optimisation only has to bring a hypothesis close to its optimum; the final refinement
            // polishes the winner. Looser tolerances here halved the solve time at 100 % inliers.
            local_refinement: RefineOptions {
                loss: RobustLoss::Truncated { threshold_px: ransac.threshold },
                max_iterations: 5,
                relative_cost_tolerance: 1e-6,
                step_tolerance: 1e-6,
                ..RefineOptions::default()
            },
            final_refinement: RefineOptions::default(),
            final_scale_noise_multiple: Some(3.0),
            ransac,
            min_inliers: 12,
            method: PoseMethod::LoRansac,
        }
    }
}

impl AbsolutePoseOptions {
    /// The same options with another inlier threshold (px); local optimisation bands scale with it.
    pub fn with_threshold(mut self, threshold_px: f64) -> Self {
        self.ransac.threshold = threshold_px;
        self
    }

    /// Checks every option against its documented range.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let r = &self.ransac;
        let bad = |what: String| Err(GeometryError::InvalidOptions(what));
        if !(r.threshold.is_finite() && r.threshold > 0.0) {
            return bad(format!("threshold must be finite and positive, got {}", r.threshold));
        }
        if !(r.confidence > 0.0 && r.confidence < 1.0) {
            return bad(format!("confidence must be in (0, 1), got {}", r.confidence));
        }
        if r.max_iterations == 0 {
            return bad("max_iterations must be at least 1".into());
        }
        if let Some(sprt) = r.sprt {
            let fraction = |v: f64| v > 0.0 && v < 1.0;
            if !(fraction(sprt.initial_delta)
                && fraction(sprt.initial_epsilon)
                && sprt.model_cost.is_finite()
                && sprt.model_cost > 0.0
                && sprt.models_per_sample.is_finite()
                && sprt.models_per_sample > 0.0)
            {
                return bad(format!("invalid SPRT options {sprt:?}"));
            }
        }
        {
            let scale = match self.final_refinement.loss {
                RobustLoss::Trivial => 1.0,
                RobustLoss::Cauchy { scale_px } => scale_px,
                RobustLoss::Truncated { threshold_px } => threshold_px,
            };
            if !(scale.is_finite() && scale > 0.0) {
                return bad(format!("final refinement loss scale must be finite and positive, got {scale}"));
            }
        }
        if let Some(m) = self.final_scale_noise_multiple
            && !(m.is_finite() && m > 0.0)
        {
            return bad(format!("final_scale_noise_multiple must be finite and positive, got {m}"));
        }
        if let PoseMethod::DsacStar(d) = self.method
            && (d.hypotheses == 0 || !(d.inlier_beta_scale > 0.0) || !(d.max_reprojection_px > r.threshold))
        {
            return bad(format!("invalid DSAC* options {d:?}"));
        }
        Ok(())
    }
}

/// A pose that explains the correspondences, with what is needed to judge it.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEstimate {
    /// The estimated pose.
    pub camera_from_world: CameraFromWorld,
    /// Correspondences with reprojection error below the threshold under the final pose.
    pub num_inliers: usize,
    /// `num_inliers` over all correspondences.
    pub inlier_ratio: f64,
    /// Per correspondence, whether it is an inlier of the final pose.
    pub inlier_mask: Vec<bool>,
    /// Root mean square reprojection error of the inliers, in pixels.
    pub reprojection_rmse_px: f64,
    /// How the solve went.
    pub stats: SolveStats,
}

/// Why no pose was returned for valid input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, thiserror::Error)]
#[serde(tag = "code", rename_all = "snake_case")]
pub enum NoPoseReason {
    /// Fewer correspondences than the minimal solver needs.
    #[error("{available} correspondences, at least {required} needed")]
    TooFewCorrespondences {
        /// Correspondences given.
        available: usize,
        /// Correspondences required.
        required: usize,
    },
    /// No sample gave a pose with the sampled points in front of the camera: the points are degenerate
    /// (coincident, collinear) or inconsistent.
    #[error("no minimal sample produced a valid pose (degenerate or inconsistent correspondences)")]
    NoHypothesis,
    /// The best pose explains too few correspondences (for example when the points would have to lie behind
    /// the camera).
    #[error("best pose has {inliers} inliers, at least {required} needed")]
    TooFewInliers {
        /// Inliers of the best pose.
        inliers: usize,
        /// Inliers required (`min_inliers`).
        required: usize,
    },
}

impl NoPoseReason {
    /// Stable snake_case code, the same as the serialised `code` tag.
    pub fn code(&self) -> &'static str {
        match self {
            NoPoseReason::TooFewCorrespondences { .. } => "too_few_correspondences",
            NoPoseReason::NoHypothesis => "no_hypothesis",
            NoPoseReason::TooFewInliers { .. } => "too_few_inliers",
        }
    }
}

/// The answer for valid input: a pose, or the reason there is none.
#[derive(Debug, Clone, PartialEq)]
pub enum PoseOutcome {
    /// A pose was found.
    Found(PoseEstimate),
    /// No pose was found.
    NotFound {
        /// Why.
        reason: NoPoseReason,
        /// How the solve went.
        stats: SolveStats,
    },
}

impl PoseOutcome {
    /// The estimate, if a pose was found.
    pub fn estimate(&self) -> Option<&PoseEstimate> {
        match self {
            PoseOutcome::Found(e) => Some(e),
            PoseOutcome::NotFound { .. } => None,
        }
    }

    /// Statistics of the solve.
    pub fn stats(&self) -> &SolveStats {
        match self {
            PoseOutcome::Found(e) => &e.stats,
            PoseOutcome::NotFound { stats, .. } => stats,
        }
    }
}

/// Statistics of one solve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SolveStats {
    /// The robust loop's counters (for DSAC*: `iterations` counts 4-point samples, `models` hypotheses).
    pub ransac: RansacStats,
    /// Iterations of the final refinement (DSAC*: summed over refinement rounds).
    pub refinement_iterations: usize,
    /// Wall time of the whole solve, validation included.
    #[serde(serialize_with = "serialize_ms")]
    pub elapsed: Duration,
}

/// Estimates `camera_from_world` from image observations `pixels` (of the distorted image, in px) and scene
/// points `points_world` (m). Invalid input (mismatched lengths, non-finite values, bad options) is an error;
/// valid input always gives a [`PoseOutcome`].
pub fn estimate_absolute_pose(
    camera: &Camera,
    pixels: &[Vector2<f64>],
    points_world: &[Vector3<f64>],
    options: &AbsolutePoseOptions,
) -> Result<PoseOutcome, GeometryError> {
    let start = Instant::now();
    options.validate()?;
    let data = Correspondences::new(camera, pixels, points_world)?;
    Ok(estimate_prepared(&data, options, start))
}

/// Share of the time budget given to the sampling loop; the final refinement may use the rest.
const SAMPLING_SHARE_OF_BUDGET: f64 = 0.9;

/// [`estimate_absolute_pose`] on validated correspondences; `start` is when the solve's clock started.
fn estimate_prepared(data: &Correspondences, options: &AbsolutePoseOptions, start: Instant) -> PoseOutcome {
    let deadline = options.ransac.max_duration.map(|d| start + d);
    let sampling_deadline = options.ransac.max_duration.map(|d| start + d.mul_f64(SAMPLING_SHARE_OF_BUDGET));
    let n = data.len();
    let not_found = |reason, mut stats: SolveStats| {
        stats.elapsed = start.elapsed();
        PoseOutcome::NotFound { reason, stats }
    };
    if n < MIN_CORRESPONDENCES {
        let stats = SolveStats {
            ransac: RansacStats::empty(StopReason::TooFewData),
            refinement_iterations: 0,
            elapsed: Duration::ZERO,
        };
        return not_found(
            NoPoseReason::TooFewCorrespondences { available: n, required: MIN_CORRESPONDENCES },
            stats,
        );
    }
    // The verification order is shuffled with a seed of its own, derived from the sampler's.
    let shuffled = Columns::shuffled(data, options.ransac.seed ^ 0x5EED_0F0D_E5ED);
    let estimator = AbsolutePoseEstimator { data, shuffled, local_refinement: options.local_refinement };
    let (best, ransac_stats, refinement_iterations) = match options.method {
        PoseMethod::LoRansac => {
            let (best, stats) = ransac::ransac_until(&estimator, &options.ransac, sampling_deadline);
            (best, stats, 0)
        }
        PoseMethod::DsacStar(d) => dsacstar(&estimator, &options.ransac, &d, sampling_deadline, deadline),
    };
    let mut stats = SolveStats { ransac: ransac_stats, refinement_iterations, elapsed: Duration::ZERO };
    let Some(mut camera_from_world) = best else {
        return not_found(NoPoseReason::NoHypothesis, stats);
    };
    let threshold_sq = options.ransac.threshold * options.ransac.threshold;
    if matches!(options.method, PoseMethod::LoRansac) {
        let inliers = data.inlier_indices(&camera_from_world, threshold_sq);
        if inliers.len() >= MIN_CORRESPONDENCES {
            let mut final_refinement = options.final_refinement;
            if let (Some(multiple), RobustLoss::Cauchy { .. }) =
                (options.final_scale_noise_multiple, final_refinement.loss)
            {
                let sigma = inlier_noise_px(data, &camera_from_world, &inliers);
                // Not clamp(): its bounds cross for thresholds below 1 px, and then the threshold wins.
                let scale_px = (multiple * sigma).max(0.5).min(0.5 * options.ransac.threshold);
                final_refinement.loss = RobustLoss::Cauchy { scale_px };
            }
            let (refined, summary) =
                refine_pose(data, &inliers, camera_from_world, &final_refinement, deadline);
            camera_from_world = refined;
            stats.refinement_iterations = summary.iterations;
        }
    }
    let (rotation, translation) = (camera_from_world.rotation_matrix(), camera_from_world.translation());
    let mut inlier_mask = Vec::with_capacity(n);
    let mut sum_sq = 0.0;
    let mut num_inliers = 0;
    for i in 0..n {
        let r2 = data.residual_sq(&rotation, &translation, i);
        let inlier = r2 < threshold_sq;
        inlier_mask.push(inlier);
        if inlier {
            num_inliers += 1;
            sum_sq += r2;
        }
    }
    if num_inliers < options.min_inliers.max(MIN_CORRESPONDENCES) {
        let reason = NoPoseReason::TooFewInliers {
            inliers: num_inliers,
            required: options.min_inliers.max(MIN_CORRESPONDENCES),
        };
        return not_found(reason, stats);
    }
    stats.elapsed = start.elapsed();
    PoseOutcome::Found(PoseEstimate {
        camera_from_world,
        num_inliers,
        inlier_ratio: num_inliers as f64 / n as f64,
        inlier_mask,
        reprojection_rmse_px: (sum_sq / num_inliers as f64).sqrt(),
        stats,
    })
}

/// Robust noise estimate (px): median inlier residual norm over 1.1774, the median of the norm of a 2D isotropic
/// Gaussian with unit standard deviation per axis.
fn inlier_noise_px(data: &Correspondences, camera_from_world: &CameraFromWorld, inliers: &[usize]) -> f64 {
    let (rotation, translation) = (camera_from_world.rotation_matrix(), camera_from_world.translation());
    let mut norms: Vec<f64> =
        inliers.iter().map(|&i| data.residual_sq(&rotation, &translation, i).sqrt()).collect();
    if norms.is_empty() {
        return 0.0;
    }
    let mid = norms.len() / 2;
    let (_, median, _) = norms.select_nth_unstable_by(mid, f64::total_cmp);
    *median / 1.1774
}

/// P3P hypotheses scored by reprojection error in pixels.
struct AbsolutePoseEstimator<'a> {
    data: &'a Correspondences,
    shuffled: Columns,
    local_refinement: RefineOptions,
}

impl Estimator for AbsolutePoseEstimator<'_> {
    type Model = CameraFromWorld;
    const SAMPLE_SIZE: usize = 3;

    fn num_data(&self) -> usize {
        self.data.len()
    }

    fn solve(&self, sample: &[usize], models: &mut Vec<CameraFromWorld>) {
        let d = self.data;
        let bearings = [d.bearings[sample[0]], d.bearings[sample[1]], d.bearings[sample[2]]];
        let points = [d.points_world[sample[0]], d.points_world[sample[1]], d.points_world[sample[2]]];
        p3p(&bearings, &points, models);
    }

    #[inline(always)]
    fn residual_sq(&self, model: &CameraFromWorld, index: usize) -> f64 {
        self.data.residual_sq(model.rotation().matrix(), &model.translation(), index)
    }

    #[inline]
    fn verification_residuals_sq(&self, model: &CameraFromWorld, start: usize, out: &mut [f64]) {
        self.shuffled.residuals_sq(model.rotation().matrix(), &model.translation(), start, out);
    }

    fn refine(
        &self,
        model: &CameraFromWorld,
        threshold_sq: f64,
        deadline: Option<Instant>,
    ) -> CameraFromWorld {
        // Iterated local optimisation with a shrinking band (Lebeda, Matas and Chum, "Fixing the Locally
        // Optimized RANSAC", BMVC 2012): a rough pose from a noisy minimal sample is first pulled in by the
        // correspondences within a wider band, then the band narrows to the threshold. Each stage minimises the
        // reprojection error truncated at its band.
        let threshold_px = threshold_sq.sqrt();
        let mut pose = *model;
        let mut last_count = 0;
        for multiple in LO_BAND_MULTIPLES {
            let band_px = threshold_px * multiple;
            let inliers = self.data.inlier_indices(&pose, band_px * band_px);
            if inliers.len() < MIN_CORRESPONDENCES {
                break;
            }
            // A narrower band holding as many correspondences as the last one almost always selects the same set
            // (the bands are nested; the pose moved only by the last fit): skip the fit. At 100 % inliers this
            // leaves one stage of four.
            if inliers.len() == last_count {
                continue;
            }
            last_count = inliers.len();
            let options = RefineOptions {
                loss: RobustLoss::Truncated { threshold_px: band_px },
                ..self.local_refinement
            };
            pose =
                refine_pose(self.data, &evenly_spaced(&inliers, LO_MAX_POINTS), pose, &options, deadline).0;
        }
        pose
    }
}

/// Local optimisation fits at most this many of the band's correspondences (evenly spaced through them): it
/// only has to find the inlier set, and the final refinement uses all inliers. This made local optimisation
/// on 19 200 correspondences about 5x cheaper; 2 048 points already pin the pose to well under a pixel.
const LO_MAX_POINTS: usize = 2048;

/// At most `max` of `indices`, evenly spaced (deterministic; the order of the data is arbitrary).
fn evenly_spaced(indices: &[usize], max: usize) -> Vec<usize> {
    if indices.len() <= max {
        return indices.to_vec();
    }
    (0..max).map(|k| indices[k * indices.len() / max]).collect()
}

/// Bands of the local optimisation stages, in multiples of the inlier threshold. The second stage at the
/// threshold itself lets the inlier set grow once more after the first fit at it.
const LO_BAND_MULTIPLES: [f64; 4] = [3.0, 1.5, 1.0, 1.0];

/// The DSAC*/ACE test-time RANSAC. `stats.iterations` counts 4-point samples, `models` hypotheses and
/// `local_optimizations` re-fitting rounds; the third value is the LM iterations of those rounds. Sampling stops
/// at `sampling_deadline`, re-fitting at `deadline`.
fn dsacstar(
    estimator: &AbsolutePoseEstimator<'_>,
    options: &RansacOptions,
    dsac: &DsacStarOptions,
    sampling_deadline: Option<Instant>,
    deadline: Option<Instant>,
) -> (Option<CameraFromWorld>, RansacStats, usize) {
    let start = Instant::now();
    let data = estimator.data;
    let n = data.len();
    let tau = options.threshold;
    let tau_sq = tau * tau;
    let mut rng = Rng::seed_from_u64(options.seed);
    let mut stats = RansacStats::empty(StopReason::Confident);
    let mut hypotheses = Vec::with_capacity(dsac.hypotheses);
    let mut sample = [0usize; 4];
    let mut candidates = Vec::with_capacity(4);
    'hypotheses: for _ in 0..dsac.hypotheses {
        let mut found = false;
        for _ in 0..dsac.max_tries_per_hypothesis {
            if stats.iterations.is_multiple_of(64) && sampling_deadline.is_some_and(|d| Instant::now() >= d) {
                stats.stop = StopReason::TimeBudget;
                break 'hypotheses;
            }
            stats.iterations += 1;
            rng.distinct_indices(n, &mut sample);
            candidates.clear();
            estimator.solve(&sample[..3], &mut candidates);
            // DSAC* keeps the P3P root that explains the fourth point, and only if all four reproject within tau.
            if let Some(h) =
                candidates.iter().find(|m| sample.iter().all(|&i| estimator.residual_sq(m, i) < tau_sq))
            {
                hypotheses.push(*h);
                found = true;
                break;
            }
        }
        if !found {
            stats.stop = StopReason::MaxIterations;
        }
    }
    stats.models = hypotheses.len();
    let beta = dsac.inlier_beta_scale / tau;
    let soft_score = |m: &CameraFromWorld| -> f64 {
        (0..n)
            .map(|i| {
                let e = estimator.residual_sq(m, i).sqrt().min(dsac.max_reprojection_px);
                1.0 - 1.0 / (1.0 + (-beta * (e - tau)).exp())
            })
            .sum()
    };
    let scores: Vec<f64> = hypotheses.iter().map(soft_score).collect();
    let Some(winner) = (0..hypotheses.len()).max_by(|&a, &b| scores[a].total_cmp(&scores[b])) else {
        stats.elapsed = start.elapsed();
        return (None, stats, 0);
    };
    let mut pose = hypotheses[winner];
    let mut inliers = data.inlier_indices(&pose, tau_sq);
    let mut best_count = MIN_CORRESPONDENCES;
    let mut refinement_iterations = 0;
    let least_squares = RefineOptions { loss: RobustLoss::Trivial, ..RefineOptions::default() };
    for _ in 0..dsac.max_refinement_rounds {
        if inliers.len() <= best_count {
            break;
        }
        best_count = inliers.len();
        stats.local_optimizations += 1;
        let (refined, summary) = refine_pose(data, &inliers, pose, &least_squares, deadline);
        pose = refined;
        refinement_iterations += summary.iterations;
        inliers = data.inlier_indices(&pose, tau_sq);
    }
    let (score, num_inliers) = ransac::msac_score(estimator, &pose, tau_sq);
    stats.score = score;
    stats.num_inliers = num_inliers;
    stats.inlier_ratio = num_inliers as f64 / n as f64;
    stats.elapsed = start.elapsed();
    (Some(pose), stats, refinement_iterations)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_pose_codes_are_the_serialised_tags() {
        let reasons = [
            NoPoseReason::TooFewCorrespondences { available: 2, required: 4 },
            NoPoseReason::NoHypothesis,
            NoPoseReason::TooFewInliers { inliers: 3, required: 12 },
        ];
        for reason in reasons {
            let json = serde_json::to_value(reason).expect("serialises");
            assert_eq!(json["code"], reason.code());
        }
    }
}
