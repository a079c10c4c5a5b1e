//! Golden tensors for the trainer-server contract (written by `ascore-train golden`, tests/golden/): tract must
//! reproduce ONNX Runtime's output on the trainer's input, and the server's preprocessing of the original JPEG
//! must reproduce the trainer's input.

use std::path::PathBuf;

use ascore::decode::{DecodeLimits, decode_image};
use ascore::geometry::Camera;
use ascore::model::{BackendOptions, SceneModel, preprocess};
use sha2::Digest;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn golden() -> serde_json::Value {
    let text =
        std::fs::read_to_string(repo().join("tests/golden/frame-000460.golden.json")).expect("golden file");
    serde_json::from_str(&text).expect("JSON")
}

fn demo() -> (Vec<u8>, SceneModel) {
    let bytes = std::fs::read(repo().join("models/redkitchen.onnx")).expect("demo scene");
    let model = SceneModel::from_onnx_bytes(&bytes, &BackendOptions::default())
        .expect("the demo scene loads in tract");
    (bytes, model)
}

fn trainer_input() -> image::GrayImage {
    let name = golden()["input_png"].as_str().expect("input_png").to_owned();
    image::open(repo().join("tests/golden").join(name)).expect("PNG").to_luma8()
}

#[test]
fn tract_reproduces_onnx_runtime_on_the_golden_input() {
    let golden = golden();
    let (bytes, model) = demo();
    let sha: String = sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(
        golden["model_sha256"].as_str(),
        Some(sha.as_str()),
        "golden files are stale; see training/tests/test_golden.py"
    );
    let input: Vec<f32> =
        trainer_input().as_raw().iter().map(|&v| f32::from(v) / 255.0 * 2.0 - 1.0).collect();
    let output = model.infer(&input).expect("inference");
    let expected: Vec<f64> = golden["scene_coordinates"]
        .as_array()
        .expect("array")
        .iter()
        .map(|v| v.as_f64().expect("f64"))
        .collect();
    assert_eq!(output.len(), expected.len());
    let max_difference =
        output.iter().zip(&expected).map(|(a, b)| (f64::from(*a) - b).abs()).fold(0.0, f64::max);
    eprintln!("tract vs ONNX Runtime: max difference {max_difference:.2e} m over {} values", output.len());
    assert!(max_difference < 1e-4, "{max_difference}");
}

#[test]
fn server_preprocessing_reproduces_the_trainers_input() {
    let (_, model) = demo();
    let jpeg = std::fs::read(repo().join("../shared/data/7scenes-redkitchen/frames/frame-000460.color.jpg"))
        .expect("frame");
    let image = decode_image(&jpeg, &DecodeLimits::default()).expect("decodes");
    let camera = Camera::pinhole(525.0, 525.0, 320.0, 240.0).expect("camera");
    let input = preprocess(&image, &camera, &model.contract).expect("preprocess");
    let trainer = trainer_input();
    assert_eq!(input.image_b1hw.len(), trainer.as_raw().len());
    let differences: Vec<f64> = input
        .image_b1hw
        .iter()
        .zip(trainer.as_raw())
        .map(|(ours, &theirs)| ((f64::from(*ours) + 1.0) / 2.0 * 255.0 - f64::from(theirs)).abs())
        .collect();
    let mean = differences.iter().sum::<f64>() / differences.len() as f64;
    let max = differences.iter().copied().fold(0.0, f64::max);
    eprintln!("server vs trainer input: mean {mean:.3}, max {max:.1} grey levels");
    // Both decode the same JPEG (different IDCTs) and resize with a triangle filter (different rounding).
    assert!(mean < 0.5 && max <= 2.0, "mean {mean}, max {max}");
    assert!((input.camera.fx() - 525.0 / 4.0).abs() < 1e-12 && (input.camera.cx() - 80.0).abs() < 1e-12);
}

/// The bundled sparse scene and its golden records (`ascore-train golden` on three held-out frames).
const SPARSE_MODEL: &str = "models/redkitchen-sparse.onnx";
const SPARSE_GOLDEN: &str = "tests/golden/sparse";

fn sparse_goldens() -> Vec<(serde_json::Value, image::GrayImage)> {
    let dir = repo().join(SPARSE_GOLDEN);
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("sparse golden folder")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.to_string_lossy().ends_with(".golden.json"))
        .collect();
    paths.sort();
    assert!(paths.len() >= 3, "expected golden records for three frames in {}", dir.display());
    paths
        .into_iter()
        .map(|path| {
            let record: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).expect("golden")).expect("JSON");
            let png = dir.join(record["input_png"].as_str().expect("input_png"));
            (record, image::open(png).expect("PNG").to_luma8())
        })
        .collect()
}

fn keypoint_set(value: &serde_json::Value) -> std::collections::BTreeSet<(i64, i64)> {
    keypoint_set_in_order(value).into_iter().collect()
}

/// The server's keypoints (tract running the exported detector, then the shared selection rule) against the
/// trainer's torch detector on the same real frames; and its coordinates at the common keypoints (bilinear
/// sampling in Rust, the head in tract) against ONNX Runtime's with the trainer's sampling.
#[test]
fn sparse_keypoints_and_coordinates_match_the_trainer_on_real_frames() {
    let bytes = std::fs::read(repo().join(SPARSE_MODEL)).expect("sparse demo scene");
    let sha: String = sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
    let model = SceneModel::from_onnx_bytes(&bytes, &BackendOptions::default()).expect("sparse scene loads");
    assert_eq!(model.contract.mode, "sparse");
    for (record, input_png) in sparse_goldens() {
        assert_eq!(record["model_sha256"].as_str(), Some(sha.as_str()), "stale sparse golden files");
        let input: Vec<f32> = input_png.as_raw().iter().map(|&v| f32::from(v) / 255.0 * 2.0 - 1.0).collect();
        let ours: std::collections::BTreeSet<(i64, i64)> =
            model.keypoints(&input).expect("keypoints").iter().map(|[x, y]| (*x as i64, *y as i64)).collect();
        let torch = keypoint_set(&record["keypoints_torch"]);
        let common = ours.intersection(&torch).count();
        eprintln!(
            "{}: {} keypoints in Rust, {} in the trainer's torch detector, {common} in common",
            record["image"],
            ours.len(),
            torch.len()
        );
        // Scores within float rounding of the threshold or of a neighbour may flip one keypoint.
        assert!(common as f64 >= 0.98 * torch.len().max(ours.len()) as f64, "{common} of {}", torch.len());

        let golden_points: std::collections::BTreeMap<(i64, i64), Vec<f64>> =
            keypoint_set_in_order(&record["keypoints_onnxruntime"])
                .into_iter()
                .zip(record["scene_coordinates_n3"].as_array().expect("coordinates"))
                .map(|(k, p)| {
                    (k, p.as_array().expect("xyz").iter().map(|v| v.as_f64().expect("f64")).collect())
                })
                .collect();
        let found = model.correspondences(&input).expect("correspondences");
        let mut compared = 0;
        let mut max_difference = 0.0_f64;
        for (pixel, point) in found.pixels.iter().zip(&found.points_world) {
            if let Some(expected) = golden_points.get(&(pixel.x as i64, pixel.y as i64)) {
                for axis in 0..3 {
                    max_difference = max_difference.max((point[axis] - expected[axis]).abs());
                }
                compared += 1;
            }
        }
        eprintln!("  coordinates at {compared} common keypoints: max difference {max_difference:.2e} m");
        assert!(compared as f64 >= 0.98 * golden_points.len() as f64);
        assert!(max_difference < 1e-4, "{max_difference}");
    }
}

fn keypoint_set_in_order(value: &serde_json::Value) -> Vec<(i64, i64)> {
    value
        .as_array()
        .expect("keypoints")
        .iter()
        .map(|p| (p[0].as_i64().expect("x"), p[1].as_i64().expect("y")))
        .collect()
}
