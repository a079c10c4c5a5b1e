//! Pinhole cameras with optional Brown-Conrady distortion.
//!
//! Pixel convention: the image spans `[0, width] x [0, height]` and pixel `(i, j)` covers `[i, i+1) x [j, j+1)`,
//! so the centre of the 8x8 network cell `(row r, column c)` is `(8c + 4, 8r + 4)` (DSAC*, ACE and A-SCoRe), and
//! resizing an image by a factor `s` scales every intrinsic by `s`. Camera axes are OpenCV's: x right, y down,
//! z forward. Distortion coefficients follow OpenCV's `k1 k2 p1 p2 k3` model.

use nalgebra::{Matrix2, Vector2, Vector3};

use super::GeometryError;

/// Brown-Conrady radial (k1, k2, k3) and tangential (p1, p2) coefficients, OpenCV order and meaning.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BrownConrady {
    /// Radial coefficient of r^2.
    pub k1: f64,
    /// Radial coefficient of r^4.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
    /// Radial coefficient of r^6.
    pub k3: f64,
}

impl BrownConrady {
    /// Distorts normalised image coordinates `(x, y) = (X/Z, Y/Z)`.
    pub fn distort(&self, xy: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (xy.x, xy.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Jacobian of [`Self::distort`] with respect to `(x, y)`.
    fn distort_jacobian(&self, xy: Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (xy.x, xy.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // d(radial)/d(r2)
        let dradial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3);
        let dxdx = radial + 2.0 * x * x * dradial + 2.0 * self.p1 * y + 6.0 * self.p2 * x;
        let dxdy = 2.0 * x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let dydx = 2.0 * x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let dydy = radial + 2.0 * y * y * dradial + 6.0 * self.p1 * y + 2.0 * self.p2 * x;
        Matrix2::new(dxdx, dxdy, dydx, dydy)
    }

    /// Inverts [`Self::distort`] by Newton's method from the distorted point (at most 20 steps,
    /// stops at 1e-14 in normalised units). Returns `None` outside the model's valid field of view: when the
    /// iteration does not converge, or converges where the distortion map folds over (Jacobian determinant not
    /// positive) or flips through the centre (radial factor not positive, e.g. the mirrored root of a strongly
    /// negative `k1`).
    pub fn undistort(&self, distorted: Vector2<f64>) -> Option<Vector2<f64>> {
        let mut xy = distorted;
        for _ in 0..20 {
            let residual = self.distort(xy) - distorted;
            if residual.norm_squared() < 1e-28 {
                return self.is_unfolded_at(xy).then_some(xy);
            }
            let step = self.distort_jacobian(xy).try_inverse()? * residual;
            xy -= step;
            if !xy.iter().all(|v| v.is_finite()) {
                return None;
            }
        }
        ((self.distort(xy) - distorted).norm() < 1e-9 && self.is_unfolded_at(xy)).then_some(xy)
    }

    /// Whether the model is one-to-one around `xy`: the radial factor is positive (no flip through the
    /// centre) and the Jacobian determinant is positive (no fold).
    fn is_unfolded_at(&self, xy: Vector2<f64>) -> bool {
        let r2 = xy.norm_squared();
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        radial > 0.0 && self.distort_jacobian(xy).determinant() > 0.0
    }
}

/// A validated camera: pinhole intrinsics in pixels and optional lens distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    distortion: Option<BrownConrady>,
}

impl Camera {
    /// Pinhole camera `u = fx * X/Z + cx`, `v = fy * Y/Z + cy`. Focal lengths must be finite and positive,
    /// the principal point finite.
    pub fn pinhole(fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, GeometryError> {
        if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
            return Err(GeometryError::InvalidIntrinsics(format!(
                "focal lengths must be finite and positive, got fx={fx}, fy={fy}"
            )));
        }
        if !(cx.is_finite() && cy.is_finite()) {
            return Err(GeometryError::InvalidIntrinsics(format!(
                "principal point must be finite, got cx={cx}, cy={cy}"
            )));
        }
        Ok(Self { fx, fy, cx, cy, distortion: None })
    }

    /// The same camera with Brown-Conrady distortion (all coefficients finite). All-zero coefficients
    /// are stored as no distortion.
    pub fn with_distortion(mut self, distortion: BrownConrady) -> Result<Self, GeometryError> {
        let d = distortion;
        if ![d.k1, d.k2, d.p1, d.p2, d.k3].iter().all(|c| c.is_finite()) {
            return Err(GeometryError::InvalidIntrinsics(format!(
                "distortion coefficients must be finite, got {d:?}"
            )));
        }
        self.distortion = (d != BrownConrady::default()).then_some(d);
        Ok(self)
    }

    /// Focal length in x (px).
    pub fn fx(&self) -> f64 {
        self.fx
    }
    /// Focal length in y (px).
    pub fn fy(&self) -> f64 {
        self.fy
    }
    /// Principal point x (px).
    pub fn cx(&self) -> f64 {
        self.cx
    }
    /// Principal point y (px).
    pub fn cy(&self) -> f64 {
        self.cy
    }
    /// Lens distortion, if any.
    pub fn distortion(&self) -> Option<BrownConrady> {
        self.distortion
    }

    /// The same camera with its distortion dropped: the model in which [`Self::undistort_pixel`]'s output lives.
    pub fn without_distortion(&self) -> Self {
        Self { distortion: None, ..*self }
    }

    /// Intrinsics of the image resized by `scale_x` horizontally and `scale_y` vertically (new size / old
    /// size). Distortion is defined on normalised coordinates and does not change. Scales must be finite
    /// and positive.
    pub fn scaled(&self, scale_x: f64, scale_y: f64) -> Result<Self, GeometryError> {
        if !(scale_x.is_finite() && scale_y.is_finite() && scale_x > 0.0 && scale_y > 0.0) {
            return Err(GeometryError::InvalidIntrinsics(format!(
                "scale factors must be finite and positive, got {scale_x} x {scale_y}"
            )));
        }
        Ok(Self {
            fx: self.fx * scale_x,
            fy: self.fy * scale_y,
            cx: self.cx * scale_x,
            cy: self.cy * scale_y,
            distortion: self.distortion,
        })
    }

    /// Projects a point in camera coordinates to pixels. `None` when the point is not in front of the
    /// camera (`z <= 0`) or the result is not finite.
    pub fn project(&self, point_camera: &Vector3<f64>) -> Option<Vector2<f64>> {
        if !(point_camera.z > 0.0) {
            return None;
        }
        let mut xy = Vector2::new(point_camera.x / point_camera.z, point_camera.y / point_camera.z);
        if let Some(d) = &self.distortion {
            xy = d.distort(xy);
        }
        let uv = Vector2::new(self.fx * xy.x + self.cx, self.fy * xy.y + self.cy);
        uv.iter().all(|v| v.is_finite()).then_some(uv)
    }

    /// Normalised undistorted image coordinates `(X/Z, Y/Z)` of a pixel; `None` if undistortion fails.
    pub fn normalized(&self, pixel: &Vector2<f64>) -> Option<Vector2<f64>> {
        let xy = Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy);
        match &self.distortion {
            None => Some(xy),
            Some(d) => d.undistort(xy),
        }
    }

    /// The pixel at which an ideal pinhole camera with the same `fx, fy, cx, cy` would have seen this
    /// observation: the solvers work on these, so that reprojection errors stay in pixel units.
    pub fn undistort_pixel(&self, pixel: &Vector2<f64>) -> Option<Vector2<f64>> {
        if self.distortion.is_none() {
            return Some(*pixel);
        }
        self.normalized(pixel).map(|xy| Vector2::new(self.fx * xy.x + self.cx, self.fy * xy.y + self.cy))
    }

    /// Unit bearing vector (camera frame) of a pixel; `None` if undistortion fails.
    pub fn bearing(&self, pixel: &Vector2<f64>) -> Option<Vector3<f64>> {
        self.normalized(pixel).map(|xy| Vector3::new(xy.x, xy.y, 1.0).normalize())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn phone() -> Camera {
        Camera::pinhole(1500.0, 1490.0, 960.0, 720.0)
            .and_then(|c| {
                c.with_distortion(BrownConrady { k1: -0.12, k2: 0.05, p1: 1e-3, p2: -5e-4, k3: -0.01 })
            })
            .expect("valid camera")
    }

    #[test]
    fn rejects_invalid_intrinsics() {
        assert!(Camera::pinhole(0.0, 500.0, 1.0, 1.0).is_err());
        assert!(Camera::pinhole(500.0, -1.0, 1.0, 1.0).is_err());
        assert!(Camera::pinhole(f64::NAN, 500.0, 1.0, 1.0).is_err());
        assert!(Camera::pinhole(500.0, 500.0, f64::INFINITY, 1.0).is_err());
        let cam = Camera::pinhole(500.0, 500.0, 1.0, 1.0).expect("valid");
        assert!(cam.with_distortion(BrownConrady { k1: f64::NAN, ..Default::default() }).is_err());
        assert!(cam.scaled(0.0, 1.0).is_err());
    }

    #[test]
    fn project_rejects_points_behind_or_on_the_camera_plane() {
        let cam = Camera::pinhole(525.0, 525.0, 320.0, 240.0).expect("valid");
        assert!(cam.project(&Vector3::new(0.1, 0.2, -1.0)).is_none());
        assert!(cam.project(&Vector3::new(0.1, 0.2, 0.0)).is_none());
        assert!(cam.project(&Vector3::new(0.1, 0.2, f64::NAN)).is_none());
        let uv = cam.project(&Vector3::new(0.2, -0.1, 2.0)).expect("in front");
        assert!((uv - Vector2::new(320.0 + 52.5, 240.0 - 26.25)).norm() < 1e-12);
    }

    #[test]
    fn undistortion_inverts_distortion_across_the_image() {
        let cam = phone();
        for &(x, y, z) in &[(0.0, 0.0, 1.0), (0.3, -0.2, 1.0), (-0.5, 0.4, 1.2), (0.6, 0.45, 1.0)] {
            let p = Vector3::new(x, y, z);
            let uv = cam.project(&p).expect("in front");
            let bearing = cam.bearing(&uv).expect("undistortable");
            assert!((bearing - p.normalize()).norm() < 1e-10, "bearing {bearing} vs {}", p.normalize());
        }
    }

    #[test]
    fn scaling_intrinsics_matches_scaling_the_image() {
        let cam = phone();
        let half = cam.scaled(0.5, 0.5).expect("valid");
        let p = Vector3::new(0.3, -0.1, 2.0);
        let full_uv = cam.project(&p).expect("in front");
        let half_uv = half.project(&p).expect("in front");
        assert!((full_uv * 0.5 - half_uv).norm() < 1e-12);
    }
}
