//! Drift check: the committed OpenAPI document is the one the code generates.

use std::path::PathBuf;

#[test]
fn committed_openapi_document_matches_the_code() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json");
    let committed = std::fs::read_to_string(&path).expect("openapi/openapi.json is committed");
    let generated = ascore::api::openapi::spec_json();
    assert!(
        committed == generated,
        "openapi/openapi.json differs from the code; regenerate it with `cargo run -- openapi > openapi/openapi.json`"
    );
}

#[test]
fn the_document_is_openapi_3_1_and_describes_every_route() {
    let spec: serde_json::Value = serde_json::from_str(&ascore::api::openapi::spec_json()).expect("JSON");
    assert!(spec["openapi"].as_str().expect("version").starts_with("3.1"));
    for (path, method) in [
        ("/v1/scenes/{scene}/localize", "post"),
        ("/v1/scenes", "get"),
        ("/v1/scenes/{scene}", "get"),
        ("/v1/scenes/{scene}", "put"),
        ("/v1/scenes/{scene}", "delete"),
        ("/healthz", "get"),
        ("/readyz", "get"),
        ("/metrics", "get"),
    ] {
        assert!(spec["paths"][path][method].is_object(), "{method} {path} is documented");
    }
    let localize = &spec["paths"]["/v1/scenes/{scene}/localize"]["post"];
    assert!(localize["requestBody"]["content"]["multipart/form-data"].is_object());
    let answer = &spec["components"]["schemas"]["Localization"]["properties"];
    for key in [
        "localized",
        "reason",
        "world_from_camera",
        "camera_from_world",
        "camera_center",
        "inliers",
        "inlier_ratio",
        "reprojection_rmse_px",
        "confidence",
        "timings_ms",
    ] {
        assert!(answer[key].is_object(), "answer key {key} is in the schema");
    }
}
