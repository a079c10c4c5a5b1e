//! Nonlinear refinement of an absolute pose on SE(3).
//!
//! Levenberg-Marquardt on the reprojection error in pixels, with an optional robust loss applied by iteratively
//! reweighted least squares (the weights are the loss derivative, as in Ceres and PoseLib). The pose is updated by
//! a left perturbation in the camera frame: `x_cam' = exp([w]x) x_cam + dt`, i.e. `R' = exp(w) R`,
//! `t' = exp(w) t + dt`.

use std::time::Instant;

use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};

use super::correspondences::{Columns, Correspondences};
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
    /// Stop when the relative cost decrease of an accepted step is below this. Default 1e-9: the pose is then
    /// within about 1 % of its statistical uncertainty from the optimum (for 20 000 points).
    pub relative_cost_tolerance: f64,
    /// Stop when the step (radians and metres) is below this. Default 1e-8 (as PoseLib).
    pub step_tolerance: f64,
    /// Initial LM damping, relative to the diagonal of the normal equations. Default 1e-4.
    pub initial_damping: f64,
}

impl Default for RefineOptions {
    fn default() -> Self {
        Self {
            loss: RobustLoss::Cauchy { scale_px: 1.0 },
            max_iterations: 25,
            relative_cost_tolerance: 1e-9,
            step_tolerance: 1e-8,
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
    let columns = Columns::gather(data, indices);
    let loss = options.loss;
    let mut rotation = camera_from_world.rotation_matrix();
    let mut translation = camera_from_world.translation();
    let mut cost = columns.robust_cost(&rotation, &translation, &loss);
    let mut summary = RefineSummary { iterations: 0, initial_cost: cost, final_cost: cost };
    if indices.len() < 3 || !cost.is_finite() {
        return (camera_from_world, summary);
    }
    let mut damping = options.initial_damping;
    let (mut hessian, mut gradient) = columns.normal_equations(&rotation, &translation, &loss);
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
        let new_cost = columns.robust_cost(&new_rotation, &new_translation, &loss);
        if new_cost < cost {
            let decrease = cost - new_cost;
            rotation = new_rotation;
            translation = new_translation;
            cost = new_cost;
            damping = (damping * 0.1).max(1e-12);
            if decrease <= options.relative_cost_tolerance * cost || step.norm() <= options.step_tolerance {
                break;
            }
            (hessian, gradient) = columns.normal_equations(&rotation, &translation, &loss);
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

/// Robust cost and normal equations of a refinement, over the gathered correspondences.
impl Columns {
    /// `sum rho(s)`; a point behind the camera costs `rho(infinity)` (Cauchy: a large constant, so that moving
    /// points behind the camera is never cheaper).
    fn robust_cost(&self, r: &Matrix3<f64>, t: &Vector3<f64>, loss: &RobustLoss) -> f64 {
        let n = self.len();
        match *loss {
            RobustLoss::Trivial => (0..n)
                .map(|k| {
                    let q = self.project(r, t, k);
                    if q.in_front { q.ex * q.ex + q.ey * q.ey } else { f64::MAX }
                })
                .sum(),
            RobustLoss::Truncated { threshold_px } => {
                let t2 = threshold_px * threshold_px;
                (0..n)
                    .map(|k| {
                        let q = self.project(r, t, k);
                        if q.in_front { (q.ex * q.ex + q.ey * q.ey).min(t2) } else { t2 }
                    })
                    .sum()
            }
            RobustLoss::Cauchy { scale_px } => {
                // c^2 sum ln(1 + s/c^2), as c^2 ln(prod(1 + s/c^2)) over blocks of 32: one logarithm per block
                // instead of per point (log1p was a fifth of a refinement's time). 32 factors of at most
                // 1 + (behind-camera cap) stay far inside f64's range.
                let c2 = scale_px * scale_px;
                let cap = 1e6;
                let mut total = 0.0;
                for block in (0..n).step_by(32) {
                    let mut product = 1.0;
                    for k in block..(block + 32).min(n) {
                        let q = self.project(r, t, k);
                        let ratio =
                            if q.in_front { ((q.ex * q.ex + q.ey * q.ey) / c2).min(cap) } else { cap };
                        product *= 1.0 + ratio;
                    }
                    total += product.ln();
                }
                c2 * total
            }
        }
    }

    /// Gauss-Newton normal equations `J^T W J` and `J^T W r` over the points in front of the camera.
    fn normal_equations(
        &self,
        r: &Matrix3<f64>,
        t: &Vector3<f64>,
        loss: &RobustLoss,
    ) -> (Matrix6<f64>, Vector6<f64>) {
        // Upper triangle of J^T W J in a plain array, which LLVM keeps in registers.
        let mut h = [0.0f64; 21];
        let mut g = [0.0f64; 6];
        let (fx, fy) = self.focal();
        for k in 0..self.len() {
            let q = self.project(r, t, k);
            if !q.in_front {
                continue;
            }
            let (_, w) = loss.cost_and_weight(q.ex * q.ex + q.ey * q.ey);
            if w == 0.0 {
                continue;
            }
            let (p, inv_z) = (q.p, q.inv_z);
            // d(ex)/dp = (a, 0, b), d(ey)/dp = (0, c, d); dp/d(w, dt) = [-[p]x | I].
            let a = fx * inv_z;
            let b = -fx * p.x * inv_z * inv_z;
            let c = fy * inv_z;
            let d = -fy * p.y * inv_z * inv_z;
            let jx = [b * p.y, a * p.z - b * p.x, -a * p.y, a, 0.0, b];
            let jy = [-c * p.z + d * p.y, -d * p.x, c * p.x, 0.0, c, d];
            let mut idx = 0;
            for row in 0..6 {
                let (wx, wy) = (w * jx[row], w * jy[row]);
                g[row] += wx * q.ex + wy * q.ey;
                for col in row..6 {
                    h[idx] += wx * jx[col] + wy * jy[col];
                    idx += 1;
                }
            }
        }
        let mut hessian = Matrix6::zeros();
        let mut idx = 0;
        for row in 0..6 {
            for col in row..6 {
                hessian[(row, col)] = h[idx];
                hessian[(col, row)] = h[idx];
                idx += 1;
            }
        }
        (hessian, Vector6::from_row_slice(&g))
    }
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
