//! The reliability suite (issue 18): the `ascore` binary on loopback against hostile and unlucky clients, one
//! test per class of defect, named after it, each bounded in count and time; memory is read from /proc.
//!
//! Each test prints its measurements as `RELIABILITY name = value` lines (`cargo test --release --test
//! reliability -- --nocapture --test-threads 1` collects them; RELIABILITY.md holds a run). Slow clients come
//! from their own loopback addresses (127.0.0.10 and up), so that the per-client bound is not what saves the
//! other queries.

mod support;

use std::io::{Read, Write};
use std::net::{IpAddr, SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use reqwest::blocking::{Client, multipart};
use serde_json::Value;
use support::{ServerProcess, demo_model, frame_jpeg, kinect_form, manifest_dir};

const SCENE: &str = "redkitchen";

/// A scenes folder holding the dense demo.
fn scenes_with_demo() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join(format!("{SCENE}.onnx")), demo_model()).expect("scene file");
    dir
}

fn client() -> Client {
    Client::builder().timeout(Duration::from_secs(60)).build().expect("client")
}

fn report(name: &str, value: impl std::fmt::Display) {
    eprintln!("RELIABILITY {name} = {value}");
}

/// POSTs `image` to the dense demo with the Kinect colour intrinsics; (status, JSON body).
fn localize(client: &Client, server: &ServerProcess, image: Vec<u8>, mime: &str) -> (u16, Value) {
    localize_in(client, server, SCENE, image, mime)
}

fn localize_in(
    client: &Client,
    server: &ServerProcess,
    scene: &str,
    image: Vec<u8>,
    mime: &str,
) -> (u16, Value) {
    let form = multipart::Form::new()
        .part("image", multipart::Part::bytes(image).file_name("photo").mime_str(mime).expect("mime"))
        .text("fx", "525")
        .text("fy", "525")
        .text("cx", "320")
        .text("cy", "240");
    let response = client
        .post(server.url(&format!("/v1/scenes/{scene}/localize")))
        .multipart(form)
        .send()
        .expect("POST");
    let status = response.status().as_u16();
    (status, response.json().unwrap_or(Value::Null))
}

fn png(
    width: u32,
    height: u32,
    color: png::ColorType,
    data: &[u8],
    extra_chunk: Option<(&[u8; 4], &[u8])>,
) -> Vec<u8> {
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        encoder.set_color(color);
        encoder.set_compression(png::Compression::High);
        let mut writer = encoder.write_header().expect("header");
        if let Some((kind, payload)) = extra_chunk {
            writer.write_chunk(png::chunk::ChunkType(*kind), payload).expect("chunk");
        }
        writer.write_image_data(data).expect("data");
    }
    bytes
}

/// A zlib stream of `bytes` zero bytes.
fn zlib_zeros(bytes: usize) -> Vec<u8> {
    let mut zlib = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
    let zeros = vec![0u8; 1 << 20];
    for _ in 0..bytes.div_ceil(zeros.len()) {
        zlib.write_all(&zeros).expect("compress");
    }
    zlib.finish().expect("compress")
}

/// A connection from `local` (a loopback address of its own) that sends a localize request's head and then
/// one body byte per `interval`, until dropped. Returns the stream's reader half for the answer.
fn slow_client(
    server: SocketAddr,
    local: IpAddr,
    interval: Duration,
) -> (TcpStream, std::thread::JoinHandle<()>) {
    let socket = socket_from(local, server);
    let mut writer = socket.try_clone().expect("clone");
    let head = format!(
        "POST /v1/scenes/{SCENE}/localize HTTP/1.1\r\nhost: {server}\r\ncontent-type: multipart/form-data; \
         boundary=b\r\ncontent-length: 100000\r\n\r\n--b\r\n"
    );
    writer.write_all(head.as_bytes()).expect("head");
    let trickle = std::thread::spawn(move || {
        for _ in 0..600 {
            std::thread::sleep(interval);
            if writer.write_all(b"x").is_err() {
                return;
            }
        }
    });
    (socket, trickle)
}

/// A blocking TCP connection from a chosen loopback address (std cannot bind before connecting; tokio can).
fn socket_from(local: IpAddr, server: SocketAddr) -> TcpStream {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
    let stream = runtime.block_on(async {
        let socket = tokio::net::TcpSocket::new_v4().expect("socket");
        socket.bind(SocketAddr::new(local, 0)).expect("bind a loopback address");
        socket.connect(server).await.expect("connect")
    });
    let stream = stream.into_std().expect("std stream");
    stream.set_nonblocking(false).expect("blocking");
    stream
}

/// Reads what the server sends until it closes or `timeout` passes: (bytes, closed by the server).
fn read_until_closed(stream: &mut TcpStream, timeout: Duration) -> (String, bool) {
    stream.set_read_timeout(Some(timeout)).expect("timeout");
    let mut seen = Vec::new();
    let mut buffer = [0u8; 4096];
    loop {
        match stream.read(&mut buffer) {
            Ok(0) => return (String::from_utf8_lossy(&seen).into_owned(), true),
            Ok(n) => seen.extend_from_slice(&buffer[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => {
                return (String::from_utf8_lossy(&seen).into_owned(), true);
            }
            Err(_) => return (String::from_utf8_lossy(&seen).into_owned(), false),
        }
    }
}

fn median_ms(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Regression: a 39 kB PNG of 40 000 000 x 1 pixels (within the pixel cap) aborted the process in the resize; a
/// 468-byte 400 000 x 1 one cost about 740 MB. Both are refused from the header now, at no memory cost.
#[test]
fn png_of_40_megapixels_in_one_row_aborted_the_process() {
    let scenes = scenes_with_demo();
    let mut server = ServerProcess::start(scenes.path(), &[]);
    let client = client();
    for width in [40_000_000u32, 400_000] {
        let bytes = png(width, 1, png::ColorType::Grayscale, &vec![0u8; width as usize], None);
        let ((status, body), growth) =
            server.peak_growth_mib(|| localize(&client, &server, bytes.clone(), "image/png"));
        assert_eq!((status, body["code"].as_str()), (422, Some("unsupported_image_shape")), "{body}");
        assert!(server.alive(), "the server survived");
        report(&format!("peak_rss_growth_mib.png_{width}x1_{}B", bytes.len()), format!("{growth:.1}"));
        assert!(growth < 32.0, "peak RSS grew {growth:.1} MiB");
    }
}

/// Regression: an iCCP profile inflating to 500 MB was inflated before the decoder limits applied (500 MB of
/// RSS per request). The chunk is dropped before decoding and the image is served.
#[test]
fn iccp_decompression_bomb_cost_500_mb_per_request() {
    let scenes = scenes_with_demo();
    let server = ServerProcess::start(scenes.path(), &[]);
    let mut profile = b"bomb\0\0".to_vec(); // name, separator, compression method 0 (zlib)
    profile.extend(zlib_zeros(500 << 20));
    let bytes = png(640, 480, png::ColorType::Grayscale, &vec![128u8; 640 * 480], Some((b"iCCP", &profile)));
    let ((status, body), growth) =
        server.peak_growth_mib(|| localize(&client(), &server, bytes.clone(), "image/png"));
    assert_eq!(status, 200, "{body}");
    report(&format!("peak_rss_growth_mib.iccp_bomb_500MB_in_{}B", bytes.len()), format!("{growth:.1}"));
    assert!(growth < 64.0, "peak RSS grew {growth:.1} MiB");
}

/// Regression: a query took its admission place before its body was read and nothing timed the body out, so a
/// few clients trickling their bodies at 1 byte/s made every other query answer 503. Now 50 such clients hold
/// only body places (bounded in number and time) and a normal query is served at its usual speed; the slow
/// ones get 408 when `body_timeout` runs out.
#[test]
fn slow_bodies_locked_out_every_other_query() {
    let scenes = scenes_with_demo();
    let server = ServerProcess::start(
        scenes.path(),
        &[
            ("ASCORE_WORKERS", "1"),
            ("ASCORE_QUEUE_DEPTH", "2"),
            ("ASCORE_MAX_BODY_READS", "64"),
            ("ASCORE_BODY_TIMEOUT_MS", "6000"),
        ],
    );
    let client = client();
    let jpeg = frame_jpeg(60);
    let timed = |count: usize| {
        (0..count)
            .map(|_| {
                let started = Instant::now();
                let (status, body) = localize(&client, &server, jpeg.clone(), "image/jpeg");
                assert_eq!(status, 200, "{body}");
                started.elapsed().as_secs_f64() * 1e3
            })
            .collect::<Vec<_>>()
    };
    timed(2); // warm-up
    let alone = median_ms(timed(5));
    let slow: Vec<_> = (0..50u8)
        .map(|i| slow_client(server.address, IpAddr::from([127, 0, 0, 10 + i]), Duration::from_secs(1)))
        .collect();
    std::thread::sleep(Duration::from_millis(1500));
    let started = Instant::now();
    let beside = median_ms(timed(5));
    report("normal_query_ms.alone", format!("{alone:.1}"));
    report("normal_query_ms.beside_50_slow_clients", format!("{beside:.1}"));
    assert!(started.elapsed() < Duration::from_secs(4), "served while the slow clients were still sending");
    let mut timed_out = 0;
    for (mut stream, trickle) in slow {
        let (answer, _) = read_until_closed(&mut stream, Duration::from_secs(10));
        if answer.starts_with("HTTP/1.1 408") && answer.contains("body_timeout") {
            timed_out += 1;
        }
        drop(stream);
        let _ = trickle.join();
    }
    report("slow_clients_answered_408", timed_out);
    assert_eq!(timed_out, 50, "every slow body is cut off at body_timeout with a 408 problem");
}

/// Regression: with no hyper timer set, a connection trickling its headers (or sending nothing) was never
/// timed out. Now it is closed after `header_timeout`, also while idle between kept-alive requests.
#[test]
fn trickled_headers_were_never_timed_out() {
    let scenes = scenes_with_demo();
    let server = ServerProcess::start(scenes.path(), &[("ASCORE_HEADER_TIMEOUT_MS", "1500")]);
    let local = IpAddr::from([127, 0, 0, 2]);
    // Headers a byte every 300 ms.
    let mut trickled = socket_from(local, server.address);
    let mut writer = trickled.try_clone().expect("clone");
    let started = Instant::now();
    let trickle = std::thread::spawn(move || {
        for byte in b"GET /healthz HTTP/1.1\r\nhost: x\r\nx-slow: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa" {
            if writer.write_all(&[*byte]).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(300));
        }
    });
    let (_, closed) = read_until_closed(&mut trickled, Duration::from_secs(8));
    let trickled_s = started.elapsed().as_secs_f64();
    let _ = trickle.join();
    assert!(closed && trickled_s < 4.0, "closed: {closed} after {trickled_s:.1} s");
    // Nothing at all, and idle after one answered request on a kept-alive connection.
    let mut silent = socket_from(local, server.address);
    let started = Instant::now();
    let (_, closed) = read_until_closed(&mut silent, Duration::from_secs(8));
    let silent_s = started.elapsed().as_secs_f64();
    assert!(closed && silent_s < 4.0, "silent: closed {closed} after {silent_s:.1} s");
    let mut idle = socket_from(local, server.address);
    idle.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n").expect("request");
    let started = Instant::now();
    let (answer, closed) = read_until_closed(&mut idle, Duration::from_secs(8));
    let idle_s = started.elapsed().as_secs_f64();
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    assert!(closed && idle_s < 4.0, "kept-alive idle: closed {closed} after {idle_s:.1} s");
    report("header_timeout_1500ms.trickled_closed_after_s", format!("{trickled_s:.2}"));
    report("header_timeout_1500ms.silent_closed_after_s", format!("{silent_s:.2}"));
    report("header_timeout_1500ms.keepalive_idle_closed_after_s", format!("{idle_s:.2}"));
}

/// Regression: with one client stalled mid-body, the process was still alive long after SIGTERM. Now the drain
/// is bounded by `drain_timeout`, then the connections are closed and the process exits.
#[test]
fn shutdown_hung_with_a_client_stalled_mid_body() {
    let scenes = scenes_with_demo();
    let mut server = ServerProcess::start(
        scenes.path(),
        &[("ASCORE_DRAIN_TIMEOUT_MS", "1500"), ("ASCORE_BODY_TIMEOUT_MS", "60000")],
    );
    let mut stalled = socket_from(IpAddr::from([127, 0, 0, 3]), server.address);
    stalled
        .write_all(
            format!(
                "POST /v1/scenes/{SCENE}/localize HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n\
                 content-length: 1000\r\n\r\n{{\"image_base64\": \""
            )
            .as_bytes(),
        )
        .expect("partial request");
    std::thread::sleep(Duration::from_millis(500));
    server.terminate();
    let exited = server.wait_exit(Duration::from_secs(10));
    let (_, closed) = read_until_closed(&mut stalled, Duration::from_secs(1));
    let exited = exited.expect("the process exits after SIGTERM").as_secs_f64();
    report("sigterm_to_exit_s.stalled_client_drain_1500ms", format!("{exited:.2}"));
    assert!(exited < 3.5, "exited {exited:.2} s after SIGTERM with a 1.5 s drain");
    assert!(closed, "the stalled connection is closed");
    assert!(server.log().contains("drain timed out"), "the log says why: {}", server.log());
}

/// Regression: a request with an unsupported method was answered 405 with an empty body, not problem+json,
/// and not counted. Now it is a problem with code `method_not_allowed`, `Allow` kept, counted by code.
#[test]
fn unsupported_method_was_answered_with_an_empty_body() {
    let scenes = scenes_with_demo();
    let server = ServerProcess::start(scenes.path(), &[]);
    let client = client();
    let response = client.patch(server.url(&format!("/v1/scenes/{SCENE}"))).send().expect("PATCH");
    assert_eq!(response.status().as_u16(), 405);
    let allow = response.headers().get("allow").and_then(|v| v.to_str().ok()).unwrap_or_default().to_owned();
    assert!(allow.contains("PUT") && allow.contains("DELETE"), "Allow: {allow}");
    let content_type =
        response.headers().get("content-type").and_then(|v| v.to_str().ok()).map(str::to_owned);
    assert_eq!(content_type.as_deref(), Some("application/problem+json"));
    let body: Value = response.json().expect("problem");
    assert_eq!((body["status"].as_u64(), body["code"].as_str()), (Some(405), Some("method_not_allowed")));
    // An extractor's own rejection (a path segment that is not UTF-8) is a problem too.
    let response = client.get(server.url("/v1/scenes/%FF")).send().expect("GET");
    assert_eq!(response.status().as_u16(), 400);
    assert_eq!(
        response.headers().get("content-type").and_then(|v| v.to_str().ok()),
        Some("application/problem+json")
    );
    let metrics = client.get(server.url("/metrics")).send().expect("GET").text().expect("text");
    assert!(metrics.contains("ascore_http_errors_total{code=\"method_not_allowed\"} 1"), "{metrics}");
    // Regression (issue 20): the log kept ANSI colour codes when stderr was not a terminal (a pipe here).
    assert!(server.log().contains("serving") && !server.log().contains('\u{1b}'), "{:?}", server.log());
}

/// Regression: a 1x1 image or a black 640x480 image was answered `localized: true` (28 and 48 inliers,
/// confidence 0.02). Poses below `min_confidence` are refused with reason `low_confidence`; blank and noise
/// images are never localized, and the rate on another scene's frames and on the demo's held-out frames is
/// reported.
#[test]
fn blank_images_were_answered_localized() {
    let scenes = scenes_with_demo();
    let sparse = std::fs::read(manifest_dir().join("models/redkitchen-sparse.onnx")).expect("sparse demo");
    std::fs::write(scenes.path().join("redkitchen-sparse.onnx"), sparse).expect("scene file");
    let server = ServerProcess::start(scenes.path(), &[]);
    let client = client();
    let gray = |value: u8| png(640, 480, png::ColorType::Grayscale, &vec![value; 640 * 480], None);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let noise: Vec<u8> = (0..640 * 480 * 3)
        .map(|_| {
            // xorshift64: fixed-seed noise.
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 56) as u8
        })
        .collect();
    let synthetic = [
        ("1x1", png(1, 1, png::ColorType::Grayscale, &[0], None)),
        ("black", gray(0)),
        ("white", gray(255)),
        ("grey", gray(128)),
        ("noise", png(640, 480, png::ColorType::Rgb, &noise, None)),
    ];
    let mut sparse_localized = Vec::new();
    for (name, bytes) in synthetic {
        let (_, sparse) = localize_in(&client, &server, "redkitchen-sparse", bytes.clone(), "image/png");
        if sparse["localized"] == true {
            sparse_localized.push(name);
        }
        let (status, body) = localize(&client, &server, bytes, "image/png");
        assert_eq!(status, 200, "{name}: {body}");
        report(&format!("blank.{name}.confidence"), &body["confidence"]);
        assert_eq!(body["localized"], false, "{name}: {body}");
        assert!(body["world_from_camera"].is_null(), "{name}: no pose is returned");
    }
    // No confidence is fitted on a sparse scene, so sparse poses are not refused by it (README): reported only.
    report("sparse_demo.synthetic_images_localized", format!("{sparse_localized:?} of 5"));
    let stairs = manifest_dir().join("../shared/data/7scenes-stairs-layout");
    let mut off_scene = (0, 0);
    let mut off_scene_confidence = 0.0f64;
    for sequence in std::fs::read_dir(&stairs).expect("stairs layout").map(|e| e.expect("entry").path()) {
        if !sequence.is_dir() {
            continue;
        }
        for file in std::fs::read_dir(&sequence).expect("sequence").map(|e| e.expect("entry").path()) {
            if file.to_string_lossy().ends_with(".color.jpg") {
                let (status, body) =
                    localize(&client, &server, std::fs::read(&file).expect("jpeg"), "image/jpeg");
                assert_eq!(status, 200, "{body}");
                off_scene.0 += usize::from(body["localized"] == true);
                off_scene_confidence = off_scene_confidence.max(body["confidence"].as_f64().unwrap_or(0.0));
                off_scene.1 += 1;
            }
        }
    }
    report("false_pose_rate.stairs_frames", format!("{}/{}", off_scene.0, off_scene.1));
    report("stairs_frames.max_confidence", format!("{off_scene_confidence:.4}"));
    assert!(off_scene.1 >= 12, "the 12 Stairs frames were queried");
    assert!(off_scene.0 * 4 <= off_scene.1, "at most a quarter of another scene's frames get a pose");
    let held_out: Vec<usize> =
        (0..5).flat_map(|block| (block * 200 + 60..block * 200 + 100).step_by(8)).collect();
    let localized = held_out
        .iter()
        .filter(|&&index| localize(&client, &server, frame_jpeg(index), "image/jpeg").1["localized"] == true)
        .count();
    report("localized_rate.redkitchen_held_out_every_8th", format!("{localized}/{}", held_out.len()));
}

/// One client address cannot take every place: beyond `max_requests_per_client` requests in flight it gets
/// 429 with Retry-After, while another address is served.
#[test]
fn one_client_address_holding_every_place_is_bounded() {
    let scenes = scenes_with_demo();
    let server = ServerProcess::start(scenes.path(), &[("ASCORE_MAX_REQUESTS_PER_CLIENT", "4")]);
    let greedy = IpAddr::from([127, 0, 0, 20]);
    let holding: Vec<_> =
        (0..4).map(|_| slow_client(server.address, greedy, Duration::from_millis(500))).collect();
    std::thread::sleep(Duration::from_millis(500));
    let (mut refused, _trickle) = slow_client(server.address, greedy, Duration::from_millis(500));
    // The refusal drains the body for at most 5 s (so that a client still uploading reads it), then answers.
    let (answer, _) = read_until_closed(&mut refused, Duration::from_secs(8));
    assert!(answer.starts_with("HTTP/1.1 429"), "{answer}");
    assert!(
        answer.to_ascii_lowercase().contains("retry-after: 1") && answer.contains("too_many_requests"),
        "{answer}"
    );
    let other = socket_from(IpAddr::from([127, 0, 0, 21]), server.address);
    let mut other = other;
    other.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n").expect("request");
    let (answer, _) = read_until_closed(&mut other, Duration::from_secs(3));
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    drop(holding);
}

/// Overload still answers 503 with Retry-After, and memory stays bounded: 24 concurrent real queries against
/// one worker and a queue of 2.
#[test]
fn overload_is_refused_with_503_and_bounded_memory() {
    let scenes = scenes_with_demo();
    // Every client here is 127.0.0.1: the per-client bound is lifted, so that the compute pool is what refuses.
    let server = ServerProcess::start(
        scenes.path(),
        &[("ASCORE_WORKERS", "1"), ("ASCORE_QUEUE_DEPTH", "2"), ("ASCORE_MAX_REQUESTS_PER_CLIENT", "0")],
    );
    let jpeg = frame_jpeg(260);
    assert_eq!(localize(&client(), &server, jpeg.clone(), "image/jpeg").0, 200);
    let url = server.url(&format!("/v1/scenes/{SCENE}/localize"));
    let (statuses, growth): (Vec<u16>, f64) = server.peak_growth_mib(|| {
        std::thread::scope(|scope| {
            let workers: Vec<_> = (0..24)
                .map(|_| {
                    let (url, jpeg) = (url.clone(), jpeg.clone());
                    scope.spawn(move || {
                        let response = client().post(url).multipart(kinect_form(jpeg)).send().expect("POST");
                        let status = response.status().as_u16();
                        if status == 503 {
                            assert!(response.headers().contains_key("retry-after"));
                        }
                        status
                    })
                })
                .collect();
            workers.into_iter().map(|w| w.join().expect("client")).collect()
        })
    });
    let (ok, refused) =
        (statuses.iter().filter(|&&s| s == 200).count(), statuses.iter().filter(|&&s| s == 503).count());
    report("overload_24_concurrent.answered_200_503", format!("{ok}/{refused}"));
    report("overload_24_concurrent.peak_rss_growth_mib", format!("{growth:.1}"));
    assert_eq!(ok + refused, 24, "{statuses:?}");
    assert!(refused > 0 && ok >= 3, "{statuses:?}");
    assert!(growth < 128.0, "peak RSS grew {growth:.1} MiB");
}

/// No leak: resident memory levels off. The allocator's per-thread arenas grow with the threads that have run
/// queries, so the check compares the last 120 queries with the 120 before them, after a warm-up of 60.
#[test]
fn memory_does_not_grow_over_300_queries() {
    let scenes = scenes_with_demo();
    let server = ServerProcess::start(scenes.path(), &[]);
    let frames: Vec<Vec<u8>> = [60, 260, 460, 660, 860].iter().map(|&i| frame_jpeg(i)).collect();
    let run = |count: usize| {
        std::thread::scope(|scope| {
            for half in 0..2 {
                let (server, frames) = (&server, &frames);
                scope.spawn(move || {
                    let client = client();
                    for i in 0..count / 2 {
                        let (status, body) = localize(
                            &client,
                            server,
                            frames[(i + half) % frames.len()].clone(),
                            "image/jpeg",
                        );
                        assert_eq!(status, 200, "{body}");
                    }
                });
            }
        });
    };
    run(60);
    let warm = server.rss_mib();
    run(120);
    let middle = server.rss_mib();
    run(120);
    let after = server.rss_mib();
    report("rss_mib.after_60_queries", format!("{warm:.1}"));
    report("rss_mib.after_180_queries", format!("{middle:.1}"));
    report("rss_mib.after_300_queries", format!("{after:.1}"));
    assert!(after - middle < 8.0, "RSS grew from {middle:.1} to {after:.1} MiB over the last 120 queries");
}
