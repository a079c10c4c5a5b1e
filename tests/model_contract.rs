//! Golden tensors for the trainer-server contract (written by `ascore-train golden`, tests/golden/): tract must
//! reproduce ONNX Runtime's output on the trainer's input, and the server's preprocessing of the original JPEG
//! must reproduce the trainer's input.

use std::path::PathBuf;

use ascore::decode::decode_image;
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
    let image = decode_image(&jpeg, 1 << 24).expect("decodes");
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
