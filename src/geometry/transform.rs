//! Rigid transforms named by their frames.
//!
//! `Transform<To, From>` maps coordinates of a point expressed in frame `From` into frame `To`:
//! `p_to = R * p_from + t`. The frames are types, so `camera_from_world * world_from_object` compiles and
//! `camera_from_world * camera_from_world` does not. Units are metres; rotations are proper (det +1).

use std::fmt;
use std::marker::PhantomData;
use std::ops::Mul;

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

use super::GeometryError;

/// Coordinate frames, as types. They have no values.
pub mod frame {
    /// The scene (map) frame in which scene coordinates are regressed, in metres.
    #[derive(Debug)]
    pub enum World {}
    /// The camera frame, OpenCV axes: x right, y down, z forward.
    #[derive(Debug)]
    pub enum Camera {}
}

/// A proper rigid transform from frame `From` to frame `To`.
pub struct Transform<To, From> {
    rotation: Rotation3<f64>,
    translation: Vector3<f64>,
    frames: PhantomData<fn(From) -> To>,
}

/// Maps world points into the camera frame (OpenCV's `[R|t]`, COLMAP's `cam_from_world`).
pub type CameraFromWorld = Transform<frame::Camera, frame::World>;
/// Maps camera points into the world frame; its translation is the camera centre.
pub type WorldFromCamera = Transform<frame::World, frame::Camera>;

impl<To, From> Clone for Transform<To, From> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<To, From> Copy for Transform<To, From> {}
impl<To, From> PartialEq for Transform<To, From> {
    fn eq(&self, other: &Self) -> bool {
        self.rotation == other.rotation && self.translation == other.translation
    }
}
impl<To, From> fmt::Debug for Transform<To, From> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Transform")
            .field("rotation_wxyz", &self.quaternion_wxyz())
            .field("translation", &self.translation)
            .finish()
    }
}

impl<To, From> Transform<To, From> {
    /// The identity.
    pub fn identity() -> Self {
        Self::from_parts(Rotation3::identity(), Vector3::zeros())
    }

    /// From a rotation already known to be proper (for example one built by nalgebra).
    pub fn from_parts(rotation: Rotation3<f64>, translation: Vector3<f64>) -> Self {
        Self { rotation, translation, frames: PhantomData }
    }

    /// From a 3x3 matrix computed by a solver: it is trusted to be a rotation up to rounding, and is
    /// not re-orthonormalised (callers in this crate produce it from exact constructions).
    pub(crate) fn from_matrix_unchecked(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        Self::from_parts(Rotation3::from_matrix_unchecked(rotation), translation)
    }

    /// From a row-major-checked 3x3 rotation matrix and a translation: the matrix must be finite,
    /// orthonormal within 1e-6 and have determinant +1. It is then projected onto SO(3).
    pub fn try_from_matrix(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Result<Self, GeometryError> {
        if !rotation.iter().chain(translation.iter()).all(|v| v.is_finite()) {
            return Err(GeometryError::InvalidRotation("non-finite entry".into()));
        }
        let orthogonality = (rotation.transpose() * rotation - Matrix3::identity()).abs().max();
        if orthogonality > 1e-6 || rotation.determinant() < 0.0 {
            return Err(GeometryError::InvalidRotation(format!(
                "not a proper rotation (|R^T R - I| = {orthogonality:.2e}, det = {:.6})",
                rotation.determinant()
            )));
        }
        let q = UnitQuaternion::from_matrix(&rotation);
        Ok(Self::from_parts(q.to_rotation_matrix(), translation))
    }

    /// From a quaternion `(w, x, y, z)`, normalised here (it must be finite and non-zero).
    pub fn try_from_quaternion_wxyz(
        wxyz: [f64; 4],
        translation: Vector3<f64>,
    ) -> Result<Self, GeometryError> {
        let q = Quaternion::new(wxyz[0], wxyz[1], wxyz[2], wxyz[3]);
        let norm = q.norm();
        if !(norm.is_finite() && norm > 1e-12 && translation.iter().all(|v| v.is_finite())) {
            return Err(GeometryError::InvalidRotation(format!("quaternion {wxyz:?} is not usable")));
        }
        Ok(Self::from_parts(UnitQuaternion::from_quaternion(q).to_rotation_matrix(), translation))
    }

    /// The rotation part.
    pub fn rotation(&self) -> &Rotation3<f64> {
        &self.rotation
    }

    /// The rotation as a 3x3 matrix.
    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        *self.rotation.matrix()
    }

    /// The rotation as a unit quaternion `(w, x, y, z)` with `w >= 0` (one of the two signs, fixed so
    /// that equal rotations print equally).
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = UnitQuaternion::from_rotation_matrix(&self.rotation);
        let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
        [sign * q.w, sign * q.i, sign * q.j, sign * q.k]
    }

    /// The translation `t` of `p_to = R p_from + t`.
    pub fn translation(&self) -> Vector3<f64> {
        self.translation
    }

    /// Maps a point from `From` coordinates to `To` coordinates.
    #[inline]
    pub fn transform_point(&self, point: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * point + self.translation
    }

    /// The inverse transform, from `To` back to `From`.
    pub fn inverse(&self) -> Transform<From, To> {
        let rotation = self.rotation.inverse();
        Transform::from_parts(rotation, -(rotation * self.translation))
    }

    /// Angle of the relative rotation between two transforms between the same frames, in radians
    /// (the angle of `R_self^T R_other`).
    pub fn rotation_angle_to(&self, other: &Self) -> f64 {
        let r = self.rotation.matrix().transpose() * other.rotation.matrix();
        // atan2 of sine (from the skew part) and cosine (from the trace) stays accurate near 0, where
        // acos((tr - 1) / 2) loses half the digits (1e-8 rad resolution).
        let sine =
            0.5 * Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]).norm();
        let cosine = 0.5 * (r.trace() - 1.0);
        sine.atan2(cosine)
    }
}

impl CameraFromWorld {
    /// The camera centre in world coordinates, `-R^T t`.
    pub fn camera_center(&self) -> Vector3<f64> {
        -(self.rotation.inverse() * self.translation)
    }
}

impl WorldFromCamera {
    /// The camera centre in world coordinates (this transform's translation).
    pub fn camera_center(&self) -> Vector3<f64> {
        self.translation
    }
}

/// Composition: `(a_from_b * b_from_c)` maps `C` coordinates to `A` coordinates.
impl<A, B, C> Mul<Transform<B, C>> for Transform<A, B> {
    type Output = Transform<A, C>;
    fn mul(self, rhs: Transform<B, C>) -> Transform<A, C> {
        Transform::from_parts(
            self.rotation * rhs.rotation,
            self.rotation * rhs.translation + self.translation,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rng::Rng;

    pub(crate) fn random_rotation(rng: &mut Rng) -> Rotation3<f64> {
        let q = Quaternion::new(rng.normal(), rng.normal(), rng.normal(), rng.normal());
        UnitQuaternion::from_quaternion(q).to_rotation_matrix()
    }

    #[test]
    fn inverse_composes_to_identity_and_centre_agrees() {
        let mut rng = Rng::seed_from_u64(11);
        for _ in 0..100 {
            let t = Vector3::new(rng.normal(), rng.normal(), rng.normal());
            let camera_from_world = CameraFromWorld::from_parts(random_rotation(&mut rng), t);
            let world_from_camera = camera_from_world.inverse();
            let round_trip: Transform<frame::Camera, frame::Camera> = camera_from_world * world_from_camera;
            assert!((round_trip.rotation_matrix() - Matrix3::identity()).abs().max() < 1e-12);
            assert!(round_trip.translation().norm() < 1e-12);
            assert!((camera_from_world.camera_center() - world_from_camera.camera_center()).norm() < 1e-12);
            // The camera centre maps to the camera origin.
            assert!(camera_from_world.transform_point(&camera_from_world.camera_center()).norm() < 1e-12);
        }
    }

    #[test]
    fn quaternion_round_trip_with_positive_w() {
        let mut rng = Rng::seed_from_u64(12);
        for _ in 0..100 {
            let camera_from_world = CameraFromWorld::from_parts(random_rotation(&mut rng), Vector3::zeros());
            let q = camera_from_world.quaternion_wxyz();
            assert!(q[0] >= 0.0);
            assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-12);
            let back = CameraFromWorld::try_from_quaternion_wxyz(q, Vector3::zeros()).expect("valid");
            assert!(camera_from_world.rotation_angle_to(&back) < 1e-7);
        }
    }

    #[test]
    fn rotation_angle_is_accurate_from_tiny_to_half_turn() {
        for angle in [1e-12, 1e-9, 1e-6, 0.1, 1.0, 3.0, std::f64::consts::PI - 1e-9] {
            let axis = Vector3::new(0.3, -0.5, 0.8).normalize();
            let a = CameraFromWorld::identity();
            let b = CameraFromWorld::from_parts(Rotation3::new(axis * angle), Vector3::zeros());
            let measured = a.rotation_angle_to(&b);
            assert!((measured - angle).abs() <= 1e-15 + 1e-9 * angle, "{angle}: {measured}");
        }
    }

    #[test]
    fn rejects_improper_or_non_finite_rotations() {
        let reflection = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        assert!(CameraFromWorld::try_from_matrix(reflection, Vector3::zeros()).is_err());
        assert!(CameraFromWorld::try_from_matrix(Matrix3::identity() * 2.0, Vector3::zeros()).is_err());
        let mut nan = Matrix3::identity();
        nan[(0, 1)] = f64::NAN;
        assert!(CameraFromWorld::try_from_matrix(nan, Vector3::zeros()).is_err());
        assert!(CameraFromWorld::try_from_quaternion_wxyz([0.0; 4], Vector3::zeros()).is_err());
    }
}
