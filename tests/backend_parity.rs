//! Every inference backend gives the same scene coordinates on real frames (within 1e-4 m), and the same pose
//! through the one pipeline: tract (the default) against ONNX Runtime (cargo feature `ort`, the library from
//! `ORT_DYLIB_PATH`; `tests/run.sh` points it at the trainer's onnxruntime wheel).
#![cfg(feature = "ort")]

use std::path::PathBuf;

use ascore::config::{RawConfig, ServeConfig};
use ascore::geometry::Camera;
use ascore::localize::{LocalizeOptions, localize};
use ascore::model::{BackendKind, BackendOptions, Device, SceneModel, preprocess};

/// Largest difference allowed between backends, metres (issue 6).
const TOLERANCE_M: f32 = 1e-4;
/// Frames from three parts of the shared RedKitchen sequence, all held out from the demo's training.
const FRAMES: [&str; 3] = ["frame-000060", "frame-000460", "frame-000860"];

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn frame_path(name: &str) -> PathBuf {
    let path = repo().join("../shared/data/7scenes-redkitchen/frames").join(format!("{name}.color.jpg"));
    assert!(path.exists(), "{} is missing: these tests read the shared RedKitchen frames", path.display());
    path
}

fn load(kind: BackendKind, threads: usize) -> SceneModel {
    assert!(
        std::env::var_os("ORT_DYLIB_PATH").is_some(),
        "set ORT_DYLIB_PATH to libonnxruntime.so (tests/run.sh uses the one in the trainer's venv)"
    );
    let bytes = std::fs::read(repo().join("models/redkitchen.onnx")).expect("demo scene");
    let options = BackendOptions { kind, threads, sessions: 2, ..BackendOptions::default() };
    SceneModel::from_onnx_bytes(&bytes, &options).expect("the demo scene loads")
}

fn camera() -> Camera {
    Camera::pinhole(525.0, 525.0, 320.0, 240.0).expect("7-Scenes colour intrinsics")
}

#[test]
fn tract_and_onnx_runtime_agree_on_real_frames() {
    let tract = load(BackendKind::Tract, 1);
    let onnxruntime = load(BackendKind::Ort, 1);
    assert_eq!((tract.backend_name(), onnxruntime.backend_name()), ("tract", "ort"));
    for name in FRAMES {
        let image = image::open(frame_path(name)).expect("JPEG");
        let input = preprocess(&image, &camera(), &tract.contract).expect("preprocess");
        let a = tract.infer(&input.image_b1hw).expect("tract");
        let b = onnxruntime.infer(&input.image_b1hw).expect("ONNX Runtime");
        assert_eq!(a.len(), b.len());
        let max = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0_f32, f32::max);
        eprintln!("{name}: tract vs ONNX Runtime max difference {max:.2e} m over {} values", a.len());
        assert!(max < TOLERANCE_M, "{name}: {max}");
    }
}

#[test]
fn onnx_runtime_with_two_threads_and_concurrent_queries_gives_the_same_output() {
    let single = load(BackendKind::Ort, 1);
    let threaded = load(BackendKind::Ort, 2);
    let image = image::open(frame_path(FRAMES[1])).expect("JPEG");
    let input = preprocess(&image, &camera(), &single.contract).expect("preprocess");
    let reference = single.infer(&input.image_b1hw).expect("ONNX Runtime");
    // Two queries at once take the scene's two sessions.
    std::thread::scope(|scope| {
        let runs: Vec<_> = (0..2).map(|_| scope.spawn(|| threaded.infer(&input.image_b1hw))).collect();
        for run in runs {
            let output = run.join().expect("thread").expect("inference");
            let max = output.iter().zip(&reference).map(|(x, y)| (x - y).abs()).fold(0.0_f32, f32::max);
            assert!(max < TOLERANCE_M, "{max}");
        }
    });
}

#[test]
fn the_pipeline_finds_the_same_pose_on_both_backends() {
    let config = ServeConfig::from_raw(RawConfig::default()).expect("defaults");
    let bytes = std::fs::read(frame_path(FRAMES[1])).expect("JPEG");
    let answer = |model: &SceneModel| {
        localize("redkitchen", model, &bytes, &camera(), &LocalizeOptions::default(), &config.pipeline)
            .expect("localize")
    };
    let (a, b) = (answer(&load(BackendKind::Tract, 1)), answer(&load(BackendKind::Ort, 1)));
    assert!(a.localized && b.localized, "{:?} / {:?}", a.reason, b.reason);
    // The same seed and coordinates equal to 1e-4 m give the same RANSAC inliers, so the poses agree closely.
    assert_eq!(a.inliers, b.inliers);
    let centre = |answer: &ascore::localize::Localization| answer.camera_center.expect("localized");
    let gap = centre(&a).iter().zip(centre(&b)).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    eprintln!("camera centres: tract {:?}, ONNX Runtime {:?}", centre(&a), centre(&b));
    assert!(gap < 1e-3, "camera centres differ by {gap} m");
}

/// The PyPI CPU wheel has no CUDA execution provider: asking for CUDA must fail the registration with a message
/// naming it, not fall back to the CPU silently.
#[test]
fn cuda_without_the_provider_is_a_clear_error() {
    let bytes = std::fs::read(repo().join("models/redkitchen.onnx")).expect("demo scene");
    let options =
        BackendOptions { kind: BackendKind::Ort, device: Device::Cuda, ..BackendOptions::default() };
    let error = SceneModel::from_onnx_bytes(&bytes, &options).expect_err("no CUDA provider in the CPU wheel");
    assert!(error.to_string().contains("CUDA"), "{error}");
}
