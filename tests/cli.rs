//! The `ascore localize`, `ascore eval` and `ascore bench inference` commands on real files, through the binary.

use std::path::PathBuf;
use std::process::Command;

fn manifest_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn frames_dir() -> PathBuf {
    manifest_dir().join("../shared/data/7scenes-redkitchen/frames")
}

fn ascore(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ascore")).args(args).output().expect("run ascore")
}

fn path(p: &std::path::Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

/// `ascore localize` of held-out frame 460 with the demo scene and `intrinsics`.
fn localize_frame_460(intrinsics: &str) -> std::process::Output {
    let model = manifest_dir().join("models/redkitchen.onnx");
    let image = frames_dir().join("frame-000460.color.jpg");
    ascore(&["localize", "--scene", path(&model), "--image", path(&image), "--intrinsics", intrinsics])
}

#[test]
fn localize_prints_the_http_answer() {
    let output = localize_frame_460("525,525,320,240");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let answer: serde_json::Value = serde_json::from_slice(&output.stdout).expect("JSON answer");
    for key in [
        "localized",
        "reason",
        "world_from_camera",
        "camera_from_world",
        "inliers",
        "confidence",
        "timings_ms",
    ] {
        assert!(answer.get(key).is_some(), "{key}");
    }
}

#[test]
fn eval_writes_csv_and_json_and_counts_an_unreadable_frame() {
    let dir = tempfile::tempdir().expect("tempdir");
    for n in [60, 61] {
        for suffix in ["color.jpg", "pose.txt"] {
            let name = format!("frame-{n:06}.{suffix}");
            std::fs::copy(frames_dir().join(&name), dir.path().join(&name)).expect("copy");
        }
    }
    std::fs::write(dir.path().join("frame-000062.color.jpg"), b"not a jpeg").expect("write");
    std::fs::copy(frames_dir().join("frame-000062.pose.txt"), dir.path().join("frame-000062.pose.txt"))
        .expect("copy");
    let (json, csv, plots) =
        (dir.path().join("eval.json"), dir.path().join("eval.csv"), dir.path().join("plots"));
    // A trainer report in `ascore-train evaluate`'s format for the same frames (values made up: this checks the
    // matching and the arithmetic; README has the real comparison).
    let trainer = dir.path().join("trainer.json");
    let frame = |name: &str, cm: f64| {
        serde_json::json!({"frame": name, "localized": true, "translation_cm": cm, "rotation_deg": 1.0, "inliers": 50,
                           "inference_ms": 10.0, "pnp_ms": 30.0})
    };
    let report = serde_json::json!({"frames": [frame("frame-000060", 3.0), frame("frame-000061", 7.0), frame("frame-999999", 1.0)]});
    std::fs::write(&trainer, report.to_string()).expect("write");
    let model = manifest_dir().join("models/redkitchen.onnx");
    let output = ascore(&[
        "eval",
        "--scene",
        path(&model),
        "--dataset",
        path(dir.path()),
        "--json",
        path(&json),
        "--csv",
        path(&csv),
        "--plots",
        path(&plots),
        "--compare",
        path(&trainer),
    ]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(stderr.contains("skipped frame-000062: error[invalid_image]"), "{stderr}");
    // Regression (issue 20): redirected, the progress was one line of carriage returns.
    assert!(!stderr.contains('\r') && stderr.contains("eval: 3/3 frames\n"), "{stderr:?}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("JSON");
    assert_eq!(report["summary"]["frames"], 3);
    // Regression (issue 20): its own report given to --compare is refused, not read as the trainer's.
    let again =
        ascore(&["eval", "--scene", path(&model), "--dataset", path(dir.path()), "--compare", path(&json)]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("not an `ascore-train evaluate --json` report"));
    assert_eq!(report["summary"]["unreadable"], 1);
    assert_eq!(report["comparison"]["frames"], 2, "the two readable frames the trainer report also has");
    assert_eq!(report["comparison"]["trainer"]["median_translation_cm"], 7.0);
    assert_eq!(report["comparison"]["trainer_median_ms"], 40.0);
    for picture in ["positions.svg", "cumulative.svg"] {
        let svg = std::fs::read_to_string(plots.join(picture)).expect("picture written");
        assert!(
            svg.starts_with("<svg") && (svg.contains("<circle") || svg.contains("<polyline")),
            "{picture}"
        );
    }
    for key in ["localized", "median_translation_cm", "median_rotation_deg", "pct_5cm_5deg", "pct_10cm_5deg"]
    {
        assert!(report["summary"].get(key).is_some(), "{key}");
    }
    let csv = std::fs::read_to_string(&csv).expect("csv");
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 4);
    assert!(lines[0].starts_with("frame,translation_cm,rotation_deg,inliers"));
    assert_eq!(lines[1].split(',').count(), lines[0].split(',').count());
}

/// Regression (issue 13): `ascore localize` took a principal point of 0 or below, which HTTP refuses; both
/// now validate through `service::input::camera`.
#[test]
fn localize_refuses_the_intrinsics_http_refuses() {
    for intrinsics in ["525,525,-1,240", "525,525,320,0", "525,525,nan,240"] {
        let output = localize_frame_460(intrinsics);
        assert!(!output.status.success(), "{intrinsics}");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains("error[invalid_intrinsics]"), "{intrinsics}: {stderr}");
    }
}

#[test]
fn eval_refuses_bad_datasets_with_a_message_and_a_failing_exit_code() {
    let dir = tempfile::tempdir().expect("tempdir");
    let model = manifest_dir().join("models/redkitchen.onnx");
    let empty = ascore(&["eval", "--scene", path(&model), "--dataset", path(dir.path())]);
    assert!(!empty.status.success());
    assert!(String::from_utf8_lossy(&empty.stderr).contains("error[invalid_file_format]"));
    std::fs::copy(frames_dir().join("frame-000060.color.jpg"), dir.path().join("frame-000060.color.jpg"))
        .expect("copy");
    let no_pose = ascore(&["eval", "--scene", path(&model), "--dataset", path(dir.path())]);
    assert!(!no_pose.status.success());
    assert!(String::from_utf8_lossy(&no_pose.stderr).contains("no pose file"));
    let bad_intrinsics = ascore(&[
        "eval",
        "--scene",
        path(&model),
        "--dataset",
        path(dir.path()),
        "--intrinsics",
        "0,525,320,240",
    ]);
    assert!(String::from_utf8_lossy(&bad_intrinsics.stderr).contains("error[invalid_intrinsics]"));
}

/// `ascore bench inference` on both bundled scenes (dense and sparse), with a real frame as the input: one JSON
/// object with ordered, positive statistics; tract's profile for the dense one; a clear refusal of a bad backend.
#[test]
fn bench_inference_times_dense_and_sparse_scenes() {
    let image = frames_dir().join("frame-000460.color.jpg");
    for (scene, profile) in [("models/redkitchen.onnx", true), ("models/redkitchen-sparse.onnx", false)] {
        let model = manifest_dir().join(scene);
        let mut args =
            vec!["bench", "inference", "--model", path(&model), "--runs", "3", "--image", path(&image)];
        if profile {
            args.push("--profile");
        }
        let output = ascore(&args);
        assert!(output.status.success(), "{scene}: {}", String::from_utf8_lossy(&output.stderr));
        let report: serde_json::Value = serde_json::from_slice(&output.stdout).expect("one JSON object");
        assert_eq!(
            (report["backend"].as_str(), report["runs"].as_u64()),
            (Some("tract"), Some(3)),
            "{report}"
        );
        let (median, p95) =
            (report["median_ms"].as_f64().expect("median"), report["p95_ms"].as_f64().expect("p95"));
        assert!(median > 0.0 && p95 >= median, "{report}");
        assert_eq!(report["input_hw"], serde_json::json!([120, 160]));
        if profile {
            let ops = report["profile"]["ops"].as_array().expect("profile");
            assert!(
                ops.iter().any(|op| op["op"].as_str().is_some_and(|name| name.contains("MatMul"))),
                "{ops:?}"
            );
        }
    }
    let model = manifest_dir().join("models/redkitchen.onnx");
    let output = ascore(&["bench", "inference", "--model", path(&model), "--backend", "onnx"]);
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("invalid_config"));
}

/// Without a home (a service with no HOME or XDG_DATA_HOME) `localize` needs no scenes folder and works, and
/// `serve` on the default folder stops with a configuration error that names the setting to use instead.
#[test]
fn without_a_home_localize_works_and_serve_names_the_scenes_setting() {
    let model = manifest_dir().join("models/redkitchen.onnx");
    let image = frames_dir().join("frame-000460.color.jpg");
    let homeless = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_ascore"))
            .args(args)
            .env_remove("HOME")
            .env_remove("XDG_DATA_HOME")
            .env_remove("ASCORE_SCENES")
            .output()
            .expect("run ascore")
    };
    let localized = homeless(&[
        "localize",
        "--scene",
        path(&model),
        "--image",
        path(&image),
        "--intrinsics",
        "525,525,320,240",
    ]);
    assert!(localized.status.success(), "{}", String::from_utf8_lossy(&localized.stderr));
    let served = homeless(&["serve", "--listen", "127.0.0.1:0"]);
    let stderr = String::from_utf8_lossy(&served.stderr);
    assert!(!served.status.success(), "{stderr}");
    assert!(stderr.contains("invalid_config") && stderr.contains("ASCORE_SCENES"), "{stderr}");
}
