//! Synthetic 2D-3D scenes with exact ground truth, shared by the integration tests.
#![allow(dead_code)] // each test binary uses its own subset of these helpers

use ascore::geometry::rng::Rng;
use ascore::geometry::{Camera, CameraFromWorld};
use nalgebra::{Quaternion, UnitQuaternion, Vector2, Vector3};

/// A query: camera, true pose and correspondences (observations in px, scene points in m).
pub struct Scene {
    pub camera: Camera,
    pub camera_from_world: CameraFromWorld,
    pub pixels: Vec<Vector2<f64>>,
    pub points_world: Vec<Vector3<f64>>,
    pub is_inlier: Vec<bool>,
}

pub fn random_pose(rng: &mut Rng) -> CameraFromWorld {
    let q = Quaternion::new(rng.normal(), rng.normal(), rng.normal(), rng.normal());
    let rotation = UnitQuaternion::from_quaternion(q).to_rotation_matrix();
    let centre =
        Vector3::new(rng.uniform_in(-5.0, 5.0), rng.uniform_in(-5.0, 5.0), rng.uniform_in(-5.0, 5.0));
    CameraFromWorld::from_parts(rotation, -(rotation * centre))
}

pub fn kinect() -> Camera {
    Camera::pinhole(525.0, 525.0, 320.0, 240.0).expect("valid intrinsics")
}

/// `n` correspondences over a `width x height` image, depths 0.5-4 m, Gaussian pixel noise `noise_px` on the
/// inliers, outliers displaced 0.1-2 m in 3D (the shape of wrong scene-coordinate predictions).
pub fn scene(
    seed: u64,
    camera: Camera,
    size: (f64, f64),
    n: usize,
    inlier_ratio: f64,
    noise_px: f64,
) -> Scene {
    let mut rng = Rng::seed_from_u64(seed);
    let camera_from_world = random_pose(&mut rng);
    let world_from_camera = camera_from_world.inverse();
    let ideal = camera.without_distortion();
    let mut pixels = Vec::with_capacity(n);
    let mut points_world = Vec::with_capacity(n);
    let mut is_inlier = Vec::with_capacity(n);
    let n_inliers = (inlier_ratio * n as f64).round() as usize;
    for i in 0..n {
        let uv = Vector2::new(rng.uniform_in(0.0, size.0), rng.uniform_in(0.0, size.1));
        let xy = camera.normalized(&uv).expect("undistortable pixel");
        let depth = rng.uniform_in(0.5, 4.0);
        let mut point = world_from_camera.transform_point(&(Vector3::new(xy.x, xy.y, 1.0) * depth));
        let inlier = i < n_inliers;
        if inlier {
            // Noise in the ideal pinhole image, moved back through the lens model.
            let noisy = ideal.project(&camera_from_world.transform_point(&point)).expect("in front")
                + Vector2::new(rng.normal(), rng.normal()) * noise_px;
            let observed = match camera.distortion() {
                None => noisy,
                Some(_) => {
                    let xy = ideal.normalized(&noisy).expect("pinhole");
                    camera.project(&Vector3::new(xy.x, xy.y, 1.0)).expect("in front")
                }
            };
            pixels.push(observed);
        } else {
            let direction = Vector3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
            point += direction * rng.uniform_in(0.1, 2.0);
            pixels.push(uv);
        }
        points_world.push(point);
        is_inlier.push(inlier);
    }
    Scene { camera, camera_from_world, pixels, points_world, is_inlier }
}

/// Rotation error (deg) and camera-centre error (m) of an estimate.
pub fn pose_errors(estimate: &CameraFromWorld, truth: &CameraFromWorld) -> (f64, f64) {
    (
        estimate.rotation_angle_to(truth).to_degrees(),
        (estimate.camera_center() - truth.camera_center()).norm(),
    )
}
