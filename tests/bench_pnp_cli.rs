//! The `ascore bench pnp` command as a user runs it: real case files in `pnp-case-v1` on disk, the real binary,
//! its JSON-lines output parsed back.

mod common;

use std::path::Path;
use std::process::Command;

use common::{kinect, scene};
use serde_json::{Value, json};

fn write_case(dir: &Path, id: &str, set: &str, ratio: f64, seed: u64) -> Value {
    let s = scene(seed, kinect(), (640.0, 480.0), 1200, ratio, 1.0);
    let r = s.camera_from_world.rotation_matrix();
    let t = s.camera_from_world.translation();
    let correspondences: Vec<[f64; 5]> =
        s.pixels.iter().zip(&s.points_world).map(|(p, x)| [p.x, p.y, x.x, x.y, x.z]).collect();
    let case = json!({
        "format": "pnp-case-v1", "id": id, "set": set, "seed": [seed], "width": 640, "height": 480,
        "fx": 525.0, "fy": 525.0, "cx": 320.0, "cy": 240.0,
        "R_gt": (0..9).map(|k| r[(k / 3, k % 3)]).collect::<Vec<_>>(),
        "t_gt": [t.x, t.y, t.z],
        "C_gt": s.camera_from_world.camera_center().as_slice(),
        "inlier_ratio": ratio, "noise_px": 1.0, "num_correspondences": correspondences.len(),
        "correspondences": correspondences,
        "is_inlier": s.is_inlier.iter().map(|&b| b as u8).collect::<Vec<_>>(),
    });
    let file = format!("{id}.json");
    std::fs::write(dir.join(&file), case.to_string()).expect("write case");
    json!({"id": id, "file": file, "set": set, "inlier_ratio": ratio})
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("ascore-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

#[test]
fn writes_one_row_per_case_and_method_in_the_peer_schema() {
    let dir = temp_dir("bench-pnp");
    let entries = vec![
        write_case(&dir, "dense_r1_000", "dense", 1.0, 1),
        write_case(&dir, "dense_r0.2_000", "dense", 0.2, 2),
        write_case(&dir, "sparse_r0.5_000", "sparse", 0.5, 3),
    ];
    std::fs::write(dir.join("manifest.json"), json!({"format": "pnp-case-v1", "cases": entries}).to_string())
        .expect("manifest");
    let out = dir.join("ours.jsonl");
    let status = Command::new(env!("CARGO_BIN_EXE_ascore"))
        .args(["bench", "pnp", "--cases"])
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .args(["--methods", "ascore,ascore_dsacstar", "--sets", "dense"])
        .output()
        .expect("run ascore");
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let rows: Vec<Value> = std::fs::read_to_string(&out)
        .expect("output")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert_eq!(rows.len(), 4, "2 dense cases x 2 methods");
    for row in &rows {
        for key in ["id", "set", "ratio", "method", "time_ms", "ok", "num_inliers", "iterations"] {
            assert!(row.get(key).is_some(), "missing {key} in {row}");
        }
        assert_eq!(row["set"], "dense");
        assert_eq!(row["ok"], true, "{row}");
        assert!(row["rot_deg"].as_f64().expect("rot_deg") < 0.5, "{row}");
        assert!(row["trans_cm"].as_f64().expect("trans_cm") < 3.0, "{row}");
        assert!(row["time_ms"].as_f64().expect("time") > 0.0);
    }
    let methods: Vec<&str> = rows.iter().map(|r| r["method"].as_str().expect("method")).collect();
    assert_eq!(methods, ["ascore", "ascore_dsacstar", "ascore", "ascore_dsacstar"]);
}

#[test]
fn a_missing_manifest_or_a_broken_case_is_a_clear_error() {
    let dir = temp_dir("bench-pnp-bad");
    let run = |dir: &Path| {
        Command::new(env!("CARGO_BIN_EXE_ascore"))
            .args(["bench", "pnp", "--cases"])
            .arg(dir)
            .arg("--out")
            .arg(dir.join("out.jsonl"))
            .output()
            .expect("run ascore")
    };
    let missing = run(&dir);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("manifest.json"));

    std::fs::write(dir.join("broken.json"), "{\"format\": \"pnp-case-v1\", \"id\": 3}").expect("write");
    let manifest =
        json!({"cases": [{"id": "broken", "file": "broken.json", "set": "dense", "inlier_ratio": 1.0}]});
    std::fs::write(dir.join("manifest.json"), manifest.to_string()).expect("write");
    let broken = run(&dir);
    assert!(!broken.status.success());
    let message = String::from_utf8_lossy(&broken.stderr);
    assert!(message.contains("broken.json"), "{message}");

    let bad_threshold = Command::new(env!("CARGO_BIN_EXE_ascore"))
        .args(["bench", "pnp", "--cases"])
        .arg(&dir)
        .arg("--out")
        .arg(dir.join("out.jsonl"))
        .args(["--threshold-px", "0"])
        .output()
        .expect("run ascore");
    assert!(!bad_threshold.status.success());
    let message = String::from_utf8_lossy(&bad_threshold.stderr);
    assert!(message.contains("error[invalid_solver_options]"), "{message}");

    let unknown = Command::new(env!("CARGO_BIN_EXE_ascore"))
        .args(["bench", "pnp", "--cases", ".", "--out", "x.jsonl", "--methods", "opencv"])
        .output()
        .expect("run ascore");
    assert_eq!(unknown.status.code(), Some(2));
}
