//! Black-box tests of `estimate_absolute_pose`: exact recovery, robustness, bad input, determinism, budgets,
//! lens distortion and the DSAC*-compatible mode. Fixed seeds throughout.

mod common;

use std::time::Duration;

use ascore::geometry::{
    AbsolutePoseOptions, BrownConrady, Camera, DsacStarOptions, GeometryError, NoPoseReason, PoseMethod,
    PoseOutcome, StopReason, estimate_absolute_pose,
};
use common::{kinect, pose_errors, scene};
use nalgebra::{Vector2, Vector3};

fn solve(s: &common::Scene, options: &AbsolutePoseOptions) -> PoseOutcome {
    estimate_absolute_pose(&s.camera, &s.pixels, &s.points_world, options).expect("valid input")
}

#[test]
fn noise_free_scenes_recover_the_pose_to_1e_9() {
    for seed in 0..50 {
        let s = scene(seed, kinect(), (640.0, 480.0), 500, 1.0, 0.0);
        let outcome = solve(&s, &AbsolutePoseOptions::default());
        let estimate = outcome.estimate().unwrap_or_else(|| panic!("seed {seed}: {outcome:?}"));
        let rotation_error =
            (estimate.camera_from_world.rotation_matrix() - s.camera_from_world.rotation_matrix()).amax();
        let translation_error =
            (estimate.camera_from_world.translation() - s.camera_from_world.translation()).amax();
        assert!(
            rotation_error < 1e-9 && translation_error < 1e-9,
            "seed {seed}: {rotation_error:e} {translation_error:e}"
        );
        assert_eq!(estimate.num_inliers, 500);
        assert!(estimate.reprojection_rmse_px < 1e-6);
    }
}

/// With outliers, a few of them fall inside the threshold by chance; the Cauchy loss down-weights them
/// (weight about 0.01 at 5 px) but does not ignore them, so exact data give about 1e-6, not 1e-9.
#[test]
fn noise_free_scenes_with_outliers_recover_the_pose_to_1e_5() {
    for seed in 0..20 {
        let s = scene(100 + seed, kinect(), (640.0, 480.0), 2000, 0.3, 0.0);
        let outcome = solve(&s, &AbsolutePoseOptions::default());
        let estimate = outcome.estimate().unwrap_or_else(|| panic!("seed {seed}: {outcome:?}"));
        let (rotation_deg, centre_m) = pose_errors(&estimate.camera_from_world, &s.camera_from_world);
        assert!(
            rotation_deg.to_radians() < 1e-5 && centre_m < 1e-5,
            "seed {seed}: {rotation_deg:e} deg {centre_m:e} m"
        );
        // Every true inlier is found; outliers inside the threshold by chance may be counted too.
        assert!(s.is_inlier.iter().zip(&estimate.inlier_mask).all(|(truth, found)| !truth || *found));
    }
}

#[test]
fn noisy_scene_with_90_percent_outliers_is_accurate() {
    let s = scene(7, kinect(), (640.0, 480.0), 4800, 0.1, 1.0);
    let outcome = solve(&s, &AbsolutePoseOptions::default());
    let estimate = outcome.estimate().expect("a pose");
    let (rotation_deg, centre_m) = pose_errors(&estimate.camera_from_world, &s.camera_from_world);
    assert!(rotation_deg < 0.2 && centre_m < 0.01, "{rotation_deg} deg, {centre_m} m");
    assert!(estimate.inlier_ratio > 0.09 && estimate.inlier_ratio < 0.12, "{}", estimate.inlier_ratio);
    assert!(estimate.reprojection_rmse_px > 0.5 && estimate.reprojection_rmse_px < 3.0);
}

#[test]
fn distorted_observations_are_undistorted_before_solving() {
    let camera = Camera::pinhole(1500.0, 1500.0, 960.0, 720.0)
        .and_then(|c| c.with_distortion(BrownConrady { k1: -0.15, k2: 0.08, p1: 1e-3, p2: -8e-4, k3: -0.02 }))
        .expect("valid camera");
    let s = scene(11, camera, (1920.0, 1440.0), 1500, 0.5, 0.5);
    let outcome = solve(&s, &AbsolutePoseOptions::default());
    let estimate = outcome.estimate().expect("a pose");
    let (rotation_deg, centre_m) = pose_errors(&estimate.camera_from_world, &s.camera_from_world);
    assert!(rotation_deg < 0.05 && centre_m < 0.005, "{rotation_deg} deg, {centre_m} m");
    // Solving the same pixels as if there were no distortion is visibly worse: the model is used.
    let ignored = estimate_absolute_pose(
        &s.camera.without_distortion(),
        &s.pixels,
        &s.points_world,
        &AbsolutePoseOptions::default(),
    )
    .expect("valid");
    if let Some(e) = ignored.estimate() {
        assert!(e.num_inliers < estimate.num_inliers);
    }
}

#[test]
fn fewer_than_four_points_is_a_typed_no_pose() {
    let s = scene(1, kinect(), (640.0, 480.0), 3, 1.0, 0.0);
    match solve(&s, &AbsolutePoseOptions::default()) {
        PoseOutcome::NotFound { reason, .. } => {
            assert_eq!(reason, NoPoseReason::TooFewCorrespondences { available: 3, required: 4 })
        }
        other => panic!("expected no pose, got {other:?}"),
    }
    let empty = estimate_absolute_pose(&kinect(), &[], &[], &AbsolutePoseOptions::default()).expect("valid");
    assert!(matches!(
        empty,
        PoseOutcome::NotFound { reason: NoPoseReason::TooFewCorrespondences { available: 0, .. }, .. }
    ));
}

#[test]
fn nan_or_infinite_values_are_errors_naming_the_correspondence() {
    let s = scene(2, kinect(), (640.0, 480.0), 50, 1.0, 0.0);
    let mut points = s.points_world.clone();
    points[17].y = f64::NAN;
    let error = estimate_absolute_pose(&s.camera, &s.pixels, &points, &AbsolutePoseOptions::default())
        .expect_err("invalid input");
    assert_eq!(error, GeometryError::NonFinite { index: 17 });
    let mut pixels = s.pixels.clone();
    pixels[3].x = f64::INFINITY;
    let error = estimate_absolute_pose(&s.camera, &pixels, &s.points_world, &AbsolutePoseOptions::default())
        .expect_err("invalid input");
    assert_eq!(error, GeometryError::NonFinite { index: 3 });
    let error =
        estimate_absolute_pose(&s.camera, &s.pixels[..10], &s.points_world, &AbsolutePoseOptions::default())
            .expect_err("invalid input");
    assert_eq!(error, GeometryError::LengthMismatch { pixels: 10, points: 50 });
}

#[test]
fn invalid_options_are_errors() {
    let s = scene(3, kinect(), (640.0, 480.0), 50, 1.0, 0.0);
    for options in [
        AbsolutePoseOptions::default().with_threshold(0.0),
        AbsolutePoseOptions::default().with_threshold(f64::NAN),
        AbsolutePoseOptions {
            ransac: ascore::geometry::RansacOptions { confidence: 1.0, ..Default::default() },
            ..Default::default()
        },
        AbsolutePoseOptions { final_scale_noise_multiple: Some(-1.0), ..Default::default() },
    ] {
        let result = estimate_absolute_pose(&s.camera, &s.pixels, &s.points_world, &options);
        assert!(matches!(result, Err(GeometryError::InvalidOptions(_))), "{result:?}");
    }
}

#[test]
fn all_points_behind_the_camera_give_no_pose() {
    // Mirror every point through the camera centre: each observation is unchanged but its point is behind.
    for (seed, n) in [(4, 30), (5, 40), (6, 50)] {
        let s = scene(seed, kinect(), (640.0, 480.0), n, 1.0, 0.0);
        let centre = s.camera_from_world.camera_center();
        let behind: Vec<Vector3<f64>> = s.points_world.iter().map(|p| centre * 2.0 - p).collect();
        let outcome = estimate_absolute_pose(&s.camera, &s.pixels, &behind, &AbsolutePoseOptions::default())
            .expect("valid");
        match outcome {
            PoseOutcome::NotFound { reason, .. } => {
                assert!(
                    matches!(reason, NoPoseReason::TooFewInliers { .. } | NoPoseReason::NoHypothesis),
                    "{reason:?}"
                )
            }
            PoseOutcome::Found(e) => panic!("a pose from points behind the camera: {e:?}"),
        }
    }
}

#[test]
fn duplicated_points_give_no_pose() {
    let pixels = vec![Vector2::new(100.0, 120.0); 40];
    let points = vec![Vector3::new(0.5, -0.2, 2.0); 40];
    let outcome =
        estimate_absolute_pose(&kinect(), &pixels, &points, &AbsolutePoseOptions::default()).expect("valid");
    assert!(
        matches!(outcome, PoseOutcome::NotFound { reason: NoPoseReason::NoHypothesis, .. }),
        "{outcome:?}"
    );
}

#[test]
fn four_distinct_points_repeated_give_their_exact_pose() {
    // Repetition is not degeneracy: four distinct points determine the pose, however often each appears.
    let s = scene(5, kinect(), (640.0, 480.0), 4, 1.0, 0.0);
    let pixels: Vec<_> = s.pixels.iter().cycle().take(40).copied().collect();
    let points: Vec<_> = s.points_world.iter().cycle().take(40).copied().collect();
    let outcome =
        estimate_absolute_pose(&s.camera, &pixels, &points, &AbsolutePoseOptions::default()).expect("valid");
    let estimate = outcome.estimate().expect("a pose");
    let (rotation_deg, centre_m) = pose_errors(&estimate.camera_from_world, &s.camera_from_world);
    assert!(rotation_deg < 1e-4 && centre_m < 1e-6, "{rotation_deg} deg, {centre_m} m");
    assert_eq!(estimate.num_inliers, 40);
}

#[test]
fn same_seed_same_pose_and_different_seed_still_right() {
    let s = scene(6, kinect(), (640.0, 480.0), 4800, 0.2, 1.0);
    let options = AbsolutePoseOptions {
        ransac: ascore::geometry::RansacOptions { max_duration: None, ..Default::default() },
        ..Default::default()
    };
    let a = solve(&s, &options);
    let b = solve(&s, &options);
    let (ea, eb) = (a.estimate().expect("pose"), b.estimate().expect("pose"));
    assert_eq!(ea.camera_from_world, eb.camera_from_world);
    assert_eq!(ea.stats.ransac.iterations, eb.stats.ransac.iterations);
    let mut other = options.clone();
    other.ransac.seed = 99;
    let c = solve(&s, &other);
    let ec = c.estimate().expect("pose");
    assert!(ec.camera_from_world.rotation_angle_to(&ea.camera_from_world).to_degrees() < 0.05);
}

#[test]
fn iteration_and_time_budgets_end_the_search() {
    let s = scene(8, kinect(), (640.0, 480.0), 4800, 0.01, 1.0);
    let mut options = AbsolutePoseOptions::default();
    options.ransac.max_duration = Some(Duration::from_millis(20));
    options.ransac.max_iterations = usize::MAX;
    let outcome = solve(&s, &options);
    assert_eq!(outcome.stats().ransac.stop, StopReason::TimeBudget);
    // A lower bound only (an upper one would be a timing assertion): the loop ran until its share of the budget.
    assert!(outcome.stats().elapsed >= Duration::from_millis(18), "{:?}", outcome.stats().elapsed);
    options.ransac.max_duration = None;
    options.ransac.max_iterations = 500;
    let outcome = solve(&s, &options);
    assert_eq!(outcome.stats().ransac.stop, StopReason::MaxIterations);
    assert_eq!(outcome.stats().ransac.iterations, 500);
}

#[test]
fn dsacstar_mode_reproduces_the_reference_scheme() {
    let s = scene(9, kinect(), (640.0, 480.0), 4800, 0.3, 1.0);
    let options = AbsolutePoseOptions {
        method: PoseMethod::DsacStar(DsacStarOptions::default()),
        ..Default::default()
    };
    let outcome = solve(&s, &options);
    let estimate = outcome.estimate().expect("a pose");
    let (rotation_deg, centre_m) = pose_errors(&estimate.camera_from_world, &s.camera_from_world);
    assert!(rotation_deg < 0.2 && centre_m < 0.01, "{rotation_deg} deg, {centre_m} m");
    assert_eq!(estimate.stats.ransac.models, 64, "64 hypotheses");
    assert!(estimate.stats.ransac.local_optimizations >= 1, "at least one re-fit on hard inliers");
}

/// Regression: the final Cauchy scale was `clamp(0.5, threshold / 2)`, whose bounds cross (and `f64::clamp`
/// panics) for thresholds below 1 px.
#[test]
fn threshold_below_one_pixel_does_not_panic() {
    let s = scene(12, kinect(), (640.0, 480.0), 400, 1.0, 0.1);
    let outcome = solve(&s, &AbsolutePoseOptions::default().with_threshold(0.8));
    let estimate = outcome.estimate().expect("a pose");
    assert!(estimate.inlier_ratio > 0.95);
}

#[test]
fn observations_outside_the_lens_model_are_an_error() {
    // k1 = -0.4 folds the image back beyond a normalised radius of about 0.61: nothing maps to radius 1.
    let camera = Camera::pinhole(500.0, 500.0, 320.0, 240.0)
        .and_then(|c| c.with_distortion(BrownConrady { k1: -0.4, ..Default::default() }))
        .expect("valid camera");
    let mut pixels: Vec<Vector2<f64>> =
        (0..20).map(|i| Vector2::new(300.0 + 2.0 * i as f64, 250.0)).collect();
    pixels[7] = Vector2::new(320.0 + 500.0, 240.0);
    let points: Vec<Vector3<f64>> = (0..20).map(|i| Vector3::new(0.01 * i as f64, 0.0, 2.0)).collect();
    let error = estimate_absolute_pose(&camera, &pixels, &points, &AbsolutePoseOptions::default())
        .expect_err("not undistortable");
    assert_eq!(error, GeometryError::Undistortion { index: 7 });
}
