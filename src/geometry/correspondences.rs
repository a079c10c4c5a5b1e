//! Validated 2D-3D correspondences laid out for the solvers.
//!
//! Built once per query: observations are undistorted into the ideal pinhole camera with the same intrinsics,
//! so that every solver and score measures reprojection error in pixels with `u = fx X/Z + cx`.

use nalgebra::{Matrix3, Vector2, Vector3};

use super::rng::Rng;
use super::{Camera, CameraFromWorld, GeometryError};

/// Correspondences between undistorted image observations and scene points.
#[derive(Debug, Clone)]
pub struct Correspondences {
    pub(crate) points_world: Vec<Vector3<f64>>,
    /// Undistorted pixel minus principal point, `(u - cx, v - cy)`.
    pub(crate) centred_pixels: Vec<Vector2<f64>>,
    /// Unit bearing vectors in the camera frame.
    pub(crate) bearings: Vec<Vector3<f64>>,
    pub(crate) fx: f64,
    pub(crate) fy: f64,
}

/// A selection of the correspondences gathered into one contiguous array per coordinate: the loops that
/// visit them many times (RANSAC verification, every Levenberg-Marquardt iteration) then run over plain arrays
/// instead of indexing the whole set, and the compiler can vectorise the reprojection.
#[derive(Debug, Clone)]
pub(crate) struct Columns {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    fx: f64,
    fy: f64,
}

/// Camera-frame point and pixel residual of one gathered correspondence.
pub(crate) struct Projected {
    pub(crate) p: Vector3<f64>,
    pub(crate) inv_z: f64,
    pub(crate) ex: f64,
    pub(crate) ey: f64,
    pub(crate) in_front: bool,
}

impl Columns {
    /// The correspondences `indices`, in that order.
    pub(crate) fn gather(data: &Correspondences, indices: &[usize]) -> Self {
        let column = |f: &dyn Fn(usize) -> f64| indices.iter().map(|&i| f(i)).collect::<Vec<f64>>();
        Self {
            x: column(&|i| data.points_world[i].x),
            y: column(&|i| data.points_world[i].y),
            z: column(&|i| data.points_world[i].z),
            u: column(&|i| data.centred_pixels[i].x),
            v: column(&|i| data.centred_pixels[i].y),
            fx: data.fx,
            fy: data.fy,
        }
    }

    /// All correspondences in a Fisher-Yates order drawn from `seed` (the SPRT needs a random order).
    pub(crate) fn shuffled(data: &Correspondences, seed: u64) -> Self {
        let mut order: Vec<usize> = (0..data.len()).collect();
        let mut rng = Rng::seed_from_u64(seed);
        for i in (1..order.len()).rev() {
            order.swap(i, rng.below(i + 1));
        }
        Self::gather(data, &order)
    }

    /// Number of gathered correspondences.
    pub(crate) fn len(&self) -> usize {
        self.x.len()
    }

    /// Focal lengths (px).
    pub(crate) fn focal(&self) -> (f64, f64) {
        (self.fx, self.fy)
    }

    /// Reprojection of position `k` under `x_cam = r X + t`.
    #[inline(always)]
    pub(crate) fn project(&self, r: &Matrix3<f64>, t: &Vector3<f64>, k: usize) -> Projected {
        let (x, y, z) = (self.x[k], self.y[k], self.z[k]);
        let p = Vector3::new(
            r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x,
            r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y,
            r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z,
        );
        let in_front = p.z > 0.0;
        // Behind the camera: a safe depth keeps inf and NaN out of the arithmetic; callers test `in_front`.
        let inv_z = 1.0 / if in_front { p.z } else { 1.0 };
        let ex = self.fx * p.x * inv_z - self.u[k];
        let ey = self.fy * p.y * inv_z - self.v[k];
        Projected { p, inv_z, ex, ey, in_front }
    }

    /// Squared reprojection errors (px^2) of positions `start..start + out.len()`; infinite behind the camera.
    /// Written out rather than through [`Self::project`]: this is the RANSAC verification's inner loop, and going
    /// through `project` measured 13-19 % slower at 5 % inliers (same poses; an A/B of two runs each on a loaded
    /// machine, so indicative only).
    #[inline]
    pub(crate) fn residuals_sq(&self, r: &Matrix3<f64>, t: &Vector3<f64>, start: usize, out: &mut [f64]) {
        let end = start + out.len();
        let (x, y, z) = (&self.x[start..end], &self.y[start..end], &self.z[start..end]);
        let (u, v) = (&self.u[start..end], &self.v[start..end]);
        for k in 0..out.len() {
            let px = r[(0, 0)] * x[k] + r[(0, 1)] * y[k] + r[(0, 2)] * z[k] + t.x;
            let py = r[(1, 0)] * x[k] + r[(1, 1)] * y[k] + r[(1, 2)] * z[k] + t.y;
            let pz = r[(2, 0)] * x[k] + r[(2, 1)] * y[k] + r[(2, 2)] * z[k] + t.z;
            let inv_z = 1.0 / pz;
            let ex = self.fx * px * inv_z - u[k];
            let ey = self.fy * py * inv_z - v[k];
            let r2 = ex * ex + ey * ey;
            out[k] = if pz > 0.0 { r2 } else { f64::INFINITY };
        }
    }
}

impl Correspondences {
    /// Checks lengths and finiteness, undistorts the observations and computes bearings.
    /// An observation that cannot be undistorted (far outside the lens model's range) is an error too.
    pub fn new(
        camera: &Camera,
        pixels: &[Vector2<f64>],
        points_world: &[Vector3<f64>],
    ) -> Result<Self, GeometryError> {
        if pixels.len() != points_world.len() {
            return Err(GeometryError::LengthMismatch { pixels: pixels.len(), points: points_world.len() });
        }
        let mut centred_pixels = Vec::with_capacity(pixels.len());
        let mut bearings = Vec::with_capacity(pixels.len());
        for (index, (pixel, point)) in pixels.iter().zip(points_world).enumerate() {
            if !pixel.iter().chain(point.iter()).all(|v| v.is_finite()) {
                return Err(GeometryError::NonFinite { index });
            }
            let undistorted = camera.undistort_pixel(pixel).ok_or(GeometryError::Undistortion { index })?;
            let centred = Vector2::new(undistorted.x - camera.cx(), undistorted.y - camera.cy());
            centred_pixels.push(centred);
            bearings.push(Vector3::new(centred.x / camera.fx(), centred.y / camera.fy(), 1.0).normalize());
        }
        Ok(Self {
            points_world: points_world.to_vec(),
            centred_pixels,
            bearings,
            fx: camera.fx(),
            fy: camera.fy(),
        })
    }

    /// Number of correspondences.
    pub fn len(&self) -> usize {
        self.points_world.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.points_world.is_empty()
    }

    /// Number of correspondences that `camera_from_world` reprojects within `threshold_px`, in front of the camera.
    pub fn count_inliers(&self, camera_from_world: &CameraFromWorld, threshold_px: f64) -> usize {
        self.inliers(camera_from_world, threshold_px * threshold_px).count()
    }

    /// Indices of the correspondences whose squared reprojection error is below `threshold_sq` (px^2).
    pub(crate) fn inlier_indices(
        &self,
        camera_from_world: &CameraFromWorld,
        threshold_sq: f64,
    ) -> Vec<usize> {
        self.inliers(camera_from_world, threshold_sq).collect()
    }

    fn inliers(
        &self,
        camera_from_world: &CameraFromWorld,
        threshold_sq: f64,
    ) -> impl Iterator<Item = usize> + '_ {
        let rotation = *camera_from_world.rotation().matrix();
        let translation = camera_from_world.translation();
        (0..self.len()).filter(move |&i| self.residual_sq(&rotation, &translation, i) < threshold_sq)
    }

    /// Squared reprojection error (px^2) of correspondence `i` under `x_cam = R X + t`; infinite when the point
    /// is not in front of the camera (cheirality).
    #[inline(always)]
    pub(crate) fn residual_sq(&self, rotation: &Matrix3<f64>, translation: &Vector3<f64>, i: usize) -> f64 {
        let p = rotation * self.points_world[i] + translation;
        if !(p.z > 0.0) {
            return f64::INFINITY;
        }
        let inv_z = 1.0 / p.z;
        let c = self.centred_pixels[i];
        let ex = self.fx * p.x * inv_z - c.x;
        let ey = self.fy * p.y * inv_z - c.y;
        ex * ex + ey * ey
    }
}
