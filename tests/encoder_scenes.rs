//! The scenes that embed a frozen pretrained encoder (ALIKE-n from ../shared), built by `tests/run.sh` from the
//! shared frames and encoder on every run (they are not committed: the encoder's weights stay in ../shared):
//! - the lookup scene of issue 22 (`ascore-train map --method lookup`, a map of 300 RedKitchen frames),
//!   `ASCORE_LOOKUP_SCENE`;
//! - the regression scene of issue 12 (`ascore-train map`, A-SCoRe's head trained on the frozen encoder's
//!   features for a short budget), `ASCORE_FROZEN_SCENE`.
//!
//! As dense scenes they need no code path of their own; these tests hold them to that, each:
//! - golden tensors: tract reproduces ONNX Runtime on real held-out frames (for the lookup graph its TopK,
//!   Gather, ArgMax and int8 Cast included);
//! - `ascore eval` of the scene agrees with the trainer's `evaluate` on the same frames
//!   (`ASCORE_LOOKUP_TRAINER_EVAL`, `ASCORE_FROZEN_TRAINER_EVAL`, written by tests/run.sh);
//! - uploaded over HTTP to a real server on loopback, it says it embeds third-party weights and localizes
//!   held-out frames.
#![cfg(feature = "ort")]

mod support;

use std::path::PathBuf;
use std::process::Command;

use ascore::geometry::Camera;
use ascore::model::{BackendKind, BackendOptions, SceneModel, preprocess};
use reqwest::blocking::Client;
use serde_json::Value;
use support::{ADMIN_TOKEN, ServerProcess, frame_jpeg, json_f64s, kinect_form, manifest_dir};

/// Held-out frames (none is in the map) from three parts of the sequence.
const FRAMES: [usize; 3] = [60, 460, 860];

/// One of the two scenes: where tests/run.sh put it and its trainer evaluation, its `method`, the held-out
/// camera-centre error (cm) each of the HTTP test's frames must stay under, and the environment of the served
/// pipeline (`ascore eval` and the server).
struct EncoderScene {
    scene_env: &'static str,
    trainer_eval_env: &'static str,
    method: &'static str,
    max_error_cm: f64,
    served_env: &'static [(&'static str, &'static str)],
}

// The lookup scene's held-out median is 2.3 cm (BENCHMARKS.md); the first frame after each mapped block is easy.
const LOOKUP: EncoderScene = EncoderScene {
    scene_env: "ASCORE_LOOKUP_SCENE",
    trainer_eval_env: "ASCORE_LOOKUP_TRAINER_EVAL",
    method: "lookup",
    max_error_cm: 10.0,
    served_env: &[],
};

// The test build of the regression scene trains for two minutes on 120 frames (tests/run.sh), far from the
// curve's accuracy (BENCHMARKS.md): the bound says it localizes at all, not how well a full mapping does. The
// confidence gate is off because its curve was fitted on the regression demo and refuses most of this weak
// scene's poses; the tests hold the pipeline, not the gate (a full mapping loses 2.5 % to it: BENCHMARKS.md).
const FROZEN: EncoderScene = EncoderScene {
    scene_env: "ASCORE_FROZEN_SCENE",
    trainer_eval_env: "ASCORE_FROZEN_TRAINER_EVAL",
    method: "regression",
    max_error_cm: 100.0,
    served_env: &[("ASCORE_MIN_CONFIDENCE", "0")],
};

fn env_path(name: &str) -> PathBuf {
    let value = std::env::var_os(name).unwrap_or_else(|| {
        panic!("set {name} (tests/run.sh builds the encoder scenes with ascore-train map and sets it)")
    });
    let path = PathBuf::from(value);
    assert!(path.is_file(), "{}: missing; run tests/run.sh", path.display());
    path
}

fn scene_bytes(scene: &EncoderScene) -> Vec<u8> {
    std::fs::read(env_path(scene.scene_env)).expect("scene file")
}

fn load(scene: &EncoderScene, kind: BackendKind) -> SceneModel {
    let options = BackendOptions { kind, threads: 1, sessions: 1, ..BackendOptions::default() };
    SceneModel::from_onnx_bytes(&scene_bytes(scene), &options).expect("the scene loads as a dense scene")
}

fn camera() -> Camera {
    Camera::pinhole(525.0, 525.0, 320.0, 240.0).expect("7-Scenes colour intrinsics")
}

fn tract_reproduces_onnx_runtime(scene: &EncoderScene) {
    let (tract, onnxruntime) = (load(scene, BackendKind::Tract), load(scene, BackendKind::Ort));
    assert_eq!(tract.contract.raw["method"], scene.method);
    for index in FRAMES {
        let image = image::load_from_memory(&frame_jpeg(index)).expect("JPEG");
        let input = preprocess(&image, &camera(), &tract.contract).expect("preprocess");
        let a = tract.infer(&input.image_b1hw).expect("tract");
        let b = onnxruntime.infer(&input.image_b1hw).expect("ONNX Runtime");
        assert_eq!(a.len(), b.len());
        // A lookup cell's coordinate is a softmax over each retrieved frame's best cell (an ArgMax): a rounding
        // difference can in principle flip one ArgMax, so the count of differing cells is checked, not only
        // the largest difference.
        let cells = a.len() / 3;
        let differing = (0..cells)
            .filter(|&c| (0..3).any(|axis| (a[axis * cells + c] - b[axis * cells + c]).abs() > 1e-4))
            .count();
        let max = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0_f32, f32::max);
        eprintln!(
            "frame {index}: {differing} of {cells} cells differ by > 1e-4 m; max difference {max:.2e} m"
        );
        assert!(differing * 100 <= cells, "frame {index}: {differing} of {cells} cells differ");
    }
}

#[test]
fn tract_reproduces_onnx_runtime_on_the_lookup_graph() {
    tract_reproduces_onnx_runtime(&LOOKUP);
}

#[test]
fn tract_reproduces_onnx_runtime_on_the_frozen_encoder_regression_graph() {
    tract_reproduces_onnx_runtime(&FROZEN);
}

fn ascore_eval_agrees_with_the_trainers_evaluate(scene: &EncoderScene) {
    let trainer = env_path(scene.trainer_eval_env);
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(&trainer).expect("report")).expect("JSON");
    let names: Vec<String> = report["frames"]
        .as_array()
        .expect("frames")
        .iter()
        .map(|f| f["frame"].as_str().expect("name").trim_start_matches("frame-").to_owned())
        .collect();
    let numbers: Vec<String> =
        names.iter().map(|n| n.parse::<usize>().expect("frame number").to_string()).collect();
    let dir = tempfile::tempdir().expect("tempdir");
    let json = dir.path().join("eval.json");
    let output = Command::new(env!("CARGO_BIN_EXE_ascore"))
        .arg("eval")
        .arg("--scene")
        .arg(env_path(scene.scene_env))
        .arg("--dataset")
        .arg(manifest_dir().join("../shared/data/7scenes-redkitchen"))
        .args(["--split", "all", "--frames", &numbers.join(","), "--json"])
        .arg(&json)
        .arg("--compare")
        .arg(&trainer)
        .envs(scene.served_env.iter().copied())
        .output()
        .expect("ascore eval");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    let ours: Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("eval.json")).expect("JSON");
    let (a, b) = (&ours["summary"], &report["summary"]);
    eprintln!("ascore eval {a}\ntrainer {b}");
    assert_eq!(a["frames"], b["frames"]);
    let median = |s: &Value| s["median_translation_cm"].as_f64().expect("median");
    // Two decoders, two resizers, two RANSACs: per frame the poses differ by RANSAC's noise, which grows with the
    // scene's error. The server's median must lie inside the distribution-free 95 % interval of the trainer's
    // median over its own frames (order statistics n/2 -+ 1.96 sqrt(n)/2), or within 5 % or 0.5 cm of it.
    // A scene of a few cm has a narrow interval; a short test build at tens of cm (CI's was 36 cm) a wide one.
    let mut errors_cm: Vec<f64> = report["frames"]
        .as_array()
        .expect("frames")
        .iter()
        .map(|f| f["translation_cm"].as_f64().filter(|_| f["localized"] == true).unwrap_or(f64::INFINITY))
        .collect();
    errors_cm.sort_by(f64::total_cmp);
    let n = errors_cm.len() as f64;
    let half_width = 1.96 * n.sqrt() / 2.0;
    let (low, high) = (
        errors_cm[((n / 2.0 - half_width).floor().max(0.0)) as usize],
        errors_cm[((n / 2.0 + half_width).ceil() as usize).min(errors_cm.len() - 1)],
    );
    let tolerance_cm = (0.05 * median(b)).max(0.5);
    let (ours, theirs) = (median(a), median(b));
    assert!(
        (low..=high).contains(&ours) || (ours - theirs).abs() < tolerance_cm,
        "median {ours} cm outside the trainer's 95 % interval {low}..{high} cm (its median {theirs} cm)"
    );
    let share = |s: &Value| s["pct_5cm_5deg"].as_f64().expect("share");
    assert!((share(a) - share(b)).abs() <= 10.0, "{} vs {} % within 5 cm / 5 deg", share(a), share(b));
}

#[test]
fn ascore_eval_agrees_with_the_trainers_evaluate_on_the_lookup_scene() {
    ascore_eval_agrees_with_the_trainers_evaluate(&LOOKUP);
}

#[test]
fn ascore_eval_agrees_with_the_trainers_evaluate_on_the_regression_scene() {
    ascore_eval_agrees_with_the_trainers_evaluate(&FROZEN);
}

fn uploaded_over_http_localizes_held_out_frames(scene: &EncoderScene) {
    let scenes = tempfile::tempdir().expect("tempdir");
    let server = ServerProcess::start(scenes.path(), scene.served_env);
    let client = Client::builder().timeout(std::time::Duration::from_secs(120)).build().expect("client");
    let response = client
        .put(server.url("/v1/scenes/kitchen"))
        .bearer_auth(ADMIN_TOKEN)
        .header("content-type", "application/octet-stream")
        .body(scene_bytes(scene))
        .send()
        .expect("PUT");
    assert_eq!(response.status().as_u16(), 201, "{}", server.log());
    let details: Value = response.json().expect("JSON");
    assert_eq!(details["contract"]["method"], scene.method);
    assert_eq!(details["contract"]["architecture"]["encoder"]["licence"], "BSD-3-Clause");
    let notice = serde_json::json!({"name": "ALIKE-n", "licence": "BSD-3-Clause"});
    assert_eq!(details["embedded_encoder"], notice, "the scene says it embeds third-party weights");
    let mut errors_cm = Vec::new();
    for index in FRAMES {
        let answer: Value = client
            .post(server.url("/v1/scenes/kitchen/localize"))
            .multipart(kinect_form(frame_jpeg(index)))
            .send()
            .expect("POST")
            .json()
            .expect("JSON");
        assert_eq!(answer["localized"], true, "frame {index}: {answer}");
        let stem = manifest_dir().join(format!("../shared/data/7scenes-redkitchen/frames/frame-{index:06}"));
        let truth = ascore::eval::read_pose(&stem.with_extension("pose.txt")).expect("pose");
        let centre = json_f64s(&answer["camera_center"], "camera_center");
        let error_m = ((centre[0] - truth[(0, 3)]).powi(2)
            + (centre[1] - truth[(1, 3)]).powi(2)
            + (centre[2] - truth[(2, 3)]).powi(2))
        .sqrt();
        errors_cm.push(error_m * 100.0);
    }
    eprintln!("{} scene over HTTP, camera centre errors: {errors_cm:?} cm", scene.method);
    assert!(errors_cm.iter().all(|&cm| cm < scene.max_error_cm), "{errors_cm:?}");
}

#[test]
fn lookup_scene_uploaded_over_http_localizes_held_out_frames() {
    uploaded_over_http_localizes_held_out_frames(&LOOKUP);
}

#[test]
fn regression_scene_uploaded_over_http_localizes_held_out_frames() {
    uploaded_over_http_localizes_held_out_frames(&FROZEN);
}
