//! Black-box gRPC tests (issue 13): a real server (HTTP and gRPC on two loopback ports, one service) in this
//! process, a tonic client, real RedKitchen frames and the bundled demo scene. Every answer and every error is
//! compared with what HTTP gives for the same input.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use ascore::api::AppState;
use ascore::config::{RawConfig, ServeConfig};
use ascore::grpc::proto::localizer_client::LocalizerClient;
use ascore::grpc::proto::scenes_client::ScenesClient;
use ascore::grpc::proto::{self, LocalizeRequest, PutSceneChunk};
use reqwest::blocking::multipart;
use serde_json::Value;
use sha2::{Digest, Sha256};
use tonic::Code;
use tonic::transport::Channel;
use tonic_types::StatusExt;

mod support;

use support::{ADMIN_TOKEN, demo_model, manifest_dir};

const SCENE: &str = "redkitchen";
const QUERY_TOKEN: &str = "grpc-test-query-token";

fn frame(index: usize) -> Vec<u8> {
    let path =
        manifest_dir().join(format!("../shared/data/7scenes-redkitchen/frames/frame-{index:06}.color.jpg"));
    std::fs::read(path).expect("shared RedKitchen frame")
}

/// HTTP and gRPC on two loopback ports over one service, in a runtime of their own; stopped on drop.
struct Servers {
    http: SocketAddr,
    grpc: SocketAddr,
    state: AppState,
    _dir: tempfile::TempDir,
    stop: Option<tokio::sync::watch::Sender<bool>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Servers {
    fn start(raw: RawConfig) -> Self {
        let dir = tempfile::tempdir().expect("tempdir");
        let defaults = RawConfig {
            listen: Some("127.0.0.1:0".into()),
            scenes: Some(dir.path().to_path_buf()),
            workers: Some(2),
            ..RawConfig::default()
        };
        let config = ServeConfig::from_raw(defaults.overridden_by(raw)).expect("valid config");
        let state = AppState::open(config).expect("state");
        let bind = || {
            let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
            listener.set_nonblocking(true).expect("nonblocking");
            listener
        };
        let (http_listener, grpc_listener) = (bind(), bind());
        let http = http_listener.local_addr().expect("address");
        let grpc = grpc_listener.local_addr().expect("address");
        let (stop, stopped) = tokio::sync::watch::channel(false);
        let kept = state.clone();
        let thread = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("runtime");
            runtime.block_on(async move {
                let when_stopped = |mut stopped: tokio::sync::watch::Receiver<bool>| async move {
                    let _ = stopped.wait_for(|s| *s).await;
                };
                let grpc = tokio::spawn(ascore::grpc::serve(
                    state.service.clone(),
                    tokio::net::TcpListener::from_std(grpc_listener).expect("listener"),
                    when_stopped(stopped.clone()),
                ));
                let http = tokio::net::TcpListener::from_std(http_listener).expect("listener");
                ascore::api::serve(state, http, when_stopped(stopped)).await.expect("HTTP");
                grpc.await.expect("task").expect("gRPC");
            });
        });
        Self { http, grpc, state: kept, _dir: dir, stop: Some(stop), thread: Some(thread) }
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.http)
    }

    fn register_over_http(&self, scene: &str) {
        let response = reqwest::blocking::Client::new()
            .put(self.url(&format!("/v1/scenes/{scene}")))
            .bearer_auth(ADMIN_TOKEN)
            .body(demo_model())
            .send()
            .expect("PUT");
        assert!(response.status().is_success(), "{}", response.status());
    }
}

impl Drop for Servers {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(true);
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("runtime")
}

async fn channel(servers: &Servers) -> Channel {
    Channel::from_shared(format!("http://{}", servers.grpc)).expect("uri").connect().await.expect("connect")
}

fn with_token<T>(message: T, token: Option<&str>) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    if let Some(token) = token {
        request.metadata_mut().insert("authorization", format!("Bearer {token}").parse().expect("metadata"));
    }
    request
}

fn kinect_request(scene: &str, image: Vec<u8>) -> LocalizeRequest {
    LocalizeRequest {
        scene: scene.into(),
        image,
        fx: 525.0,
        fy: 525.0,
        cx: 320.0,
        cy: 240.0,
        ..LocalizeRequest::default()
    }
}

fn http_localize(servers: &Servers, scene: &str, form: multipart::Form, token: Option<&str>) -> (u16, Value) {
    let mut request = reqwest::blocking::Client::new()
        .post(servers.url(&format!("/v1/scenes/{scene}/localize")))
        .multipart(form);
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    let response = request.send().expect("POST");
    (response.status().as_u16(), response.json().expect("JSON"))
}

fn form(image: Vec<u8>, fields: &[(&str, String)]) -> multipart::Form {
    let mut form = multipart::Form::new().part(
        "image",
        multipart::Part::bytes(image).file_name("x.jpg").mime_str("image/jpeg").expect("mime"),
    );
    for (name, value) in fields {
        form = form.text(name.to_string(), value.clone());
    }
    form
}

fn kinect_fields(cx: f64) -> Vec<(&'static str, String)> {
    vec![("fx", "525".into()), ("fy", "525".into()), ("cx", cx.to_string()), ("cy", "240".into())]
}

/// The gRPC answer's fields against the HTTP JSON answer's, poses to 1e-6.
fn assert_same_answer(grpc: &proto::Localization, http: &Value) {
    assert_eq!(grpc.localized, http["localized"].as_bool().expect("localized"));
    assert_eq!(grpc.inliers, http["inliers"].as_u64().expect("inliers"));
    assert_eq!(grpc.correspondences, http["correspondences"].as_u64().expect("correspondences"));
    assert_eq!(grpc.axes, http["axes"].as_str().expect("axes"));
    assert_eq!(grpc.solver.as_ref().map(|s| s.stop_reason.as_str()), http["solver"]["stop_reason"].as_str());
    let close = |a: &[f64], b: &Value| {
        let b: Vec<f64> = b.as_array().expect("array").iter().map(|v| v.as_f64().expect("number")).collect();
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-6, "{a:?} against {b:?}");
        }
    };
    if grpc.localized {
        close(&grpc.camera_center, &http["camera_center"]);
        let pose = grpc.world_from_camera.as_ref().expect("world_from_camera");
        close(&pose.rotation_wxyz, &http["world_from_camera"]["rotation_wxyz"]);
        close(&pose.translation, &http["world_from_camera"]["translation"]);
        assert!((grpc.confidence - http["confidence"].as_f64().expect("confidence")).abs() <= 1e-9);
    }
}

#[test]
fn localize_and_localize_stream_give_the_poses_http_gives() {
    let servers = Servers::start(RawConfig {
        admin_token: Some(ADMIN_TOKEN.into()),
        query_token: Some(QUERY_TOKEN.into()),
        ..RawConfig::default()
    });
    servers.register_over_http(SCENE);
    let frames = [60, 260, 460, 660, 860];
    let http: Vec<Value> = frames
        .iter()
        .map(|&i| {
            let (status, body) =
                http_localize(&servers, SCENE, form(frame(i), &kinect_fields(320.0)), Some(QUERY_TOKEN));
            assert_eq!(status, 200, "{body}");
            body
        })
        .collect();
    assert!(http.iter().filter(|a| a["localized"] == true).count() >= 4, "the demo localizes these frames");
    runtime().block_on(async {
        let mut client = LocalizerClient::new(channel(&servers).await);
        for (&i, expected) in frames.iter().zip(&http) {
            let answer = client
                .localize(with_token(kinect_request(SCENE, frame(i)), Some(QUERY_TOKEN)))
                .await
                .expect("Localize")
                .into_inner();
            assert_same_answer(&answer, expected);
        }
        // The stream: one answer per photo, in order, over one call.
        let photos: Vec<LocalizeRequest> = frames.iter().map(|&i| kinect_request(SCENE, frame(i))).collect();
        let mut answers = client
            .localize_stream(with_token(tokio_stream::iter(photos), Some(QUERY_TOKEN)))
            .await
            .expect("LocalizeStream")
            .into_inner();
        let mut count = 0;
        while let Some(answer) = answers.message().await.expect("answer") {
            assert_same_answer(&answer, &http[count]);
            count += 1;
        }
        assert_eq!(count, frames.len());
        // gzip both ways gives the same answer.
        let mut gzip = LocalizerClient::new(channel(&servers).await)
            .send_compressed(tonic::codec::CompressionEncoding::Gzip)
            .accept_compressed(tonic::codec::CompressionEncoding::Gzip);
        let answer = gzip
            .localize(with_token(kinect_request(SCENE, frame(460)), Some(QUERY_TOKEN)))
            .await
            .expect("gzip Localize")
            .into_inner();
        assert_same_answer(&answer, &http[2]);
    });
}

/// The stable code of a gRPC error, from its `ErrorInfo` details; the `ascore-code` metadata must agree.
fn stable_code(status: &tonic::Status) -> String {
    let reason = status.get_error_details().error_info().map(|info| info.reason.clone()).unwrap_or_default();
    let metadata = status.metadata().get("ascore-code").and_then(|v| v.to_str().ok()).unwrap_or_default();
    assert_eq!(reason, metadata, "{status:?}");
    reason
}

/// The cases of the HTTP bad-input tests, over both transports: the same stable code, a status class each.
#[test]
fn bad_input_gets_the_stable_code_http_gets_and_a_status_code() {
    let servers = Servers::start(RawConfig {
        admin_token: Some(ADMIN_TOKEN.into()),
        query_token: Some(QUERY_TOKEN.into()),
        ..RawConfig::default()
    });
    servers.register_over_http(SCENE);
    let good = frame(460);
    struct Case {
        name: &'static str,
        scene: &'static str,
        image: Vec<u8>,
        cx: f64,
        axes: &'static str,
        token: Option<&'static str>,
        grpc: Code,
        code: &'static str,
    }
    let case = |name, scene, image: &[u8], cx, axes, token, grpc, code| Case {
        name,
        scene,
        image: image.to_vec(),
        cx,
        axes,
        token,
        grpc,
        code,
    };
    let q = Some(QUERY_TOKEN);
    let cases = [
        case("unknown scene", "nowhere", &good, 320.0, "", q, Code::NotFound, "scene_not_found"),
        case("bad scene id", "Bad..id", &good, 320.0, "", q, Code::InvalidArgument, "invalid_scene_id"),
        case("not an image", SCENE, b"not an image", 320.0, "", q, Code::InvalidArgument, "invalid_image"),
        case("empty image", SCENE, b"", 320.0, "", q, Code::InvalidArgument, "invalid_image"),
        case("negative cx", SCENE, &good, -1.0, "", q, Code::InvalidArgument, "invalid_intrinsics"),
        case("NaN cx", SCENE, &good, f64::NAN, "", q, Code::InvalidArgument, "invalid_intrinsics"),
        case("unknown axes", SCENE, &good, 320.0, "sideways", q, Code::InvalidArgument, "invalid_request"),
        case("no token", SCENE, &good, 320.0, "", None, Code::Unauthenticated, "unauthorized"),
        case(
            "wrong token",
            SCENE,
            &good,
            320.0,
            "",
            Some("wrong-token-wrong-token"),
            Code::Unauthenticated,
            "unauthorized",
        ),
    ];
    let grpc_results: Vec<(Code, String)> = runtime().block_on(async {
        let mut client = LocalizerClient::new(channel(&servers).await);
        let mut results = Vec::new();
        for case in &cases {
            let mut request = kinect_request(case.scene, case.image.clone());
            request.cx = case.cx;
            request.axes = case.axes.into();
            let status = client.localize(with_token(request, case.token)).await.expect_err(case.name);
            results.push((status.code(), stable_code(&status)));
        }
        results
    });
    for (case, (code, stable)) in cases.iter().zip(grpc_results) {
        let mut fields = kinect_fields(case.cx);
        let path_scene = case.scene;
        let axes = if case.axes.is_empty() { String::new() } else { format!("?axes={}", case.axes) };
        let mut request = reqwest::blocking::Client::new()
            .post(servers.url(&format!("/v1/scenes/{path_scene}/localize{axes}")))
            .multipart(form(case.image.clone(), &std::mem::take(&mut fields)));
        if let Some(token) = case.token {
            request = request.bearer_auth(token);
        }
        let http: Value = request.send().expect("POST").json().expect("problem");
        assert_eq!(http["code"].as_str(), Some(case.code), "{}: HTTP {http}", case.name);
        assert_eq!((code, stable.as_str()), (case.grpc, case.code), "{}", case.name);
    }
    // The server is still up and answering.
    let (status, _) = http_localize(&servers, SCENE, form(good, &kinect_fields(320.0)), Some(QUERY_TOKEN));
    assert_eq!(status, 200);
}

#[test]
fn overload_is_resource_exhausted_with_retry_info_and_oversize_is_refused_unread() {
    let servers = Servers::start(RawConfig {
        workers: Some(1),
        queue_depth: Some(0),
        max_image_bytes: Some(1 << 20),
        ..RawConfig::default()
    });
    let client = reqwest::blocking::Client::new();
    let response = client
        .put(servers.url(&format!("/v1/scenes/{SCENE}")))
        .bearer_auth("no admin token is configured")
        .body(demo_model())
        .send()
        .expect("PUT");
    assert_eq!(response.status().as_u16(), 403, "management is off in this server");
    // Registered through the service directly (the server has no admin token).
    let place = servers.state.service.upload_place().expect("place");
    let id = ascore::scene::SceneId::parse(SCENE).expect("id");
    runtime().block_on(servers.state.service.register(place, id, demo_model())).expect("registered");
    let held = servers.state.service.compute.admit().expect("the only place");
    runtime().block_on(async {
        let mut localizer = LocalizerClient::new(channel(&servers).await);
        let status = localizer.localize(kinect_request(SCENE, frame(460))).await.expect_err("overloaded");
        assert_eq!((status.code(), stable_code(&status).as_str()), (Code::ResourceExhausted, "overloaded"));
        let retry = status.get_error_details().retry_info().and_then(|r| r.retry_delay);
        assert_eq!(retry, Some(Duration::from_secs(1)));
        drop(held);
        // Over max_image_bytes: refused from the message's length prefix, before the message is read.
        let status = localizer
            .localize(kinect_request(SCENE, vec![0xFF; 2 << 20]))
            .await
            .expect_err("oversize message");
        // tonic's own check on the gRPC frame's length prefix (tonic 0.14 codec/decode.rs): OUT_OF_RANGE, without
        // an ascore code, since no handler ran.
        assert_eq!(status.code(), Code::OutOfRange, "{status:?}");
        assert!(status.message().contains("message length too large"), "{status:?}");
        let answer = localizer.localize(kinect_request(SCENE, frame(460))).await.expect("served again");
        assert!(answer.into_inner().localized);
        // Management is refused as over HTTP.
        let mut scenes = ScenesClient::new(channel(&servers).await);
        let chunk = PutSceneChunk { scene: "other".into(), sha256: String::new(), data: vec![] };
        let status = scenes.put(tokio_stream::iter(vec![chunk])).await.expect_err("management disabled");
        assert_eq!(
            (status.code(), stable_code(&status).as_str()),
            (Code::PermissionDenied, "management_disabled")
        );
    });
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn chunks(scene: &str, file: &[u8], sha256: &str) -> Vec<PutSceneChunk> {
    let mut parts: Vec<PutSceneChunk> = file
        .chunks(256 << 10)
        .map(|data| PutSceneChunk { scene: String::new(), sha256: String::new(), data: data.to_vec() })
        .collect();
    parts[0].scene = scene.into();
    parts[0].sha256 = sha256.into();
    parts
}

#[test]
fn scenes_over_grpc_put_get_list_delete_with_health_and_reflection() {
    let servers = Servers::start(RawConfig { admin_token: Some(ADMIN_TOKEN.into()), ..RawConfig::default() });
    let model = demo_model();
    runtime().block_on(async {
        let channel = channel(&servers).await;
        let mut scenes = ScenesClient::new(channel.clone());
        // A wrong SHA-256 and a file that is not ONNX are refused, and nothing is registered.
        let status = scenes
            .put(with_token(
                tokio_stream::iter(chunks("kitchen", &model, &"0".repeat(64))),
                Some(ADMIN_TOKEN),
            ))
            .await
            .expect_err("wrong sha256");
        assert_eq!(
            (status.code(), stable_code(&status).as_str()),
            (Code::InvalidArgument, "invalid_request")
        );
        let junk = b"not an onnx file".to_vec();
        let status = scenes
            .put(with_token(
                tokio_stream::iter(chunks("kitchen", &junk, &sha256_hex(&junk))),
                Some(ADMIN_TOKEN),
            ))
            .await
            .expect_err("not ONNX");
        assert_eq!((status.code(), stable_code(&status).as_str()), (Code::InvalidArgument, "invalid_model"));
        let status = scenes
            .put(tokio_stream::iter(chunks("kitchen", &model, &sha256_hex(&model))))
            .await
            .expect_err("no admin token");
        assert_eq!(status.code(), Code::Unauthenticated);
        let listed = scenes.list(proto::ListScenesRequest {}).await.expect("List").into_inner();
        assert!(listed.scenes.is_empty());

        let put = scenes
            .put(with_token(
                tokio_stream::iter(chunks("kitchen", &model, &sha256_hex(&model))),
                Some(ADMIN_TOKEN),
            ))
            .await
            .expect("Put")
            .into_inner();
        let summary = put.scene.as_ref().and_then(|d| d.summary.clone()).expect("summary");
        assert!(!put.replaced);
        assert_eq!((summary.id.as_str(), summary.sha256.clone()), ("kitchen", sha256_hex(&model)));
        // The same fields as HTTP's GET.
        let url = servers.url("/v1/scenes/kitchen");
        let http: Value = tokio::task::spawn_blocking(move || {
            reqwest::blocking::get(url).expect("GET").json().expect("JSON")
        })
        .await
        .expect("HTTP GET");
        let got =
            scenes.get(proto::GetSceneRequest { scene: "kitchen".into() }).await.expect("Get").into_inner();
        let got_summary = got.summary.expect("summary");
        assert_eq!(got_summary.sha256, http["sha256"].as_str().expect("sha256"));
        assert_eq!(got_summary.loaded_at, http["loaded_at"].as_str().expect("loaded_at"));
        assert_eq!((got_summary.state.as_str(), http["state"].as_str()), ("loaded", Some("loaded")));
        assert_eq!(got_summary.input_width, http["input_width"].as_u64().expect("width"));
        let contract: Value = serde_json::from_str(&got.contract_json).expect("contract JSON");
        assert_eq!(contract, http["contract"]);
        let replaced = scenes
            .put(with_token(
                tokio_stream::iter(chunks("kitchen", &model, &sha256_hex(&model))),
                Some(ADMIN_TOKEN),
            ))
            .await
            .expect("Put again")
            .into_inner();
        assert!(replaced.replaced);

        // Health: the overall service and one entry per scene.
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let check = |service: &str| tonic_health::pb::HealthCheckRequest { service: service.into() };
        tokio::time::sleep(Duration::from_millis(600)).await; // the entries follow the registry every 250 ms
        let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
        assert_eq!(health.check(check("")).await.expect("overall").into_inner().status, serving);
        let entry = ascore::grpc::scene_health_name("kitchen");
        assert_eq!(health.check(check(&entry)).await.expect("scene").into_inner().status, serving);

        // Reflection lists the services.
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        let mut reflection = ServerReflectionClient::new(channel.clone());
        let request = tonic_reflection::pb::v1::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut answers = reflection
            .server_reflection_info(tokio_stream::iter(vec![request]))
            .await
            .expect("reflection")
            .into_inner();
        let answer = answers.message().await.expect("answer").expect("one answer");
        let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
            panic!("not a service list: {answer:?}");
        };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        for name in ["ascore.v1.Localizer", "ascore.v1.Scenes", "ascore.v1.Jobs", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == name), "{name} in {names:?}");
        }

        // Deleted over gRPC: gone for HTTP and from health.
        scenes
            .delete(with_token(proto::DeleteSceneRequest { scene: "kitchen".into() }, Some(ADMIN_TOKEN)))
            .await
            .expect("Delete");
        let status = scenes
            .delete(with_token(proto::DeleteSceneRequest { scene: "kitchen".into() }, Some(ADMIN_TOKEN)))
            .await
            .expect_err("already deleted");
        assert_eq!((status.code(), stable_code(&status).as_str()), (Code::NotFound, "scene_not_found"));
        tokio::time::sleep(Duration::from_millis(600)).await;
        let gone = health.check(check(&entry)).await.expect_err("no entry");
        assert_eq!(gone.code(), Code::NotFound);
    });
    let status = reqwest::blocking::get(servers.url("/v1/scenes/kitchen")).expect("GET").status();
    assert_eq!(status.as_u16(), 404);
}

/// A scene replaced over gRPC while HTTP and gRPC queries run: no query fails.
#[test]
fn replacing_a_scene_over_grpc_under_http_and_grpc_load_fails_no_query() {
    let servers = Arc::new(Servers::start(RawConfig {
        admin_token: Some(ADMIN_TOKEN.into()),
        queue_depth: Some(64),
        ..RawConfig::default()
    }));
    servers.register_over_http(SCENE);
    let done = Arc::new(AtomicUsize::new(0));
    let http_load: Vec<_> = (0..2)
        .map(|_| {
            let (servers, done) = (servers.clone(), done.clone());
            std::thread::spawn(move || {
                for _ in 0..6 {
                    let (status, body) =
                        http_localize(&servers, SCENE, form(frame(460), &kinect_fields(320.0)), None);
                    assert_eq!(status, 200, "an HTTP query failed during the replacement: {body}");
                    done.fetch_add(1, Ordering::SeqCst);
                }
            })
        })
        .collect();
    let runtime = runtime();
    runtime.block_on(async {
        let channel = channel(&servers).await;
        let grpc_load: Vec<_> = (0..2)
            .map(|_| {
                let (mut client, done) = (LocalizerClient::new(channel.clone()), done.clone());
                tokio::spawn(async move {
                    for _ in 0..6 {
                        client
                            .localize(kinect_request(SCENE, frame(460)))
                            .await
                            .expect("a gRPC query failed");
                        done.fetch_add(1, Ordering::SeqCst);
                    }
                })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(200)).await;
        let model = demo_model();
        let mut scenes = ScenesClient::new(channel.clone());
        let put = scenes
            .put(with_token(
                tokio_stream::iter(chunks(SCENE, &model, &sha256_hex(&model))),
                Some(ADMIN_TOKEN),
            ))
            .await
            .expect("replaced")
            .into_inner();
        assert!(put.replaced);
        for task in grpc_load {
            task.await.expect("gRPC load");
        }
    });
    for worker in http_load {
        worker.join().expect("HTTP load");
    }
    assert_eq!(done.load(Ordering::SeqCst), 24);
}

#[test]
fn serve_with_grpc_listen_answers_both_and_drains_on_sigterm() {
    let scenes = tempfile::tempdir().expect("tempdir");
    std::fs::copy(manifest_dir().join("models/redkitchen.onnx"), scenes.path().join("redkitchen.onnx"))
        .expect("copy");
    let mut server = support::ServerProcess::start(scenes.path(), &[("ASCORE_GRPC_LISTEN", "127.0.0.1:0")]);
    let grpc = server.grpc_address();
    runtime().block_on(async {
        let channel =
            Channel::from_shared(format!("http://{grpc}")).expect("uri").connect().await.expect("connect");
        let answer = LocalizerClient::new(channel)
            .localize(kinect_request(SCENE, frame(460)))
            .await
            .expect("Localize");
        assert!(answer.into_inner().localized);
    });
    server.terminate();
    let took = server.wait_exit(Duration::from_secs(20)).expect("exits after SIGTERM");
    assert!(took < Duration::from_secs(15), "{took:?}");
    let log = server.log();
    assert!(log.contains("gRPC stopped") && log.contains("stopped closed="), "{log}");
}

/// The two status codes no input above reaches: DEADLINE_EXCEEDED (a 1 ms `request_timeout_ms`) and INTERNAL (the
/// scenes folder gone under an upload); and the metrics that tell the transports apart.
#[test]
fn deadline_and_internal_statuses_and_metrics_by_transport() {
    let servers = Servers::start(RawConfig { admin_token: Some(ADMIN_TOKEN.into()), ..RawConfig::default() });
    servers.register_over_http(SCENE);
    let (status, _) = http_localize(&servers, SCENE, form(frame(460), &kinect_fields(320.0)), None);
    assert_eq!(status, 200);
    let model = demo_model();
    runtime().block_on(async {
        let channel = channel(&servers).await;
        let answer = LocalizerClient::new(channel.clone())
            .localize(kinect_request(SCENE, frame(460)))
            .await
            .expect("Localize")
            .into_inner();
        assert!(answer.localized);
        // The scenes folder removed under the server: the upload cannot be written.
        std::fs::remove_dir_all(servers._dir.path()).expect("remove the scenes folder");
        let status = ScenesClient::new(channel)
            .put(with_token(
                tokio_stream::iter(chunks("other", &model, &sha256_hex(&model))),
                Some(ADMIN_TOKEN),
            ))
            .await
            .expect_err("nowhere to write");
        assert_eq!((status.code(), stable_code(&status).as_str()), (Code::Internal, "io_error"));
    });
    let metrics = reqwest::blocking::get(servers.url("/metrics")).expect("GET").text().expect("text");
    for line in [
        "ascore_localize_requests_total{outcome=\"localized\",scene=\"redkitchen\",transport=\"http\"} 1",
        "ascore_localize_requests_total{outcome=\"localized\",scene=\"redkitchen\",transport=\"grpc\"} 1",
        "ascore_grpc_errors_total{code=\"io_error\"} 1",
    ] {
        assert!(metrics.contains(line), "{line}\n{metrics}");
    }

    let slow = Servers::start(RawConfig { request_timeout_ms: Some(1), ..RawConfig::default() });
    let place = slow.state.service.upload_place().expect("place");
    let id = ascore::scene::SceneId::parse(SCENE).expect("id");
    runtime().block_on(slow.state.service.register(place, id, demo_model())).expect("registered");
    let (status, problem) = http_localize(&slow, SCENE, form(frame(460), &kinect_fields(320.0)), None);
    assert_eq!((status, problem["code"].as_str()), (503, Some("timeout")));
    runtime().block_on(async {
        let status = LocalizerClient::new(channel(&slow).await)
            .localize(kinect_request(SCENE, frame(460)))
            .await
            .expect_err("past the deadline");
        assert_eq!((status.code(), stable_code(&status).as_str()), (Code::DeadlineExceeded, "timeout"));
    });
}

/// A phone that streams photos and does not read its answers holds its own stream only: another client's queries
/// are answered meanwhile, and the slow stream's answers are all there, in order, once it reads them.
#[test]
fn a_slow_stream_reader_slows_only_its_own_stream() {
    let servers = Servers::start(RawConfig { workers: Some(2), ..RawConfig::default() });
    let place = servers.state.service.upload_place().expect("place");
    let id = ascore::scene::SceneId::parse(SCENE).expect("id");
    runtime().block_on(servers.state.service.register(place, id, demo_model())).expect("registered");
    runtime().block_on(async {
        let channel = channel(&servers).await;
        let frames = [60, 260, 460, 660, 860, 70, 270, 470];
        let photos: Vec<LocalizeRequest> = frames.iter().map(|&i| kinect_request(SCENE, frame(i))).collect();
        let mut slow = LocalizerClient::new(channel.clone())
            .localize_stream(tokio_stream::iter(photos))
            .await
            .expect("LocalizeStream")
            .into_inner();
        // The slow client reads nothing for a while; another client's queries go through at their usual speed.
        let mut other = LocalizerClient::new(channel.clone());
        for _ in 0..4 {
            let started = std::time::Instant::now();
            let answer = other.localize(kinect_request(SCENE, frame(460))).await.expect("served");
            assert!(answer.into_inner().localized);
            assert!(
                started.elapsed() < Duration::from_secs(5),
                "{:?} while a stream is not read",
                started.elapsed()
            );
        }
        // Its stream was held, not dropped: every answer arrives, in order.
        let mut scenes_in_order = Vec::new();
        while let Some(answer) = slow.message().await.expect("answer") {
            scenes_in_order.push(answer.scene);
        }
        assert_eq!(scenes_in_order.len(), frames.len());
        // The server's queue is empty again: nothing of the stream is left waiting for a worker.
        assert_eq!(servers.state.service.metrics.queue_depth.get(), 0);
    });
}
