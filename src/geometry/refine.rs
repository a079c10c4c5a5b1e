//! Nonlinear refinement of an absolute pose on SE(3).
//!
//! Levenberg-Marquardt on the reprojection error in pixels, with an optional robust loss applied by iteratively
//! reweighted least squares (the weights are the loss derivative, as in Ceres and PoseLib). The pose is updated by
//! a left perturbation in the camera frame: `x_cam' = exp([w]x) x_cam + dt`, i.e. `R' = exp(w) R`,
//! `t' = exp(w) t + dt`.

use std::time::Instant;

use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};

use super::correspondences::Correspondences;
use super::transform::CameraFromWorld;

/// Robust loss `rho(s)` of a squared residual `s` (px^2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustLoss {
    /// `rho(s) = s`: least squares.
    Trivial,
    /// `rho(s) = c^2 ln(1 + s / c^2)` with scale `c` in px; down-weights residuals beyond a few `c`.
    Cauchy {
        /// Scale `c` in pixels.
        scale_px: f64,
    },
    /// `rho(s) = min(s, tau^2)`: only residuals below `tau` (px) take part, as MSAC scores them.
    Truncated {
        /// Threshold `tau` in pixels.
        threshold_px: f64,
    },
}

impl RobustLoss {
    #[inline(always)]
    fn cost_and_weight(&self, s: f64) -> (f64, f64) {
        match *self {
            RobustLoss::Trivial => (s, 1.0),
            RobustLoss::Cauchy { scale_px } => {
                let c2 = scale_px * scale_px;
                let ratio = s / c2;
                (c2 * ratio.ln_1p(), 1.0 / (1.0 + ratio))
            }
            RobustLoss::Truncated { threshold_px } => {
                let t2 = threshold_px * threshold_px;
                if s < t2 { (s, 1.0) } else { (t2, 0.0) }
            }
        }
    }
}

/// Options of [`refine_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    /// Loss on squared pixel residuals. Default: Cauchy with a 1 px scale (PoseLib's final bundle adjustment).
    pub loss: RobustLoss,
    /// Maximum number of accepted or rejected LM steps. Default 25.
    pub max_iterations: usize,
    /// Stop when the relative cost decrease of an accepted step is below this. Default 1e-10.
    pub relative_cost_tolerance: f64,
    /// Stop when the step (radians and metres) is below this. Default 1e-9 (PoseLib: 1e-8).
    pub step_tolerance: f64,
    /// Initial LM damping, relative to the diagonal of the normal equations. Default 1e-4.
    pub initial_damping: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            loss: RobustLoss::Cauchy { scale_px: 1.0 },
            max_iterations: 25,
            relative_cost_tolerance: 1e-10,
            step_tolerance: 1e-9,
            initial_damping: 1e-4,
        }
    }
}

/// What a refinement did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RefineSummary {
    /// LM iterations run (accepted and rejected steps).
    pub iterations: usize,
    /// Robust cost before and after (sum of `rho`, px^2).
    pub initial_cost: f64,
    /// Robust cost after refinement.
    pub final_cost: f64,
}

/// Damping beyond which no step can lower the cost any more: the iteration has converged or stalled.
const MAX_DAMPING: f64 = 1e8;

/// Minimises `sum_i rho(|pi(R X_i + t) - u_i|^2)` over the correspondences `indices` starting from
/// `camera_from_world`. Points behind the camera are left out of each step. Never returns a pose with a higher
/// cost than the initial one. `deadline`, if set, stops the iteration early.
pub fn refine_pose(
    data: &Correspondences,
    indices: &[usize],
    camera_from_world: CameraFromWorld,
    options: &RefineOptions,
    deadline: Option<Instant>,
) -> (CameraFromWorld, RefineSummary) {
    let mut rotation = camera_from_world.rotation_matrix();
    let mut translation = camera_from_world.translation();
    let mut cost = robust_cost(data, indices, &rotation, &translation, &options.loss);
    let mut summary = RefineSummary { iterations: 0, initial_cost: cost, final_cost: cost };
    if indices.len() < 3 || !cost.is_finite() {
        return (camera_from_world, summary);
    }
    let mut damping = options.initial_damping;
    let (mut hessian, mut gradient) = normal_equations(data, indices, &rotation, &translation, &options.loss);
    while summary.iterations < options.max_iterations {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        summary.iterations += 1;
        let mut damped = hessian;
        for k in 0..6 {
            damped[(k, k)] += damping * hessian[(k, k)].max(1e-12);
        }
        let Some(step) = damped.cholesky().map(|c| c.solve(&(-gradient))) else {
            damping *= 10.0;
            if damping > MAX_DAMPING {
                break;
            }
            continue;
        };
        let omega = Vector3::new(step[0], step[1], step[2]);
        let delta_rotation = *Rotation3::new(omega).matrix();
        let new_rotation = delta_rotation * rotation;
        let new_translation = delta_rotation * translation + Vector3::new(step[3], step[4], step[5]);
        let new_cost = robust_cost(data, indices, &new_rotation, &new_translation, &options.loss);
        if new_cost < cost {
            let decrease = cost - new_cost;
            rotation = new_rotation;
            translation = new_translation;
            cost = new_cost;
            damping = (damping * 0.1).max(1e-12);
            if decrease <= options.relative_cost_tolerance * cost || step.norm() <= options.step_tolerance {
                break;
            }
            (hessian, gradient) = normal_equations(data, indices, &rotation, &translation, &options.loss);
        } else {
            damping *= 10.0;
            if damping > MAX_DAMPING {
                break;
            }
        }
    }
    summary.final_cost = cost;
    (CameraFromWorld::from_matrix_unchecked(rotation, translation), summary)
}

fn robust_cost(
    data: &Correspondences,
    indices: &[usize],
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    loss: &RobustLoss,
) -> f64 {
    let mut cost = 0.0;
    for &i in indices {
        let s = data.residual_sq(rotation, translation, i);
        cost += if s.is_finite() { loss.cost_and_weight(s).0 } else { loss.cost_and_weight(f64::MAX).0 };
    }
    cost
}

/// Gauss-Newton normal equations `J^T W J` and `J^T W r` over the points in front of the camera.
fn normal_equations(
    data: &Correspondences,
    indices: &[usize],
    rotation: &Matrix3<f64>,
    translation: &Vector3<f64>,
    loss: &RobustLoss,
) -> (Matrix6<f64>, Vector6<f64>) {
    // Upper triangle of J^T W J accumulated in plain arrays, which LLVM keeps in registers.
    let mut h = [0.0f64; 21];
    let mut g = [0.0f64; 6];
    let (fx, fy) = (data.fx, data.fy);
    for &i in indices {
        let p = rotation * data.points_world[i] + translation;
        if !(p.z > 0.0) {
            continue;
        }
        let inv_z = 1.0 / p.z;
        let c = data.centred_pixels[i];
        let ex = fx * p.x * inv_z - c.x;
        let ey = fy * p.y * inv_z - c.y;
        let (_, w) = loss.cost_and_weight(ex * ex + ey * ey);
        if w == 0.0 {
            continue;
        }
        // d(ex)/dp = (a, 0, b), d(ey)/dp = (0, c, d); dp/d(w, dt) = [-[p]x | I].
        let a = fx * inv_z;
        let b = -fx * p.x * inv_z * inv_z;
        let cc = fy * inv_z;
        let d = -fy * p.y * inv_z * inv_z;
        let jx = [b * p.y, a * p.z - b * p.x, -a * p.y, a, 0.0, b];
        let jy = [-cc * p.z + d * p.y, -d * p.x, cc * p.x, 0.0, cc, d];
        let mut k = 0;
        for r in 0..6 {
            let (wx, wy) = (w * jx[r], w * jy[r]);
            g[r] += wx * ex + wy * ey;
            for col in r..6 {
                h[k] += wx * jx[col] + wy * jy[col];
                k += 1;
            }
        }
    }
    let mut hessian = Matrix6::zeros();
    let mut k = 0;
    for r in 0..6 {
        for col in r..6 {
            hessian[(r, col)] = h[k];
            hessian[(col, r)] = h[k];
            k += 1;
        }
    }
    (hessian, Vector6::from_row_slice(&g))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Camera;
    use crate::geometry::rng::Rng;
    use nalgebra::{UnitQuaternion, Vector2};

    #[test]
    fn converges_from_a_perturbed_pose_to_the_true_pose_on_exact_data() {
        let mut rng = Rng::seed_from_u64(5);
        let camera = Camera::pinhole(525.0, 525.0, 320.0, 240.0).expect("valid");
        let truth = CameraFromWorld::from_parts(
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0).to_rotation_matrix(),
            Vector3::new(0.2, -0.1, 0.5),
        );
        let world_from_camera = truth.inverse();
        let mut pixels = Vec::new();
        let mut points = Vec::new();
        for _ in 0..200 {
            let uv = Vector2::new(rng.uniform_in(0.0, 640.0), rng.uniform_in(0.0, 480.0));
            let depth = rng.uniform_in(1.0, 4.0);
            let xy = camera.normalized(&uv).expect("pinhole");
            points.push(world_from_camera.transform_point(&(Vector3::new(xy.x, xy.y, 1.0) * depth)));
            pixels.push(uv);
        }
        let data = Correspondences::new(&camera, &pixels, &points).expect("valid");
        let start = CameraFromWorld::from_parts(
            Rotation3::new(Vector3::new(0.02, -0.03, 0.01)) * truth.rotation(),
            truth.translation() + Vector3::new(0.05, 0.03, -0.04),
        );
        let indices: Vec<usize> = (0..data.len()).collect();
        for loss in [
            RobustLoss::Trivial,
            RobustLoss::Cauchy { scale_px: 1.0 },
            RobustLoss::Truncated { threshold_px: 50.0 },
        ] {
            let options = RefineOptions { loss, max_iterations: 50, ..Default::default() };
            let (refined, summary) = refine_pose(&data, &indices, start, &options, None);
            assert!(refined.rotation_angle_to(&truth) < 1e-9, "{loss:?}: {summary:?}");
            assert!((refined.translation() - truth.translation()).norm() < 1e-9, "{loss:?}");
            assert!(summary.final_cost < summary.initial_cost);
        }
    }
}
