//! Property tests of the pose solver over random poses, noise levels, inlier ratios and cameras. The proptest
//! seed is fixed so that a failure reproduces; shrinking then finds the smallest failing configuration.

mod common;

use ascore::geometry::p3p::p3p;
use ascore::geometry::rng::Rng;
use ascore::geometry::{AbsolutePoseOptions, Camera, CameraFromWorld, estimate_absolute_pose};
use common::{pose_errors, random_pose, scene};
use nalgebra::Vector3;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(20261213), failure_persistence: None, ..Config::default() }
}

proptest! {
    #![proptest_config(config(200))]

    /// Any three points in front of the camera, within up to 80 degrees of the axis: the true pose is a root.
    #[test]
    fn p3p_returns_the_true_pose_among_its_roots(seed in any::<u64>(), half_fov_deg in 10.0f64..80.0) {
        let mut rng = Rng::seed_from_u64(seed);
        let truth = random_pose(&mut rng);
        let world_from_camera = truth.inverse();
        let extent = half_fov_deg.to_radians().tan();
        let mut bearings = [Vector3::zeros(); 3];
        let mut points = [Vector3::zeros(); 3];
        for i in 0..3 {
            bearings[i] = Vector3::new(rng.uniform_in(-extent, extent), rng.uniform_in(-extent, extent), 1.0).normalize();
            points[i] = world_from_camera.transform_point(&(bearings[i] * rng.uniform_in(0.3, 20.0)));
        }
        let mut out = Vec::new();
        p3p(&bearings, &points, &mut out);
        let best = out.iter().map(|s: &CameraFromWorld| {
            (s.rotation_matrix() - truth.rotation_matrix()).amax() + (s.translation() - truth.translation()).amax()
        }).fold(f64::INFINITY, f64::min);
        // A few configurations are near-degenerate (points nearly collinear as seen from the camera); allow
        // 1e-6 there, the median is 1e-14 (unit test in p3p.rs).
        prop_assert!(best < 1e-6, "best root error {best:e} among {} roots", out.len());
    }
}

proptest! {
    #![proptest_config(config(48))]

    /// Noise-free, all inliers: exact to 1e-9 whatever the camera and point count (from the 12 inliers a pose
    /// needs by default).
    #[test]
    fn noise_free_recovery_is_exact(seed in any::<u64>(), n in 12usize..800, focal in 300.0f64..3000.0) {
        let camera = Camera::pinhole(focal, focal * 1.01, 320.0, 240.0).expect("valid");
        let s = scene(seed, camera, (640.0, 480.0), n, 1.0, 0.0);
        let outcome = estimate_absolute_pose(&s.camera, &s.pixels, &s.points_world, &AbsolutePoseOptions::default())
            .expect("valid input");
        let estimate = outcome.estimate().expect("a pose");
        let (rotation_deg, centre_m) = pose_errors(&estimate.camera_from_world, &s.camera_from_world);
        prop_assert!(rotation_deg.to_radians() < 1e-9 && centre_m < 1e-8, "{rotation_deg:e} deg, {centre_m:e} m");
    }

    /// Noisy data with outliers: the error stays within what the noise explains (bounds are about 10x the
    /// observed errors) and the inlier ratio is recovered.
    #[test]
    fn noisy_recovery_is_accurate(
        seed in any::<u64>(),
        n in 300usize..3000,
        inlier_ratio in 0.25f64..1.0,
        noise_px in 0.0f64..3.0,
    ) {
        let s = scene(seed, common::kinect(), (640.0, 480.0), n, inlier_ratio, noise_px);
        let outcome = estimate_absolute_pose(&s.camera, &s.pixels, &s.points_world, &AbsolutePoseOptions::default())
            .expect("valid input");
        let estimate = outcome.estimate().expect("a pose");
        let (rotation_deg, centre_m) = pose_errors(&estimate.camera_from_world, &s.camera_from_world);
        prop_assert!(rotation_deg < 0.5 && centre_m < 0.03, "{rotation_deg} deg, {centre_m} m");
        prop_assert!(estimate.inlier_ratio > inlier_ratio * 0.9, "{} < {inlier_ratio}", estimate.inlier_ratio);
        prop_assert!(estimate.reprojection_rmse_px <= 10.0);
    }
}
