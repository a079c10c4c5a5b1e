//! Black-box HTTP tests: a real server on a loopback port (in process, or the `ascore` binary where a process
//! must be killed), real uploads of the bundled demo scene, real held-out RedKitchen frames from ../shared, a
//! real HTTP client.

use std::io::Read;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use ascore::api::AppState;
use ascore::config::{RawConfig, ServeConfig};
use nalgebra::{Matrix3, Matrix4, Vector3};
use prost::Message;
use reqwest::blocking::{Client, multipart};
use serde_json::Value;

mod support;

use support::{
    ADMIN_TOKEN, ServerProcess, demo_model, json_f64s, kinect_form, manifest_dir, pose_error, pose_from_json,
};

const DEMO_SCENE: &str = "redkitchen";

fn frames_dir() -> PathBuf {
    manifest_dir().join("../shared/data/7scenes-redkitchen/frames")
}

/// A held-out frame's JPEG and its true camera-to-world pose (the flat layout's pose.txt, OpenCV axes).
fn frame(index: usize) -> (Vec<u8>, Matrix4<f64>) {
    let stem = frames_dir().join(format!("frame-{index:06}"));
    let jpeg = std::fs::read(stem.with_extension("color.jpg")).expect("shared RedKitchen frame");
    (jpeg, ascore::eval::read_pose(&stem.with_extension("pose.txt")).expect("pose"))
}

/// The demo's held-out query frames (README): 60-99, 260-299, ..., 860-899.
fn held_out_frames(step: usize) -> Vec<usize> {
    (0..5).flat_map(|block| (block * 200 + 60..block * 200 + 100).step_by(step)).collect()
}

/// A server in this process on 127.0.0.1:0, stopped (gracefully) on drop.
struct Server {
    address: SocketAddr,
    state: AppState,
    _dir: Option<tempfile::TempDir>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Server {
    fn start(raw: RawConfig) -> Self {
        let dir = tempfile::tempdir().expect("tempdir");
        let raw = RawConfig { scenes: Some(dir.path().to_path_buf()), ..raw };
        let mut server = Self::start_in(raw);
        server._dir = Some(dir);
        server
    }

    fn start_in(raw: RawConfig) -> Self {
        let defaults = RawConfig {
            listen: Some("127.0.0.1:0".into()),
            admin_token: Some(ADMIN_TOKEN.into()),
            workers: Some(2),
            ..RawConfig::default()
        };
        Self::start_config(ServeConfig::from_raw(defaults.overridden_by(raw)).expect("valid config"))
    }

    fn start_config(config: ServeConfig) -> Self {
        let state = AppState::open(config).expect("state");
        let kept = state.clone();
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        listener.set_nonblocking(true).expect("nonblocking");
        let address = listener.local_addr().expect("address");
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("runtime");
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::from_std(listener).expect("listener");
                ascore::api::serve(state, listener, async move {
                    let _ = stopped.await;
                })
                .await
                .expect("serve");
            });
        });
        Self { address, state: kept, _dir: None, stop: Some(stop), thread: Some(thread) }
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.address)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn http_client() -> Client {
    Client::builder().timeout(Duration::from_secs(120)).build().expect("client")
}

fn register(client: &Client, server: &Server, scene: &str, bytes: Vec<u8>) -> reqwest::blocking::Response {
    client
        .put(server.url(&format!("/v1/scenes/{scene}")))
        .bearer_auth(ADMIN_TOKEN)
        .header("content-type", "application/octet-stream")
        .body(bytes)
        .send()
        .expect("PUT")
}

fn localize(client: &Client, server: &Server, scene: &str, image: Vec<u8>) -> reqwest::blocking::Response {
    client
        .post(server.url(&format!("/v1/scenes/{scene}/localize")))
        .multipart(kinect_form(image))
        .send()
        .expect("POST")
}

fn upper_median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn problem(response: reqwest::blocking::Response) -> (u16, Value) {
    let status = response.status().as_u16();
    let content_type = response.headers().get("content-type").map(|v| v.to_str().unwrap_or("").to_owned());
    assert_eq!(content_type.as_deref(), Some("application/problem+json"), "status {status}");
    let body: Value = response.json().expect("problem JSON");
    assert_eq!(body["status"], status, "{body}");
    assert!(body["type"].as_str().expect("type").ends_with(body["code"].as_str().expect("code")), "{body}");
    (status, body)
}

#[test]
fn demo_scene_uploaded_over_http_localizes_held_out_frames_at_its_documented_accuracy() {
    let server = Server::start(RawConfig::default());
    let client = http_client();
    let response = register(&client, &server, DEMO_SCENE, demo_model());
    assert_eq!(response.status().as_u16(), 201);
    let details: Value = response.json().expect("JSON");
    assert_eq!(details["id"], DEMO_SCENE);
    assert!(
        details["embedded_encoder"].is_null(),
        "the demo is trained from scratch: no third-party weights"
    );
    let documented = &details["contract"]["accuracy"];
    let documented_cm =
        documented["median_translation_cm"].as_f64().expect("documented accuracy in the contract");
    let documented_deg = documented["median_rotation_deg"].as_f64().expect("documented rotation accuracy");

    let listed: Value = client.get(server.url("/v1/scenes")).send().expect("GET").json().expect("JSON");
    assert_eq!(listed["scenes"][0]["sha256"], details["sha256"]);

    let frames = held_out_frames(4);
    let (mut translations, mut rotations) = (Vec::new(), Vec::new());
    for &index in &frames {
        let (jpeg, world_from_camera_gt) = frame(index);
        let response = localize(&client, &server, DEMO_SCENE, jpeg);
        assert_eq!(response.status().as_u16(), 200, "frame {index}");
        let answer: Value = response.json().expect("JSON");
        assert_eq!(answer["scene"], DEMO_SCENE);
        let timings = &answer["timings_ms"];
        for stage in ["decode", "preprocess", "inference", "ransac", "total"] {
            assert!(timings[stage].as_f64().expect("timing") >= 0.0, "{stage}");
        }
        let confidence = answer["confidence"].as_f64().expect("confidence");
        assert!((0.0..=1.0).contains(&confidence));
        if answer["localized"] == true {
            let (cm, deg) = pose_error(&answer, &world_from_camera_gt);
            // The two directions are each other's inverse, and the centre is world_from_camera's translation.
            let (r_cw, t_cw) = pose_from_json(&answer["camera_from_world"]);
            let centre = json_f64s(&answer["camera_center"], "camera_center");
            assert!(
                (-(r_cw.transpose() * t_cw) - Vector3::new(centre[0], centre[1], centre[2])).norm() < 1e-9
            );
            translations.push(cm);
            rotations.push(deg);
        } else {
            assert!(answer["reason"]["code"].is_string());
            translations.push(f64::INFINITY);
            rotations.push(f64::INFINITY);
        }
    }
    let (median_cm, median_deg) = (upper_median(translations), upper_median(rotations));
    eprintln!(
        "{} held-out frames over HTTP: median {median_cm:.1} cm / {median_deg:.2} deg \
         (documented for all 200 with the trainer's evaluate: {documented_cm:.1} cm / {documented_deg:.2} deg)",
        frames.len()
    );
    // A quarter of the held-out frames and another RANSAC: allow 30 % and a little absolute slack.
    assert!(median_cm <= documented_cm * 1.3 + 2.0, "median {median_cm} cm vs documented {documented_cm}");
    assert!(
        median_deg <= documented_deg * 1.3 + 0.5,
        "median {median_deg} deg vs documented {documented_deg}"
    );
}

/// The bundled sparse scene (issue 7): registered over HTTP like a dense one, answering with its mode and solving
/// at its keypoints, at the accuracy its contract documents (the trainer's `evaluate` on all 200 held-out frames).
#[test]
fn sparse_scene_uploaded_over_http_localizes_held_out_frames_at_its_documented_accuracy() {
    let server = Server::start(RawConfig::default());
    let client = http_client();
    let bytes =
        std::fs::read(manifest_dir().join("models/redkitchen-sparse.onnx")).expect("sparse demo scene");
    let response = register(&client, &server, "redkitchen-sparse", bytes);
    assert_eq!(response.status().as_u16(), 201);
    let details: Value = response.json().expect("JSON");
    let contract = &details["contract"];
    assert_eq!(contract["mode"], "sparse");
    let max_keypoints = contract["detector"]["max_keypoints"].as_u64().expect("max_keypoints");
    let documented = &contract["accuracy"];
    let documented_cm = documented["median_translation_cm"].as_f64().expect("documented accuracy");
    let documented_deg = documented["median_rotation_deg"].as_f64().expect("documented rotation accuracy");
    let (mut translations, mut rotations) = (Vec::new(), Vec::new());
    for index in held_out_frames(4) {
        let (jpeg, world_from_camera_gt) = frame(index);
        let response = localize(&client, &server, "redkitchen-sparse", jpeg);
        assert_eq!(response.status().as_u16(), 200, "frame {index}");
        let answer: Value = response.json().expect("JSON");
        assert_eq!(answer["mode"], "sparse");
        let correspondences = answer["correspondences"].as_u64().expect("correspondences");
        assert!(correspondences <= max_keypoints, "{correspondences} correspondences");
        let (cm, deg) = if answer["localized"] == true {
            pose_error(&answer, &world_from_camera_gt)
        } else {
            (f64::INFINITY, f64::INFINITY)
        };
        translations.push(cm);
        rotations.push(deg);
    }
    let (median_cm, median_deg) = (upper_median(translations), upper_median(rotations));
    eprintln!(
        "sparse, 50 held-out frames over HTTP: median {median_cm:.1} cm / {median_deg:.2} deg (documented: \
         {documented_cm:.1} cm / {documented_deg:.2} deg)"
    );
    assert!(median_cm <= documented_cm * 1.3 + 2.0, "median {median_cm} cm vs documented {documented_cm}");
    assert!(
        median_deg <= documented_deg * 1.3 + 0.5,
        "median {median_deg} deg vs documented {documented_deg}"
    );
}

/// The demo model with its scene offset (the initializer added by the graph's last node) moved by `shift_m`:
/// every scene coordinate, and so every camera centre, moves by the same amount.
fn shifted_model(shift_m: [f32; 3]) -> Vec<u8> {
    let mut proto = tract_onnx::pb::ModelProto::decode(&demo_model()[..]).expect("demo is ONNX");
    let graph = proto.graph.as_mut().expect("graph");
    let output = graph.output[0].name.clone();
    let last = graph.node.iter().find(|n| n.output.contains(&output)).expect("output node");
    assert_eq!(last.op_type, "Add");
    let offset_name = last.input[1].clone();
    let offset = graph.initializer.iter_mut().find(|t| t.name == offset_name).expect("offset initializer");
    let mut values: Vec<f32> = if offset.raw_data.is_empty() {
        offset.float_data.clone()
    } else {
        offset.raw_data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
    };
    assert_eq!(values.len(), 3);
    for (v, s) in values.iter_mut().zip(shift_m) {
        *v += s;
    }
    offset.float_data.clear();
    offset.raw_data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    proto.encode_to_vec()
}

/// The demo graph with its output moved to an inner tensor of another shape, contract untouched.
fn wrong_output_shape_model() -> Vec<u8> {
    let mut proto = tract_onnx::pb::ModelProto::decode(&demo_model()[..]).expect("demo is ONNX");
    let graph = proto.graph.as_mut().expect("graph");
    let inner = graph.node.iter().rev().find(|n| n.op_type == "Relu").expect("a Relu").output[0].clone();
    graph.output[0].name = inner;
    graph.output[0].r#type = None;
    proto.encode_to_vec()
}

fn without_contract() -> Vec<u8> {
    let mut proto = tract_onnx::pb::ModelProto::decode(&demo_model()[..]).expect("demo is ONNX");
    proto.metadata_props.clear();
    proto.encode_to_vec()
}

/// A real 20000 x 20000 1-bit PNG (50 MB of pixels, about 50 kB compressed).
fn huge_png() -> Vec<u8> {
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, 20_000, 20_000);
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_depth(png::BitDepth::One);
        let mut writer = encoder.write_header().expect("header");
        let mut stream = writer.stream_writer().expect("stream");
        let row = vec![0u8; 2500];
        for _ in 0..20_000 {
            std::io::Write::write_all(&mut stream, &row).expect("row");
        }
        stream.finish().expect("finish");
    }
    bytes
}

/// Sends only the head of a request with `Expect: 100-continue` and a `Content-Length`, as a well-behaved
/// client with a large body does, and reads the final answer: (status, content type, body).
fn expect_continue(
    address: SocketAddr,
    method: &str,
    path: &str,
    length: usize,
    token: Option<&str>,
) -> (u16, String, String) {
    use std::io::Write;
    let mut stream = std::net::TcpStream::connect(address).expect("connect");
    stream.set_read_timeout(Some(Duration::from_secs(30))).expect("timeout");
    let auth = token.map(|t| format!("authorization: Bearer {t}\r\n")).unwrap_or_default();
    let head = format!(
        "{method} {path} HTTP/1.1\r\nhost: {address}\r\ncontent-type: multipart/form-data; boundary=b\r\n\
         content-length: {length}\r\nexpect: 100-continue\r\n{auth}connection: close\r\n\r\n"
    );
    stream.write_all(head.as_bytes()).expect("write head");
    let mut response = String::new();
    stream.read_to_string(&mut response).expect("read answer");
    let (head, body) = response.split_once("\r\n\r\n").expect("a complete answer");
    assert!(!head.contains(" 100 "), "the server must not ask for the body: {head}");
    let status = head.split_whitespace().nth(1).expect("status").parse().expect("number");
    let content_type = head
        .lines()
        .find_map(|l| l.to_ascii_lowercase().strip_prefix("content-type: ").map(str::to_owned))
        .unwrap_or_default();
    (status, content_type, body.to_owned())
}

fn form_with(image: Vec<u8>, fields: &[(&str, &str)]) -> multipart::Form {
    let mut form = multipart::Form::new()
        .part("image", multipart::Part::bytes(image).file_name("x").mime_str("image/jpeg").expect("mime"));
    for (name, value) in fields {
        form = form.text(name.to_string(), value.to_string());
    }
    form
}

const KINECT: [(&str, &str); 4] = [("fx", "525"), ("fy", "525"), ("cx", "320"), ("cy", "240")];

#[test]
fn bad_input_gets_a_problem_with_a_code_and_changes_nothing() {
    let server = Server::start(RawConfig {
        max_image_bytes: Some(4 << 20),
        max_model_bytes: Some(8 << 20),
        ..RawConfig::default()
    });
    let client = http_client();
    assert_eq!(register(&client, &server, DEMO_SCENE, demo_model()).status().as_u16(), 201);
    let scenes_before: Value =
        client.get(server.url("/v1/scenes")).send().expect("GET").json().expect("JSON");
    let (jpeg, _) = frame(60);
    let url = server.url(&format!("/v1/scenes/{DEMO_SCENE}/localize"));
    let post = |form: multipart::Form| client.post(&url).multipart(form).send().expect("POST");
    let with_intrinsics = |fx: &str, cx: &str| {
        [("fx", fx.to_owned()), ("fy", "525".into()), ("cx", cx.to_owned()), ("cy", "240".into())]
    };

    let mut cases: Vec<(&str, reqwest::blocking::Response, u16, &str)> = vec![
        ("empty image", post(form_with(Vec::new(), &KINECT)), 400, "invalid_image"),
        ("truncated JPEG", post(form_with(jpeg[..jpeg.len() / 3].to_vec(), &KINECT)), 400, "invalid_image"),
        (
            "not an image",
            post(form_with(b"GET / HTTP/1.1 and other text".to_vec(), &KINECT)),
            400,
            "invalid_image",
        ),
        ("20000x20000 PNG", post(form_with(huge_png(), &KINECT)), 422, "image_too_large"),
        ("missing fx", post(form_with(jpeg.clone(), &KINECT[1..])), 400, "invalid_request"),
        ("missing image", post(multipart::Form::new().text("fx", "525")), 400, "invalid_request"),
        (
            "text fx",
            post(form_with(jpeg.clone(), &[("fx", "wide"), ("fy", "525"), ("cx", "320"), ("cy", "240")])),
            400,
            "invalid_request",
        ),
        (
            "empty body",
            client.post(&url).header("content-type", "multipart/form-data; boundary=x").send().expect("POST"),
            400,
            "invalid_request",
        ),
        (
            "no content type",
            client.post(&url).body(jpeg.clone()).send().expect("POST"),
            400,
            "invalid_request",
        ),
        (
            "unknown scene",
            client
                .post(server.url("/v1/scenes/nowhere/localize"))
                .multipart(kinect_form(jpeg.clone()))
                .send()
                .expect("POST"),
            404,
            "scene_not_found",
        ),
        (
            "scene id ../x",
            client
                .post(server.url("/v1/scenes/..%2Fx/localize"))
                .multipart(kinect_form(jpeg.clone()))
                .send()
                .expect("POST"),
            400,
            "invalid_scene_id",
        ),
        (
            "unknown axes",
            client
                .post(format!("{url}?axes=left"))
                .multipart(kinect_form(jpeg.clone()))
                .send()
                .expect("POST"),
            400,
            "invalid_request",
        ),
        (
            "unknown route",
            client.get(server.url("/v2/anything")).send().expect("GET"),
            404,
            "route_not_found",
        ),
    ];
    for (name, fx, cx) in [
        ("NaN fx", "NaN", "320"),
        ("zero fx", "0", "320"),
        ("negative fx", "-525", "320"),
        ("infinite cx", "525", "inf"),
        ("negative cx", "525", "-320"),
    ] {
        let fields = with_intrinsics(fx, cx);
        let fields: Vec<(&str, &str)> = fields.iter().map(|(k, v)| (*k, v.as_str())).collect();
        cases.push((name, post(form_with(jpeg.clone(), &fields)), 400, "invalid_intrinsics"));
    }
    let put = |scene: &str, token: Option<&str>, body: Vec<u8>| {
        let mut request = client.put(server.url(&format!("/v1/scenes/{scene}"))).body(body);
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        request.send().expect("PUT")
    };
    cases.extend([
        ("PUT without token", put("other", None, demo_model()), 401, "unauthorized"),
        (
            "PUT with a wrong token",
            put("other", Some("not-the-admin-token-000"), demo_model()),
            401,
            "unauthorized",
        ),
        (
            "DELETE with a wrong token",
            client
                .delete(server.url(&format!("/v1/scenes/{DEMO_SCENE}")))
                .bearer_auth("nope")
                .send()
                .expect("DELETE"),
            401,
            "unauthorized",
        ),
        ("PUT ../x", put("..%2Fx", Some(ADMIN_TOKEN), demo_model()), 400, "invalid_scene_id"),
        ("PUT .hidden", put(".hidden", Some(ADMIN_TOKEN), demo_model()), 400, "invalid_scene_id"),
        (
            "PUT not ONNX",
            put("other", Some(ADMIN_TOKEN), b"\x08\x07 this is not a protobuf".repeat(100)),
            422,
            "invalid_model",
        ),
        (
            "PUT wrong output shape",
            put("other", Some(ADMIN_TOKEN), wrong_output_shape_model()),
            422,
            "invalid_model",
        ),
        (
            "PUT without contract",
            put("other", Some(ADMIN_TOKEN), without_contract()),
            422,
            "invalid_contract",
        ),
        (
            "replace with a broken model",
            put(DEMO_SCENE, Some(ADMIN_TOKEN), without_contract()),
            422,
            "invalid_contract",
        ),
    ]);
    for (name, response, status, code) in cases {
        let (got_status, body) = problem(response);
        assert_eq!((got_status, body["code"].as_str()), (status, Some(code)), "{name}: {body}");
    }
    // Over the limits: refused from the declared length, before the client sends the body.
    let localize_path = format!("/v1/scenes/{DEMO_SCENE}/localize");
    for (method, path, length, token) in [
        ("POST", localize_path.as_str(), 5 << 20, None),
        ("PUT", "/v1/scenes/other", 9 << 20, Some(ADMIN_TOKEN)),
    ] {
        let (status, content_type, body) = expect_continue(server.address, method, path, length, token);
        assert_eq!(content_type, "application/problem+json");
        let body: Value = serde_json::from_str(&body).expect("problem JSON");
        assert_eq!((status, body["code"].as_str()), (413, Some("body_too_large")), "{method} {path}: {body}");
    }
    // Regression: a refused upload that sent `Expect: 100-continue` was drained, and the drain's first read made
    // hyper send `100 Continue`, so the client uploaded the whole model before its 401 (expect_continue
    // asserts that no 100 came).
    let (status, _, body) =
        expect_continue(server.address, "PUT", "/v1/scenes/other", 1 << 20, Some("wrong-token"));
    assert_eq!(status, 401, "{body}");

    // Nothing changed: the same scene with the same checksum, no stray files, and it still localizes.
    let scenes_after: Value = client.get(server.url("/v1/scenes")).send().expect("GET").json().expect("JSON");
    assert_eq!(scenes_before, scenes_after);
    let files: Vec<String> = std::fs::read_dir(server._dir.as_ref().expect("dir").path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(files, [format!("{DEMO_SCENE}.onnx")]);
    let answer: Value = localize(&client, &server, DEMO_SCENE, jpeg).json().expect("JSON");
    assert!(answer["localized"].is_boolean());

    let metrics = client.get(server.url("/metrics")).send().expect("GET").text().expect("text");
    assert!(metrics.contains("ascore_http_errors_total{code=\"invalid_intrinsics\"} 5"), "{metrics}");
    assert!(!metrics.contains("scene=\"nowhere\""), "unknown scenes create no label");
}

#[test]
fn without_an_admin_token_management_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = ServeConfig::from_raw(RawConfig {
        scenes: Some(dir.path().to_path_buf()),
        listen: Some("127.0.0.1:0".into()),
        ..RawConfig::default()
    })
    .expect("valid config");
    assert_eq!(config.admin_token, None);
    let server = Server::start_config(config);
    let response = http_client()
        .put(server.url("/v1/scenes/x"))
        .bearer_auth(ADMIN_TOKEN)
        .body(demo_model())
        .send()
        .expect("PUT");
    let (status, body) = problem(response);
    assert_eq!((status, body["code"].as_str()), (403, Some("management_disabled")));
    assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 0);
}

#[test]
fn replacing_a_scene_while_queries_run_fails_no_query_and_later_queries_use_the_new_model() {
    let server = Arc::new(Server::start(RawConfig {
        workers: Some(2),
        queue_depth: Some(64),
        ..RawConfig::default()
    }));
    let client = http_client();
    assert_eq!(register(&client, &server, DEMO_SCENE, demo_model()).status().as_u16(), 201);
    let (jpeg, _) = frame(60);
    let centre_x = |answer: &Value| answer["camera_center"][0].as_f64();
    let first: Value = localize(&client, &server, DEMO_SCENE, jpeg.clone()).json().expect("JSON");
    let old_x = centre_x(&first).expect("the frame localizes with the demo scene");

    let replaced = Arc::new(AtomicBool::new(false));
    let (ok, after) = (Arc::new(AtomicUsize::new(0)), Arc::new(std::sync::Mutex::new(Vec::new())));
    let workers: Vec<_> = (0..3)
        .map(|_| {
            let (server, jpeg, replaced, ok, after) =
                (server.clone(), jpeg.clone(), replaced.clone(), ok.clone(), after.clone());
            std::thread::spawn(move || {
                let client = http_client();
                for _ in 0..8 {
                    let done_before = replaced.load(Ordering::SeqCst);
                    let response = localize(&client, &server, DEMO_SCENE, jpeg.clone());
                    assert_eq!(response.status().as_u16(), 200, "a query failed during the replacement");
                    let answer: Value = response.json().expect("JSON");
                    ok.fetch_add(1, Ordering::SeqCst);
                    if done_before {
                        after.lock().expect("lock").push(answer["camera_center"][0].as_f64());
                    }
                }
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    let response = register(&client, &server, DEMO_SCENE, shifted_model([1.0, 0.0, 0.0]));
    assert_eq!(response.status().as_u16(), 200, "replaced");
    replaced.store(true, Ordering::SeqCst);
    for worker in workers {
        worker.join().expect("no query failed");
    }
    assert_eq!(ok.load(Ordering::SeqCst), 24);
    let after = after.lock().expect("lock").clone();
    assert!(!after.is_empty(), "some queries started after the replacement");
    for x in after {
        let x = x.expect("localized with the new model");
        assert!((x - old_x - 1.0).abs() < 0.02, "centre x {x} is the old {old_x} + 1 m");
    }
}

/// Overload: with one worker and no queue, and the only place taken, a query is refused at once with 503 and
/// Retry-After, before its body is read; once the place is free, queries are served again.
#[test]
fn overload_is_answered_with_503_and_retry_after() {
    let server = Server::start(RawConfig {
        workers: Some(1),
        queue_depth: Some(0),
        retry_after_s: Some(3),
        ..RawConfig::default()
    });
    let client = http_client();
    assert_eq!(register(&client, &server, DEMO_SCENE, demo_model()).status().as_u16(), 201);
    let url = server.url(&format!("/v1/scenes/{DEMO_SCENE}/localize"));
    let held = server.state.service.compute.admit().expect("the only place");
    let (jpeg, _) = frame(60);
    let response = client.post(&url).multipart(kinect_form(jpeg.clone())).send().expect("POST");
    assert_eq!(response.headers().get("retry-after").and_then(|v| v.to_str().ok()), Some("3"));
    let (status, body) = problem(response);
    assert_eq!((status, body["code"].as_str()), (503, Some("overloaded")));
    drop(held);
    assert_eq!(localize(&client, &server, DEMO_SCENE, jpeg).status().as_u16(), 200, "serving again");
}

/// Regression (issue 18): a query took its place before its body was read, so one client trickling a body
/// held the only worker and every other query got 503. The body now arrives first.
#[test]
fn a_body_still_arriving_holds_no_worker() {
    let server = Server::start(RawConfig { workers: Some(1), queue_depth: Some(0), ..RawConfig::default() });
    let client = http_client();
    assert_eq!(register(&client, &server, DEMO_SCENE, demo_model()).status().as_u16(), 201);
    let url = server.url(&format!("/v1/scenes/{DEMO_SCENE}/localize"));
    let slow_url = url.clone();
    let slow = std::thread::spawn(move || {
        // A body that trickles in over ~1.5 s.
        struct Trickle(usize);
        impl Read for Trickle {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                if self.0 == 0 {
                    return Ok(0);
                }
                std::thread::sleep(Duration::from_millis(100));
                self.0 -= 1;
                buf[0] = b'x';
                Ok(1)
            }
        }
        let body = reqwest::blocking::Body::new(Trickle(15));
        http_client()
            .post(slow_url)
            .header("content-type", "application/json")
            .body(body)
            .send()
            .expect("slow POST")
    });
    std::thread::sleep(Duration::from_millis(500));
    let (jpeg, _) = frame(60);
    let started = Instant::now();
    assert_eq!(localize(&client, &server, DEMO_SCENE, jpeg).status().as_u16(), 200, "served beside it");
    assert!(started.elapsed() < Duration::from_secs(1), "before the slow body had arrived");
    let (status, _) = problem(slow.join().expect("slow request"));
    assert_eq!(status, 400, "the trickled body is not JSON");
}

/// Auth details (issue 18): the `Bearer` scheme is case-insensitive (RFC 9110), `/metrics` follows the query
/// token unless a metrics token is set, and only one upload is received at a time.
#[test]
fn bearer_scheme_is_case_insensitive_and_metrics_follow_the_query_token() {
    const QUERY: &str = "query-token-0123456789";
    const METRICS: &str = "metrics-token-0123456789";
    let server = Server::start(RawConfig { query_token: Some(QUERY.into()), ..RawConfig::default() });
    let client = http_client();
    let get = |path: &str, authorization: Option<&str>| {
        let mut request = client.get(server.url(path));
        if let Some(value) = authorization {
            request = request.header("authorization", value);
        }
        request.send().expect("GET").status().as_u16()
    };
    assert_eq!(get("/v1/scenes", None), 401);
    for scheme in ["Bearer", "bearer", "BEARER"] {
        assert_eq!(get("/v1/scenes", Some(&format!("{scheme} {QUERY}"))), 200, "{scheme}");
    }
    assert_eq!(get("/v1/scenes", Some(&format!("Bearer {}", QUERY.to_uppercase()))), 401, "tokens are exact");
    assert_eq!(get("/metrics", None), 401, "scene ids in the labels are as protected as the scene list");
    assert_eq!(get("/metrics", Some(&format!("Bearer {QUERY}"))), 200);
    let server = Server::start(RawConfig {
        query_token: Some(QUERY.into()),
        metrics_token: Some(METRICS.into()),
        ..RawConfig::default()
    });
    let status = |token: &str| {
        client.get(server.url("/metrics")).bearer_auth(token).send().expect("GET").status().as_u16()
    };
    assert_eq!(
        (status(METRICS), status(QUERY)),
        (200, 401),
        "a metrics token replaces the query token there"
    );
}

/// Uploads are buffered whole, so they are bounded (`max_concurrent_uploads`, default 1): a second upload
/// while one is still arriving is refused with 503, and accepted once the first is done.
#[test]
fn concurrent_uploads_are_bounded() {
    let server = Server::start(RawConfig::default());
    let url = server.url("/v1/scenes/first");
    let model = demo_model();
    let first = std::thread::spawn(move || {
        struct Slow(Vec<u8>, usize);
        impl Read for Slow {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                if self.1 == 0 {
                    std::thread::sleep(Duration::from_millis(800));
                }
                let n = buf.len().min(self.0.len() - self.1);
                buf[..n].copy_from_slice(&self.0[self.1..self.1 + n]);
                self.1 += n;
                Ok(n)
            }
        }
        let body = reqwest::blocking::Body::new(Slow(model, 0));
        http_client().put(url).bearer_auth(ADMIN_TOKEN).body(body).send().expect("PUT").status().as_u16()
    });
    std::thread::sleep(Duration::from_millis(300));
    let client = http_client();
    let (status, body) = problem(register(&client, &server, "second", demo_model()));
    assert_eq!((status, body["code"].as_str()), (503, Some("overloaded")));
    assert_eq!(first.join().expect("first upload"), 201);
    assert_eq!(register(&client, &server, "second", demo_model()).status().as_u16(), 201);
}

#[test]
fn metrics_follow_prometheus_conventions_and_scene_labels_go_with_the_scene() {
    let server = Server::start(RawConfig::default());
    let client = http_client();
    assert_eq!(register(&client, &server, "kitchen", demo_model()).status().as_u16(), 201);
    let (jpeg, _) = frame(260);
    assert_eq!(localize(&client, &server, "kitchen", jpeg).status().as_u16(), 200);
    let metrics = client.get(server.url("/metrics")).send().expect("GET").text().expect("text");
    for stage in ["decode", "preprocess", "inference", "ransac", "total"] {
        let line =
            format!("ascore_localize_stage_duration_seconds_count{{scene=\"kitchen\",stage=\"{stage}\"}} 1");
        assert!(metrics.contains(&line), "{line}\n{metrics}");
    }
    for name in [
        "ascore_scenes_loaded 1",
        "ascore_http_requests_in_flight 1",
        "ascore_compute_queue_depth 0",
        "# TYPE ascore_localize_requests_total counter",
        "# TYPE ascore_localize_inlier_ratio histogram",
        "ascore_localize_confidence_count{scene=\"kitchen\"} 1",
        "ascore_scene_operations_total{operation=\"register\",outcome=\"ok\"} 1",
    ] {
        assert!(metrics.contains(name), "{name}\n{metrics}");
    }
    let response =
        client.delete(server.url("/v1/scenes/kitchen")).bearer_auth(ADMIN_TOKEN).send().expect("DELETE");
    assert_eq!(response.status().as_u16(), 204);
    let metrics = client.get(server.url("/metrics")).send().expect("GET").text().expect("text");
    assert!(!metrics.contains("scene=\"kitchen\""), "{metrics}");
    assert!(metrics.contains("ascore_scenes_loaded 0"));
    let ready: Value = client.get(server.url("/readyz")).send().expect("GET").json().expect("JSON");
    assert_eq!(ready["status"], "ready");
}

#[test]
fn scenes_persist_across_a_restart() {
    let dir = tempfile::tempdir().expect("tempdir");
    let raw = || RawConfig { scenes: Some(dir.path().to_path_buf()), ..RawConfig::default() };
    let sha = {
        let server = Server::start_in(raw());
        let details: Value =
            register(&http_client(), &server, DEMO_SCENE, demo_model()).json().expect("JSON");
        details["sha256"].clone()
    };
    let server = Server::start_in(raw());
    let details: Value = http_client()
        .get(server.url(&format!("/v1/scenes/{DEMO_SCENE}")))
        .send()
        .expect("GET")
        .json()
        .expect("JSON");
    assert_eq!(details["sha256"], sha);
}

#[test]
fn sigkill_during_an_upload_leaves_the_old_or_the_new_scene_never_a_partial_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let old = demo_model();
    let new = shifted_model([0.0, 0.0, 1.0]);
    let sha = |bytes: &[u8]| {
        use sha2::Digest;
        sha2::Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect::<String>()
    };
    let (old_sha, new_sha) = (sha(&old), sha(&new));
    {
        let server = ServerProcess::start(dir.path(), &[]);
        let response = http_client()
            .put(server.url("/v1/scenes/kitchen"))
            .bearer_auth(ADMIN_TOKEN)
            .body(old.clone())
            .send()
            .expect("PUT");
        assert_eq!(response.status().as_u16(), 201);
        server.kill();
    }
    let mut seen = Vec::new();
    // Kill while the body is still arriving, while the model builds, and around the write.
    for delay_ms in [50, 400, 700, 900, 1100, 1500] {
        let server = ServerProcess::start(dir.path(), &[]);
        let url = server.url("/v1/scenes/kitchen");
        let body = new.clone();
        let upload = std::thread::spawn(move || {
            // The first half of the body arrives at once, the rest after 300 ms.
            struct Slow {
                data: Vec<u8>,
                at: usize,
                started: Instant,
            }
            impl Read for Slow {
                fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                    if self.at >= self.data.len() / 2 && self.started.elapsed() < Duration::from_millis(300) {
                        std::thread::sleep(Duration::from_millis(300));
                    }
                    let n = buf.len().min(self.data.len() - self.at).min(1 << 16);
                    buf[..n].copy_from_slice(&self.data[self.at..self.at + n]);
                    self.at += n;
                    Ok(n)
                }
            }
            let body = reqwest::blocking::Body::new(Slow { data: body, at: 0, started: Instant::now() });
            let _ = http_client().put(url).bearer_auth(ADMIN_TOKEN).body(body).send();
        });
        std::thread::sleep(Duration::from_millis(delay_ms));
        server.kill();
        let _ = upload.join();

        let server = ServerProcess::start(dir.path(), &[]);
        let details: Value =
            http_client().get(server.url("/v1/scenes/kitchen")).send().expect("GET").json().expect("JSON");
        let got = details["sha256"].as_str().expect("the scene is there after the restart").to_owned();
        assert!(got == old_sha || got == new_sha, "after a kill at {delay_ms} ms the scene is {got}");
        seen.push(got == new_sha);
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .expect("dir")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["kitchen.onnx"], "no partial files after the restart");
        server.kill();
    }
    eprintln!("new scene present after kills at 50..1500 ms: {seen:?}");
}

#[test]
fn json_body_with_base64_image_and_opengl_axes() {
    use base64::Engine;
    let server = Server::start(RawConfig::default());
    let client = http_client();
    assert_eq!(register(&client, &server, DEMO_SCENE, demo_model()).status().as_u16(), 201);
    let (jpeg, _) = frame(460);
    let opencv: Value = localize(&client, &server, DEMO_SCENE, jpeg.clone()).json().expect("JSON");
    let body = serde_json::json!({
        "image_base64": base64::engine::general_purpose::STANDARD.encode(&jpeg),
        "fx": 525.0, "fy": 525.0, "cx": 320.0, "cy": 240.0,
    });
    let url = server.url(&format!("/v1/scenes/{DEMO_SCENE}/localize?axes=arkit&return=world_from_camera"));
    let opengl: Value = client.post(url).json(&body).send().expect("POST").json().expect("JSON");
    assert_eq!(opengl["axes"], "opengl");
    assert!(opengl["camera_from_world"].is_null(), "only the requested direction");
    let (r_cv, t_cv) = pose_from_json(&opencv["world_from_camera"]);
    let (r_gl, t_gl) = pose_from_json(&opengl["world_from_camera"]);
    // Same camera centre; the camera's y and z axes flip: R_gl = R_cv diag(1, -1, -1).
    assert!((t_cv - t_gl).norm() < 1e-6, "{t_cv} vs {t_gl}");
    let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    assert!((r_cv * flip - r_gl).norm() < 1e-6);
}

#[test]
fn shutdown_drains_a_query_in_flight() {
    use base64::Engine;
    let mut server = Server::start(RawConfig::default());
    assert_eq!(register(&http_client(), &server, DEMO_SCENE, demo_model()).status().as_u16(), 201);
    let (jpeg, _) = frame(60);
    let body = serde_json::json!({
        "image_base64": base64::engine::general_purpose::STANDARD.encode(&jpeg),
        "fx": 525.0, "fy": 525.0, "cx": 320.0, "cy": 240.0,
    })
    .to_string()
    .into_bytes();
    // The body arrives in 10 pieces over about a second, so the query is in flight when shutdown begins.
    struct Pieces(Vec<u8>, usize);
    impl Read for Pieces {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            if self.1 >= self.0.len() {
                return Ok(0);
            }
            std::thread::sleep(Duration::from_millis(100));
            let n = (self.0.len() / 10 + 1).min(self.0.len() - self.1).min(buf.len());
            buf[..n].copy_from_slice(&self.0[self.1..self.1 + n]);
            self.1 += n;
            Ok(n)
        }
    }
    let url = server.url(&format!("/v1/scenes/{DEMO_SCENE}/localize"));
    let query = std::thread::spawn(move || {
        let body = reqwest::blocking::Body::new(Pieces(body, 0));
        let response = http_client().post(url).header("content-type", "application/json").body(body).send();
        response.map(|r| r.status().as_u16())
    });
    std::thread::sleep(Duration::from_millis(300));
    let address = server.address;
    drop(server.stop.take());
    server.thread.take().expect("server thread").join().expect("server stopped cleanly");
    assert_eq!(query.join().expect("query thread").expect("answered"), 200, "the in-flight query finished");
    assert!(std::net::TcpStream::connect(address).is_err(), "no longer accepting connections");
}

/// A runtime that cannot start would fail every scene; the server refuses to start instead of serving none.
/// (This test binary never starts ONNX Runtime otherwise: its environment is process-wide and set once.)
#[cfg(feature = "ort")]
#[test]
fn an_inference_runtime_that_cannot_start_stops_the_server_instead_of_serving_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("redkitchen.onnx"), demo_model()).expect("scene file");
    let raw = RawConfig {
        scenes: Some(dir.path().to_path_buf()),
        inference_backend: Some("ort".into()),
        ort_library: Some("/nonexistent/libonnxruntime.so".into()),
        ..RawConfig::default()
    };
    let config = ServeConfig::from_raw(raw).expect("a valid configuration");
    let error = AppState::open(config).expect_err("no ONNX Runtime library there");
    assert_eq!(error.code(), "invalid_config");
    assert!(error.to_string().contains("/nonexistent/libonnxruntime.so"), "{error}");
}

/// Issue 20: the default scenes folder was `models/` in the checkout, so a PUT over the demo or a DELETE of it
/// rewrote or deleted a tracked file. The default folder is now in the user's data directory, seeded with the
/// bundled scenes on first start and never again.
#[test]
fn put_and_delete_over_the_bundled_demo_on_the_default_folder_leave_the_checkout_unchanged() {
    let data = tempfile::tempdir().expect("tempdir");
    let env = [("XDG_DATA_HOME", data.path().to_str().expect("utf-8 path"))];
    let folder = data.path().join("ascore/scenes");
    let checkout =
        |file: &str| std::fs::read(manifest_dir().join("models").join(file)).expect("bundled scene");
    let (dense, sparse) = (checkout("redkitchen.onnx"), checkout("redkitchen-sparse.onnx"));
    let client = http_client();
    let scene_ids = |server: &ServerProcess| -> Vec<String> {
        let listed: Value = client.get(server.url("/v1/scenes")).send().expect("GET").json().expect("JSON");
        listed["scenes"]
            .as_array()
            .expect("scenes")
            .iter()
            .map(|s| s["id"].as_str().expect("id").to_owned())
            .collect()
    };
    let server = ServerProcess::start_on_default_scenes(&env);
    assert_eq!(scene_ids(&server), ["redkitchen", "redkitchen-sparse"]);
    assert!(server.log().contains("the bundled demo scenes copied in"), "{}", server.log());
    let replacement = shifted_model([0.1, 0.0, 0.0]);
    let put = client
        .put(server.url("/v1/scenes/redkitchen"))
        .bearer_auth(ADMIN_TOKEN)
        .header("content-type", "application/octet-stream")
        .body(replacement.clone())
        .send()
        .expect("PUT");
    assert_eq!(put.status(), 200);
    let delete = client
        .delete(server.url("/v1/scenes/redkitchen-sparse"))
        .bearer_auth(ADMIN_TOKEN)
        .send()
        .expect("DELETE");
    assert_eq!(delete.status(), 204);
    drop(server);
    // The checkout is as committed; the changes are in the data folder.
    assert_eq!((checkout("redkitchen.onnx"), checkout("redkitchen-sparse.onnx")), (dense, sparse));
    let git = Command::new("git")
        .args(["status", "--porcelain", "--", "models"])
        .current_dir(manifest_dir())
        .output()
        .expect("git status");
    assert!(git.status.success() && git.stdout.is_empty(), "{}", String::from_utf8_lossy(&git.stdout));
    assert_eq!(std::fs::read(folder.join("redkitchen.onnx")).expect("replaced scene"), replacement);
    assert!(!folder.join("redkitchen-sparse.onnx").exists());
    // A restart keeps the user's state: the deleted demo does not come back.
    let server = ServerProcess::start_on_default_scenes(&env);
    assert_eq!(scene_ids(&server), ["redkitchen"]);
}

/// `(c - origin) . axis` of the status report's plan: the projection the page draws.
fn plan_uv(plan: &Value, centre: &[f64]) -> [f64; 2] {
    let origin = json_f64s(&plan["origin"], "origin");
    let along = |axis: &str| {
        let axis = json_f64s(&plan[axis], axis);
        (0..3).map(|i| (centre[i] - origin[i]) * axis[i]).sum::<f64>()
    };
    [along("u_axis"), along("v_axis")]
}

#[test]
fn status_data_counts_answers_and_shows_recent_positions_from_above_over_the_mapping_cameras() {
    const QUERY: &str = "query-token-0123456789";
    let server = Server::start(RawConfig { query_token: Some(QUERY.into()), ..RawConfig::default() });
    let client = http_client();
    assert_eq!(register(&client, &server, DEMO_SCENE, demo_model()).status().as_u16(), 201);
    let status = || -> Value {
        let response = client.get(server.url("/v1/status")).bearer_auth(QUERY).send().expect("GET");
        assert_eq!(response.status().as_u16(), 200);
        response.json().expect("JSON")
    };
    let (code, body) = problem(client.get(server.url("/v1/status")).send().expect("GET"));
    assert_eq!(
        (code, body["code"].as_str()),
        (401, Some("unauthorized")),
        "the data follows the query token"
    );
    let post = |form: multipart::Form| {
        client
            .post(server.url(&format!("/v1/scenes/{DEMO_SCENE}/localize")))
            .bearer_auth(QUERY)
            .multipart(form)
            .send()
            .expect("POST")
    };
    let mut answers = Vec::new();
    for index in [60, 260, 460, 660] {
        let response = post(kinect_form(frame(index).0));
        assert_eq!(response.status().as_u16(), 200);
        answers.push(response.json::<Value>().expect("JSON"));
    }
    assert_eq!(post(form_with(b"not an image".to_vec(), &KINECT)).status().as_u16(), 400);

    let report = status();
    let scene = &report["scenes"][0];
    assert_eq!((scene["id"].as_str(), scene["mode"].as_str()), (Some(DEMO_SCENE), Some("dense")));
    assert_eq!((scene["input_width"].as_u64(), scene["input_height"].as_u64()), (Some(160), Some(120)));
    assert_eq!(scene["accuracy"]["median_translation_cm"].as_f64().map(|t| (t * 10.0).round()), Some(177.0));
    let localized = answers.iter().filter(|a| a["localized"] == true).count() as u64;
    assert!(localized >= 3, "the demo localizes most held-out frames");
    assert_eq!(scene["localized"].as_u64(), Some(localized));
    assert_eq!(scene["not_localized"].as_u64(), Some(4 - localized));
    assert_eq!(scene["errors"].as_u64(), Some(1), "the bad image");
    // The plan is seen along the mapping cameras' up (-y in 7-Scenes) and holds their 200 positions.
    let plan = &scene["plan"];
    assert_eq!(plan["source"], "mapping_cameras");
    assert!(json_f64s(&plan["up"], "up")[1] < -0.99, "{plan}");
    let mapping = scene["mapping_cameras_uv"].as_array().expect("positions");
    assert_eq!(mapping.len(), 200);
    let recent = scene["recent"].as_array().expect("ring");
    assert_eq!(recent.len(), 4, "answers, not errors, are kept");
    for (kept, answer) in recent.iter().zip(&answers) {
        assert_eq!(kept["localized"], answer["localized"]);
        assert_eq!(kept["confidence"], answer["confidence"]);
        if answer["localized"] == true {
            let centre = json_f64s(&answer["camera_center"], "centre");
            assert_eq!(json_f64s(&kept["camera_center"], "kept centre"), centre);
            let uv = json_f64s(&kept["plan_uv"], "plan_uv");
            let expected = plan_uv(plan, &centre);
            assert!((uv[0] - expected[0]).abs() < 1e-9 && (uv[1] - expected[1]).abs() < 1e-9);
            // A held-out frame lies among the mapping cameras (within a metre of one, seen from above).
            let nearest = mapping
                .iter()
                .map(|p| {
                    let p = json_f64s(p, "uv");
                    (p[0] - uv[0]).hypot(p[1] - uv[1])
                })
                .fold(f64::INFINITY, f64::min);
            assert!(nearest < 1.0, "{nearest} m from the nearest mapping camera");
        } else {
            assert!(kept["plan_uv"].is_null());
        }
    }
    let summary = &scene["recent_summary"];
    assert_eq!(summary["answers"].as_u64(), Some(4));
    assert_eq!(summary["localized_ratio"].as_f64(), Some(localized as f64 / 4.0));
    let latency = &summary["latency_ms"];
    let (p50, p95, p99) = (latency["p50"].as_f64(), latency["p95"].as_f64(), latency["p99"].as_f64());
    assert!(p50 > Some(0.0) && p50 <= p95 && p95 <= p99, "{latency}");
    assert_eq!(report["recent_capacity"].as_u64(), Some(100));

    // A replaced scene starts afresh (its positions were in the old map); a deleted one is gone.
    assert_eq!(register(&client, &server, DEMO_SCENE, demo_model()).status().as_u16(), 200);
    let scene = &status()["scenes"][0];
    assert_eq!((scene["localized"].as_u64(), scene["recent"].as_array().map(Vec::len)), (Some(0), Some(0)));
    let response =
        client.delete(server.url(&format!("/v1/scenes/{DEMO_SCENE}"))).bearer_auth(ADMIN_TOKEN).send();
    assert_eq!(response.expect("DELETE").status().as_u16(), 204);
    assert_eq!(status()["scenes"].as_array().map(Vec::len), Some(0));
}

#[test]
fn with_recent_answers_off_no_position_is_kept() {
    let server = Server::start(RawConfig { recent_answers: Some(0), ..RawConfig::default() });
    let client = http_client();
    assert_eq!(register(&client, &server, DEMO_SCENE, demo_model()).status().as_u16(), 201);
    let answer: Value = localize(&client, &server, DEMO_SCENE, frame(460).0).json().expect("JSON");
    assert_eq!(answer["localized"], true);
    let report: Value = client.get(server.url("/v1/status")).send().expect("GET").json().expect("JSON");
    let scene = &report["scenes"][0];
    assert_eq!(report["recent_capacity"].as_u64(), Some(0));
    assert_eq!((scene["localized"].as_u64(), scene["recent"].as_array().map(Vec::len)), (Some(1), Some(0)));
    assert!(scene["recent_summary"]["latency_ms"].is_null());
}

#[test]
fn the_status_page_comes_from_the_binary_and_refers_to_nothing_outside_the_server() {
    let server = Server::start(RawConfig {
        query_token: Some("query-token-0123456789".into()),
        ..RawConfig::default()
    });
    let client = http_client();
    let fetch = |path: &str| {
        let response = client.get(server.url(path)).send().expect("GET");
        let status = response.status().as_u16();
        let header = |name: &str| {
            response.headers().get(name).and_then(|v| v.to_str().ok()).unwrap_or_default().to_owned()
        };
        let (content_type, policy) = (header("content-type"), header("content-security-policy"));
        (status, content_type, policy, response.text().expect("text"))
    };
    // The page holds no data, so it is served without the query token; its data is not (test above).
    let (status, content_type, policy, html) = fetch("/");
    assert_eq!((status, content_type.as_str()), (200, "text/html; charset=utf-8"));
    assert!(policy.contains("default-src 'none'") && policy.contains("connect-src 'self'"), "{policy}");
    assert!(html.contains("src=\"/ui/app.js\"") && html.contains("href=\"/ui/app.css\""));
    let (js_status, js_type, _, js) = fetch("/ui/app.js");
    let (css_status, css_type, _, css) = fetch("/ui/app.css");
    assert_eq!((js_status, js_type.as_str()), (200, "text/javascript; charset=utf-8"));
    assert_eq!((css_status, css_type.as_str()), (200, "text/css; charset=utf-8"));
    // Offline: no address outside this server in any asset (the SVG namespace is a name, not a fetch).
    for (name, text) in [("index.html", &html), ("app.js", &js), ("app.css", &css)] {
        let outside = text.replace("http://www.w3.org/2000/svg", "");
        assert!(
            !outside.contains("http://") && !outside.contains("https://") && !outside.contains("//cdn"),
            "{name}"
        );
    }
    let (status, _, _, body) = fetch("/ui/other.js");
    assert_eq!(status, 404, "{body}");
}
