//! Fuzzing by property (issue 18): mutated real JPEG and PNG files through the decoder, and mutated localize
//! requests through the real router with the demo scene. Nothing may panic, every decoded image is within the
//! limits, and every answer is a 200 or a problem+json with a client-error status (never a 5xx).
//!
//! The test command runs a bounded number of cases with a fixed seed; for longer runs set `ASCORE_FUZZ_CASES`
//! (for example `ASCORE_FUZZ_CASES=20000 cargo test --release --test fuzz_inputs`).

mod support;

use std::cell::{Cell, RefCell};
use std::io::Cursor;

use ascore::api::{AppState, app};
use ascore::config::{RawConfig, ServeConfig};
use ascore::decode::{DecodeLimits, decode_image};
use axum::body::Body;
use axum::http::Request;
use image::ImageFormat;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use support::{demo_model, frame_jpeg};
use tower::Service;

fn cases(default: u32) -> u32 {
    std::env::var("ASCORE_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// A runner with a fixed seed, so that a failure reproduces.
fn runner(cases: u32) -> TestRunner {
    let config = Config { cases, failure_persistence: None, ..Config::default() };
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &[7; 32]))
}

/// The real inputs mutated: a RedKitchen JPEG, and the same frame as a small grey PNG.
fn seeds() -> Vec<Vec<u8>> {
    let jpeg = frame_jpeg(460);
    let image = image::load_from_memory(&jpeg).expect("decodes").resize_exact(
        160,
        120,
        image::imageops::FilterType::Triangle,
    );
    let mut png = Vec::new();
    image.to_luma8().write_to(&mut Cursor::new(&mut png), ImageFormat::Png).expect("PNG");
    vec![jpeg, png]
}

#[derive(Debug, Clone)]
enum Mutation {
    /// Overwrite bytes at (offset fraction, value).
    Overwrite(Vec<(f64, u8)>),
    /// Keep the first fraction of the file.
    Truncate(f64),
    /// Insert bytes at an offset fraction.
    Insert(f64, Vec<u8>),
    /// Set the big-endian u32 at a header offset (PNG width/height at 16/20; JPEG SOF fields nearby).
    HeaderWord(usize, u32),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        prop::collection::vec((0.0..1.0f64, any::<u8>()), 1..16).prop_map(Mutation::Overwrite),
        (0.0..1.0f64).prop_map(Mutation::Truncate),
        (0.0..1.0f64, prop::collection::vec(any::<u8>(), 1..64)).prop_map(|(at, b)| Mutation::Insert(at, b)),
        (8usize..200, prop_oneof![Just(0u32), Just(1), Just(u32::MAX), 1u32..100_000, any::<u32>()])
            .prop_map(|(at, v)| Mutation::HeaderWord(at, v)),
    ]
}

fn apply(seed: &[u8], mutations: &[Mutation]) -> Vec<u8> {
    let mut bytes = seed.to_vec();
    for mutation in mutations {
        let at = |fraction: f64, len: usize| ((fraction * len as f64) as usize).min(len.saturating_sub(1));
        match mutation {
            Mutation::Overwrite(edits) => {
                for &(fraction, value) in edits {
                    if !bytes.is_empty() {
                        let i = at(fraction, bytes.len());
                        bytes[i] = value;
                    }
                }
            }
            Mutation::Truncate(fraction) => bytes.truncate(at(*fraction, bytes.len())),
            Mutation::Insert(fraction, extra) => {
                let i = at(*fraction, bytes.len());
                bytes.splice(i..i, extra.iter().copied());
            }
            Mutation::HeaderWord(offset, value) => {
                if offset + 4 <= bytes.len() {
                    bytes[*offset..offset + 4].copy_from_slice(&value.to_be_bytes());
                }
            }
        }
    }
    bytes
}

#[test]
fn mutated_images_never_panic_the_decoder_and_stay_within_limits() {
    let seeds = seeds();
    let limits = DecodeLimits { max_pixels: 4_000_000, max_aspect_ratio: 4.0 };
    let strategy = (0..seeds.len(), prop::collection::vec(mutation(), 1..4));
    let (decoded, refused) = (Cell::new(0u32), Cell::new(0u32));
    runner(cases(512))
        .run(&strategy, |(seed, mutations)| {
            let bytes = apply(&seeds[seed], &mutations);
            match decode_image(&bytes, &limits) {
                Ok(image) => {
                    decoded.set(decoded.get() + 1);
                    let (w, h) = (u64::from(image.width()), u64::from(image.height()));
                    prop_assert!(w * h <= limits.max_pixels && w.max(h) <= 4 * w.min(h), "{w}x{h}");
                }
                Err(error) => {
                    refused.set(refused.get() + 1);
                    let code = error.code();
                    prop_assert!(
                        ["invalid_image", "image_too_large", "unsupported_image_shape"].contains(&code),
                        "{code}: {error}"
                    );
                }
            }
            Ok(())
        })
        .expect("no mutated image panics or escapes the limits");
    eprintln!("fuzz decode: {} decoded, {} refused", decoded.get(), refused.get());
}

/// A localize request with its body's bytes mutated: multipart with the real JPEG, or JSON with base64.
#[test]
fn mutated_localize_requests_get_an_answer_or_a_client_error() {
    use base64::Engine;
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("redkitchen.onnx"), demo_model()).expect("scene");
    let raw = RawConfig { scenes: Some(dir.path().to_path_buf()), workers: Some(2), ..RawConfig::default() };
    let state = AppState::open(ServeConfig::from_raw(raw).expect("config")).expect("state");
    let router = app(state);
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("runtime");
    let jpeg = frame_jpeg(460);
    let multipart = [
        &b"--b\r\ncontent-disposition: form-data; name=\"image\"; filename=\"f.jpg\"\r\ncontent-type: image/jpeg\r\n\r\n"[..],
        &jpeg,
        b"\r\n--b\r\ncontent-disposition: form-data; name=\"fx\"\r\n\r\n525\r\n--b\r\ncontent-disposition: form-data; \
          name=\"fy\"\r\n\r\n525\r\n--b\r\ncontent-disposition: form-data; name=\"cx\"\r\n\r\n320\r\n--b\r\n\
          content-disposition: form-data; name=\"cy\"\r\n\r\n240\r\n--b--\r\n",
    ]
    .concat();
    let json = serde_json::json!({
        "image_base64": base64::engine::general_purpose::STANDARD.encode(&jpeg),
        "fx": 525.0, "fy": 525.0, "cx": 320.0, "cy": 240.0,
    })
    .to_string()
    .into_bytes();
    let bodies = [("multipart/form-data; boundary=b", multipart), ("application/json", json)];
    // Mutations of the request's small parts (field names, numbers, boundaries, JSON syntax) matter most: the
    // image's own bytes are the decoder test's. Offsets are drawn in the first 400 bytes and the last 300.
    let edit = prop_oneof![
        (0usize..400, any::<u8>()).prop_map(|(i, v)| (false, i, v)),
        (0usize..300, any::<u8>()).prop_map(|(i, v)| (true, i, v)),
    ];
    let strategy = (0..bodies.len(), prop::collection::vec(edit, 0..6), prop::option::of(0.0..1.0f64));
    let statuses = RefCell::new(std::collections::BTreeMap::new());
    runner(cases(48))
        .run(&strategy, |(which, edits, truncate)| {
            let (content_type, body) = &bodies[which];
            let mut body = body.clone();
            for (from_end, offset, value) in edits {
                let i =
                    if from_end { body.len().saturating_sub(1 + offset) } else { offset.min(body.len() - 1) };
                body[i] = value;
            }
            if let Some(fraction) = truncate {
                body.truncate((fraction * body.len() as f64) as usize);
            }
            let request = Request::post("/v1/scenes/redkitchen/localize")
                .header("content-type", *content_type)
                .body(Body::from(body))
                .expect("request");
            let response = runtime.block_on(router.clone().call(request)).expect("infallible");
            let status = response.status().as_u16();
            *statuses.borrow_mut().entry(status).or_insert(0u32) += 1;
            if status != 200 {
                let content_type = response.headers().get("content-type").and_then(|v| v.to_str().ok());
                prop_assert_eq!(content_type, Some("application/problem+json"));
                prop_assert!((400..500).contains(&status), "status {}", status);
            }
            Ok(())
        })
        .expect("every mutated request gets an answer or a client error");
    eprintln!("fuzz requests: statuses {:?}", statuses.borrow());
}
