//! Load benchmark of the HTTP server (issue 4): a harness to rerun, not a timed test. In one run, on the same
//! model and the same held-out RedKitchen JPEGs (640x480, fx = fy = 525, cx = 320, cy = 240):
//!
//! a. in process, with the `ascore` library: `SceneModel::infer` alone on the preprocessed input, and the
//!    whole pipeline `ascore::localize::localize` (decode, preprocess, infer, PnP-RANSAC), per frame;
//! b. the real server (the release `ascore` binary as a child process, `ascore serve --listen 127.0.0.1:0`),
//!    the model registered with `PUT /v1/scenes/demo`, then one client sending the JPEGs one after another as
//!    multipart (`image`, `fx`, `fy`, `cx`, `cy`): end-to-end latency and its ratios to (a);
//! c. `--concurrency` clients at once (threads, each its own blocking reqwest client): throughput, p50, p99,
//!    non-200 answers;
//! b'. the same frames over gRPC (`ascore serve --grpc-listen`, `ascore.v1.Localizer/Localize` with a tonic
//!    client, one after another on one channel): end-to-end latency and its ratios to (a), next to HTTP's;
//! d. the server process's memory: VmRSS idle before and after registration, VmHWM (peak) after registration
//!    and after the load, from /proc/PID/status (Linux only).
//!
//! It prints a table and, with `--json OUT.json`, writes every number (and the per-frame times) as JSON.
//! `benches/load_compare.sh` runs it and then the trainer's Python pipeline (ONNX Runtime + PoseLib) on the
//! same model and frames, and prints the comparison.
//!
//! ```sh
//! cargo bench --bench load -- [--model models/redkitchen.onnx] [--frames 50] [--concurrency 8] \
//!     [--requests-per-client 20] [--json target/bench/load/load.json] [--server child|in-process] \
//!     [--bin PATH] [--workers N] [--frames-dir DIR]
//! ```
//!
//! Frames: `--frames N` of the 200 held-out frames 60-99, 260-299, 460-499, 660-699, 860-899, evenly spaced
//! (every 4th for the default 50). The server binary: `--bin`, else `ASCORE_BIN`, else the `ascore` binary
//! cargo built beside this bench (`CARGO_BIN_EXE_ascore` when cargo provides it), else
//! `$CARGO_TARGET_DIR/release/ascore`, else `target/release/ascore`. The server runs with its defaults
//! (workers = CPU cores, one tract thread per inference, queue depth 16); the in-process part uses one tract
//! thread too, as the server does.
//!
//! Smoke mode: without `--bench` among the arguments (`cargo test --benches`, as tests/run.sh does) the
//! harness does a very short run (2 frames, 2 clients, 2 requests each) against an in-process server (the same
//! `ascore::api` router and `AppState` the binary serves, on a loopback port in this process), so that it
//! needs no release binary and stays within seconds; its memory numbers are then this whole process's and
//! include the harness. Flags given explicitly still override the smoke defaults. It asserts only that every
//! request was answered with 200.

use std::io::Read;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use ascore::config::{RawConfig, ServeConfig};
use ascore::decode::decode_image;
use ascore::geometry::Camera;
use ascore::localize::{LocalizeOptions, localize};
use ascore::model::{BackendOptions, SceneModel, preprocess, set_inference_threads};
use reqwest::blocking::{Client, multipart};
use serde_json::{Value, json};

const ADMIN_TOKEN: &str = "load-bench-admin-token-0123456789";
const SCENE: &str = "demo";
/// RedKitchen's colour intrinsics at 640x480 (fx, fy, cx, cy).
const INTRINSICS: [f64; 4] = [525.0, 525.0, 320.0, 240.0];

type Outcome<T> = Result<T, String>;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ServerKind {
    Child,
    InProcess,
}

#[derive(Debug)]
struct Args {
    smoke: bool,
    model: PathBuf,
    frames_dir: PathBuf,
    frames: usize,
    concurrency: usize,
    requests_per_client: usize,
    json: Option<PathBuf>,
    server: ServerKind,
    bin: Option<PathBuf>,
    workers: Option<usize>,
}

const USAGE: &str = "usage: cargo bench --bench load -- [--model PATH] [--frames N] [--concurrency N] \
[--requests-per-client N] [--json OUT.json] [--server child|in-process] [--bin PATH] [--workers N] \
[--frames-dir DIR]";

fn manifest_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn parse_args() -> Outcome<Args> {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let smoke = !argv.iter().any(|a| a == "--bench");
    let mut args = Args {
        smoke,
        model: manifest_dir().join("models/redkitchen.onnx"),
        frames_dir: manifest_dir().join("../shared/data/7scenes-redkitchen/frames"),
        frames: if smoke { 2 } else { 50 },
        concurrency: if smoke { 2 } else { 8 },
        requests_per_client: if smoke { 2 } else { 20 },
        json: None,
        server: if smoke { ServerKind::InProcess } else { ServerKind::Child },
        bin: None,
        workers: None,
    };
    let mut it = argv.into_iter();
    while let Some(flag) = it.next() {
        if flag == "--bench" {
            continue;
        }
        let mut value = || it.next().ok_or_else(|| format!("{flag} needs a value\n{USAGE}"));
        let count = |v: String, name: &str| -> Outcome<usize> {
            match v.parse::<usize>() {
                Ok(n) if n > 0 => Ok(n),
                _ => Err(format!("{name} takes a positive integer, got {v:?}")),
            }
        };
        match flag.as_str() {
            "--model" => args.model = PathBuf::from(value()?),
            "--frames-dir" => args.frames_dir = PathBuf::from(value()?),
            "--frames" => args.frames = count(value()?, "--frames")?,
            "--concurrency" => args.concurrency = count(value()?, "--concurrency")?,
            "--requests-per-client" => args.requests_per_client = count(value()?, "--requests-per-client")?,
            "--json" => args.json = Some(PathBuf::from(value()?)),
            "--bin" => args.bin = Some(PathBuf::from(value()?)),
            "--workers" => args.workers = Some(count(value()?, "--workers")?),
            "--server" => {
                args.server = match value()?.as_str() {
                    "child" => ServerKind::Child,
                    "in-process" => ServerKind::InProcess,
                    other => return Err(format!("--server {other:?}: expected child or in-process")),
                }
            }
            "-h" | "--help" => return Err(USAGE.to_owned()),
            other => return Err(format!("unknown argument {other:?}\n{USAGE}")),
        }
    }
    Ok(args)
}

/// The 200 held-out query frames of the demo scene (README): 60-99, 260-299, ..., 860-899.
fn held_out() -> Vec<usize> {
    (0..5).flat_map(|block| block * 200 + 60..block * 200 + 100).collect()
}

/// `n` of the held-out frames, evenly spaced (every 4th for 50).
fn chosen_frames(n: usize) -> Outcome<Vec<usize>> {
    let all = held_out();
    if n > all.len() {
        return Err(format!("--frames {n}: there are {} held-out frames", all.len()));
    }
    Ok((0..n).map(|i| all[i * all.len() / n]).collect())
}

fn read_jpeg(dir: &Path, index: usize) -> Outcome<Vec<u8>> {
    let path = dir.join(format!("frame-{index:06}.color.jpg"));
    std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))
}

/// Summary of a sample: linear-interpolation percentiles (numpy's default), milliseconds.
#[derive(Debug, Clone, Copy)]
struct Stats {
    n: usize,
    median: f64,
    p95: f64,
    p99: f64,
    mean: f64,
    max: f64,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let position = p * (sorted.len() - 1) as f64;
    let (lo, hi) = (position.floor() as usize, position.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (position - lo as f64)
}

impl Stats {
    fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        Some(Self {
            n: sorted.len(),
            median: percentile(&sorted, 0.5),
            p95: percentile(&sorted, 0.95),
            p99: percentile(&sorted, 0.99),
            mean: sorted.iter().sum::<f64>() / sorted.len() as f64,
            max: sorted[sorted.len() - 1],
        })
    }

    fn json(&self) -> Value {
        json!({
            "n": self.n, "median": self.median, "p95": self.p95, "p99": self.p99, "mean": self.mean,
            "max": self.max,
        })
    }
}

fn stats_json(stats: Option<Stats>) -> Value {
    stats.map_or(Value::Null, |s| s.json())
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Part a: inference alone and the whole pipeline, in this process.
struct InProcess {
    inference_ms: Vec<f64>,
    pipeline_ms: Vec<f64>,
    stage_decode_ms: Vec<f64>,
    stage_preprocess_ms: Vec<f64>,
    stage_ransac_ms: Vec<f64>,
    localized: usize,
    input_hw: (usize, usize),
    model_load_ms: f64,
}

fn run_in_process(model_bytes: &[u8], jpegs: &[Vec<u8>], camera: &Camera) -> Outcome<InProcess> {
    set_inference_threads(1);
    let started = Instant::now();
    let model = SceneModel::from_onnx_bytes(model_bytes, &BackendOptions::default())
        .map_err(|e| format!("model: {e}"))?;
    let model_load_ms = ms(started.elapsed());
    let config = ServeConfig::from_raw(RawConfig::default()).map_err(|e| e.to_string())?;
    let pipeline = &config.pipeline;
    let options = LocalizeOptions::default();
    // One untimed pass warms caches and the allocator.
    localize(SCENE, &model, &jpegs[0], camera, &options, pipeline).map_err(|e| format!("warm-up: {e}"))?;
    let mut out = InProcess {
        inference_ms: Vec::new(),
        pipeline_ms: Vec::new(),
        stage_decode_ms: Vec::new(),
        stage_preprocess_ms: Vec::new(),
        stage_ransac_ms: Vec::new(),
        localized: 0,
        input_hw: (model.contract.input.height, model.contract.input.width),
        model_load_ms,
    };
    for jpeg in jpegs {
        let image = decode_image(jpeg, &pipeline.decode).map_err(|e| format!("decode: {e}"))?;
        let input = preprocess(&image, camera, &model.contract).map_err(|e| format!("preprocess: {e}"))?;
        let started = Instant::now();
        let coords = model.infer(&input.image_b1hw).map_err(|e| format!("inference: {e}"))?;
        out.inference_ms.push(ms(started.elapsed()));
        std::hint::black_box(coords);

        let started = Instant::now();
        let answer = localize(SCENE, &model, jpeg, camera, &options, pipeline).map_err(|e| e.to_string())?;
        out.pipeline_ms.push(ms(started.elapsed()));
        out.stage_decode_ms.push(answer.timings_ms.decode);
        out.stage_preprocess_ms.push(answer.timings_ms.preprocess);
        out.stage_ransac_ms.push(answer.timings_ms.ransac);
        out.localized += usize::from(answer.localized);
    }
    Ok(out)
}

/// The server under test: the `ascore` binary as a child process, or the library's router in this process.
enum Server {
    Child { child: Child, address: SocketAddr, grpc: SocketAddr, binary: PathBuf },
    InProcess(InProcessServer),
}

struct InProcessServer {
    address: SocketAddr,
    grpc: SocketAddr,
    _dir: tempfile::TempDir,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for InProcessServer {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Server::Child { child, .. } = self {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// The `ascore` binary: `--bin`, `ASCORE_BIN`, cargo's `CARGO_BIN_EXE_ascore`, `$CARGO_TARGET_DIR/release`,
/// `target/release`.
fn server_binary(explicit: Option<&Path>) -> Outcome<PathBuf> {
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(path) = explicit {
        candidates.push(path.to_path_buf());
    } else if let Some(path) = std::env::var_os("ASCORE_BIN") {
        candidates.push(PathBuf::from(path));
    } else {
        if let Some(path) = option_env!("CARGO_BIN_EXE_ascore") {
            candidates.push(PathBuf::from(path));
        }
        if let Some(dir) = std::env::var_os("CARGO_TARGET_DIR") {
            candidates.push(PathBuf::from(dir).join("release/ascore"));
        }
        candidates.push(manifest_dir().join("target/release/ascore"));
    }
    candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
        format!(
            "no ascore binary at {}; run `cargo build --release` or set ASCORE_BIN",
            candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        )
    })
}

/// A loopback port free now (bound and released; another process could take it before the server does).
fn free_port() -> Outcome<SocketAddr> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    listener.local_addr().map_err(|e| e.to_string())
}

impl Server {
    fn start_child(binary: PathBuf, scenes: &Path, workers: Option<usize>) -> Outcome<Self> {
        let grpc = free_port()?;
        let mut command = Command::new(&binary);
        command.args(["serve", "--listen", "127.0.0.1:0", "--scenes"]).arg(scenes);
        command.args(["--grpc-listen", &grpc.to_string()]);
        if let Some(workers) = workers {
            command.args(["--workers", &workers.to_string()]);
        }
        let mut child = command
            .env("ASCORE_ADMIN_TOKEN", ADMIN_TOKEN)
            .env("ASCORE_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("spawn {}: {e}", binary.display()))?;
        let mut stderr = child.stderr.take().ok_or("no stderr pipe")?;
        let (sender, receiver) = std::sync::mpsc::channel();
        // Reads the log for the address, then keeps draining it: the server must never block on a full pipe.
        std::thread::spawn(move || {
            let mut line = Vec::new();
            let mut byte = [0u8; 1];
            while stderr.read(&mut byte).map(|n| n == 1).unwrap_or(false) {
                if byte[0] != b'\n' {
                    line.push(byte[0]);
                    continue;
                }
                let text = String::from_utf8_lossy(&line);
                if let Some(rest) = text.split("address=").nth(1).filter(|_| !text.contains("gRPC")) {
                    let address: String = rest.chars().take_while(|c| !c.is_whitespace()).collect();
                    let _ = sender.send(address);
                } else if text.contains("ERROR") {
                    eprintln!("server: {text}");
                }
                line.clear();
            }
        });
        let address = receiver
            .recv_timeout(Duration::from_secs(60))
            .map_err(|_| "the server did not log its address within 60 s".to_owned())?;
        let address = address
            .trim_end_matches(|c: char| !c.is_ascii_digit())
            .parse()
            .map_err(|e| format!("server address {address:?}: {e}"))?;
        Ok(Server::Child { child, address, grpc, binary })
    }

    fn start_in_process(workers: Option<usize>) -> Outcome<Self> {
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let raw = RawConfig {
            listen: Some("127.0.0.1:0".into()),
            scenes: Some(dir.path().to_path_buf()),
            admin_token: Some(ADMIN_TOKEN.into()),
            workers,
            ..RawConfig::default()
        };
        let config = ServeConfig::from_raw(raw).map_err(|e| e.to_string())?;
        let state = ascore::api::AppState::open(config).map_err(|e| e.to_string())?;
        let bind = || -> Outcome<std::net::TcpListener> {
            let listener = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
            listener.set_nonblocking(true).map_err(|e| e.to_string())?;
            Ok(listener)
        };
        let (listener, grpc_listener) = (bind()?, bind()?);
        let address = listener.local_addr().map_err(|e| e.to_string())?;
        let grpc = grpc_listener.local_addr().map_err(|e| e.to_string())?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let runtime =
                tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("tokio runtime");
            runtime.block_on(async move {
                let (grpc_stop, grpc_stopped) = tokio::sync::oneshot::channel::<()>();
                let grpc_listener = tokio::net::TcpListener::from_std(grpc_listener).expect("tokio listener");
                let grpc =
                    tokio::spawn(ascore::grpc::serve(state.service.clone(), grpc_listener, async move {
                        let _ = grpc_stopped.await;
                    }));
                let listener = tokio::net::TcpListener::from_std(listener).expect("tokio listener");
                ascore::api::serve(state, listener, async move {
                    let _ = stopped.await;
                    let _ = grpc_stop.send(());
                })
                .await
                .expect("in-process server");
                grpc.await.expect("gRPC task").expect("in-process gRPC server");
            });
        });
        Ok(Server::InProcess(InProcessServer {
            address,
            grpc,
            _dir: dir,
            stop: Some(stop),
            thread: Some(thread),
        }))
    }

    fn address(&self) -> SocketAddr {
        match self {
            Server::Child { address, .. } => *address,
            Server::InProcess(server) => server.address,
        }
    }

    fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.address())
    }

    fn grpc_address(&self) -> SocketAddr {
        match self {
            Server::Child { grpc, .. } => *grpc,
            Server::InProcess(server) => server.grpc,
        }
    }

    /// /proc/PID/status of the server (this process when in process).
    fn status_path(&self) -> PathBuf {
        match self {
            Server::Child { child, .. } => PathBuf::from(format!("/proc/{}/status", child.id())),
            Server::InProcess(_) => PathBuf::from("/proc/self/status"),
        }
    }

    /// `key` (VmRSS, VmHWM) of the server process in MiB; `None` where /proc is missing.
    fn memory_mib(&self, key: &str) -> Option<f64> {
        let text = std::fs::read_to_string(self.status_path()).ok()?;
        let line = text.lines().find(|l| l.starts_with(&format!("{key}:")))?;
        let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib / 1024.0)
    }

    fn describe(&self) -> String {
        match self {
            Server::Child { binary, child, .. } => {
                format!("child process {} (pid {})", binary.display(), child.id())
            }
            Server::InProcess(_) => "in process (ascore::api::serve on a loopback port; smoke mode)".into(),
        }
    }
}

fn http_client() -> Outcome<Client> {
    Client::builder().timeout(Duration::from_secs(120)).build().map_err(|e| e.to_string())
}

fn form(jpeg: &[u8]) -> Outcome<multipart::Form> {
    let [fx, fy, cx, cy] = INTRINSICS.map(|v| v.to_string());
    let part = multipart::Part::bytes(jpeg.to_vec())
        .file_name("frame.jpg")
        .mime_str("image/jpeg")
        .map_err(|e| e.to_string())?;
    Ok(multipart::Form::new().part("image", part).text("fx", fx).text("fy", fy).text("cx", cx).text("cy", cy))
}

/// One localize request: (status, end-to-end ms until the whole body arrived, parsed body when 200).
fn post(client: &Client, url: &str, jpeg: &[u8]) -> Outcome<(u16, f64, Option<Value>)> {
    let form = form(jpeg)?;
    let started = Instant::now();
    let response = client.post(url).multipart(form).send().map_err(|e| format!("POST {url}: {e}"))?;
    let status = response.status().as_u16();
    let body = response.bytes().map_err(|e| format!("POST {url}: reading the answer: {e}"))?;
    let elapsed = ms(started.elapsed());
    let parsed = (status == 200).then(|| serde_json::from_slice::<Value>(&body).ok()).flatten();
    Ok((status, elapsed, parsed))
}

/// Part b: one client, every frame once (after one untimed request).
struct Sequential {
    latency_ms: Vec<f64>,
    server_total_ms: Vec<f64>,
    localized: usize,
    non_200: usize,
}

fn run_sequential(server: &Server, jpegs: &[Vec<u8>]) -> Outcome<Sequential> {
    let client = http_client()?;
    let url = server.url(&format!("/v1/scenes/{SCENE}/localize"));
    let (status, _, _) = post(&client, &url, &jpegs[0])?;
    if status != 200 {
        return Err(format!("warm-up request answered {status}"));
    }
    let mut out =
        Sequential { latency_ms: Vec::new(), server_total_ms: Vec::new(), localized: 0, non_200: 0 };
    for jpeg in jpegs {
        let (status, elapsed, body) = post(&client, &url, jpeg)?;
        if status != 200 {
            out.non_200 += 1;
            continue;
        }
        out.latency_ms.push(elapsed);
        if let Some(body) = body {
            out.localized += usize::from(body["localized"].as_bool() == Some(true));
            if let Some(total) = body["timings_ms"]["total"].as_f64() {
                out.server_total_ms.push(total);
            }
        }
    }
    Ok(out)
}

/// Part b': the same frames over gRPC, one after another on one channel (after one warm-up call).
fn run_sequential_grpc(server: &Server, jpegs: &[Vec<u8>]) -> Outcome<Sequential> {
    use ascore::grpc::proto::{LocalizeRequest, localizer_client::LocalizerClient};
    let runtime =
        tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| e.to_string())?;
    let uri = format!("http://{}", server.grpc_address());
    runtime.block_on(async {
        let mut client = None;
        for _ in 0..100 {
            // The child logs its HTTP address first; give its gRPC port a moment.
            match LocalizerClient::connect(uri.clone()).await {
                Ok(connected) => {
                    client = Some(connected);
                    break;
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
            }
        }
        let mut client = client.ok_or_else(|| format!("no gRPC server at {uri}"))?;
        let [fx, fy, cx, cy] = INTRINSICS;
        let request = |jpeg: &[u8]| LocalizeRequest {
            scene: SCENE.into(),
            image: jpeg.to_vec(),
            fx,
            fy,
            cx,
            cy,
            ..LocalizeRequest::default()
        };
        client.localize(request(&jpegs[0])).await.map_err(|e| format!("gRPC warm-up: {e}"))?;
        let mut out =
            Sequential { latency_ms: Vec::new(), server_total_ms: Vec::new(), localized: 0, non_200: 0 };
        for jpeg in jpegs {
            let message = request(jpeg);
            let started = Instant::now();
            match client.localize(message).await {
                Ok(answer) => {
                    out.latency_ms.push(ms(started.elapsed()));
                    let answer = answer.into_inner();
                    out.localized += usize::from(answer.localized);
                    if let Some(timings) = answer.timings_ms {
                        out.server_total_ms.push(timings.total);
                    }
                }
                Err(_) => out.non_200 += 1,
            }
        }
        Ok(out)
    })
}

/// Part c: `clients` threads at once, each with its own client.
struct Concurrent {
    clients: usize,
    requests: usize,
    ok: usize,
    non_200: usize,
    transport_errors: usize,
    wall_s: f64,
    latency_ms: Vec<f64>,
}

fn run_concurrent(
    server: &Server,
    jpegs: &Arc<Vec<Vec<u8>>>,
    clients: usize,
    per_client: usize,
) -> Concurrent {
    let url = server.url(&format!("/v1/scenes/{SCENE}/localize"));
    let barrier = Arc::new(Barrier::new(clients + 1));
    let threads: Vec<_> = (0..clients)
        .map(|c| {
            let (url, jpegs, barrier) = (url.clone(), jpegs.clone(), barrier.clone());
            std::thread::spawn(move || {
                let client = http_client();
                barrier.wait();
                let mut results = Vec::with_capacity(per_client);
                for r in 0..per_client {
                    let jpeg = &jpegs[(c + r * clients) % jpegs.len()];
                    results.push(
                        client.as_ref().map_err(Clone::clone).and_then(|client| post(client, &url, jpeg)),
                    );
                }
                (results, Instant::now())
            })
        })
        .collect();
    barrier.wait();
    let started = Instant::now();
    let mut out = Concurrent {
        clients,
        requests: clients * per_client,
        ok: 0,
        non_200: 0,
        transport_errors: 0,
        wall_s: 0.0,
        latency_ms: Vec::new(),
    };
    let mut last = started;
    for thread in threads {
        let Ok((results, finished)) = thread.join() else {
            out.transport_errors += per_client;
            continue;
        };
        last = last.max(finished);
        for result in results {
            match result {
                Ok((200, elapsed, _)) => {
                    out.ok += 1;
                    out.latency_ms.push(elapsed);
                }
                Ok(_) => out.non_200 += 1,
                Err(error) => {
                    eprintln!("concurrent request failed: {error}");
                    out.transport_errors += 1;
                }
            }
        }
    }
    out.wall_s = (last - started).as_secs_f64();
    out
}

fn register(server: &Server, model_bytes: &[u8]) -> Outcome<f64> {
    let client = http_client()?;
    let started = Instant::now();
    let response = client
        .put(server.url(&format!("/v1/scenes/{SCENE}")))
        .bearer_auth(ADMIN_TOKEN)
        .header("content-type", "application/octet-stream")
        .body(model_bytes.to_vec())
        .send()
        .map_err(|e| format!("PUT /v1/scenes/{SCENE}: {e}"))?;
    let status = response.status();
    let elapsed = ms(started.elapsed());
    if !status.is_success() {
        let body = response.text().unwrap_or_default();
        return Err(format!("PUT /v1/scenes/{SCENE} answered {status}: {body}"));
    }
    Ok(elapsed)
}

fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn fmt_ms(value: Option<f64>) -> String {
    value.map_or_else(|| "-".into(), |v| format!("{v:.1}"))
}

fn fmt_mib(value: Option<f64>) -> String {
    value.map_or_else(|| "n/a".into(), |v| format!("{v:.1}"))
}

fn ratio(a: Option<Stats>, b: Option<Stats>, pick: fn(&Stats) -> f64) -> Option<f64> {
    Some(pick(&a?) / pick(&b?))
}

fn run(args: &Args) -> Outcome<()> {
    let frames = chosen_frames(args.frames)?;
    let jpegs: Vec<Vec<u8>> =
        frames.iter().map(|&i| read_jpeg(&args.frames_dir, i)).collect::<Outcome<_>>()?;
    let model_bytes = std::fs::read(&args.model).map_err(|e| format!("{}: {e}", args.model.display()))?;
    let [fx, fy, cx, cy] = INTRINSICS;
    let camera = Camera::pinhole(fx, fy, cx, cy).map_err(|e| e.to_string())?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mode = if args.smoke { "smoke" } else { "full" };
    eprintln!(
        "== load bench ({mode}): model {}, {} frames, {} clients x {} requests, {cores} cores",
        args.model.display(),
        frames.len(),
        args.concurrency,
        args.requests_per_client
    );

    eprintln!("== a. in process: inference alone and the whole pipeline");
    let local = run_in_process(&model_bytes, &jpegs, &camera)?;

    let binary = match args.server {
        ServerKind::Child => Some(server_binary(args.bin.as_deref())?),
        ServerKind::InProcess => None,
    };
    let scenes = tempfile::tempdir().map_err(|e| e.to_string())?;
    let server = match binary {
        Some(binary) => Server::start_child(binary, scenes.path(), args.workers)?,
        None => Server::start_in_process(args.workers)?,
    };
    eprintln!("== b. server: {} at {}", server.describe(), server.address());
    let rss_empty = server.memory_mib("VmRSS");
    let register_ms = register(&server, &model_bytes)?;
    // Let the allocator settle after the registration's build before reading the idle size.
    std::thread::sleep(Duration::from_millis(200));
    let rss_registered = server.memory_mib("VmRSS");
    let hwm_registered = server.memory_mib("VmHWM");
    let sequential = run_sequential(&server, &jpegs)?;
    let sequential_grpc = run_sequential_grpc(&server, &jpegs)?;

    eprintln!("== c. {} concurrent clients x {} requests", args.concurrency, args.requests_per_client);
    let jpegs = Arc::new(jpegs);
    let concurrent = run_concurrent(&server, &jpegs, args.concurrency, args.requests_per_client);
    let rss_after = server.memory_mib("VmRSS");
    let hwm_after = server.memory_mib("VmHWM");
    let server_description = server.describe();
    let server_kind = match &server {
        Server::Child { .. } => "child",
        Server::InProcess(_) => "in_process",
    };
    drop(server);

    let inference = Stats::of(&local.inference_ms);
    let pipeline = Stats::of(&local.pipeline_ms);
    let http = Stats::of(&sequential.latency_ms);
    let server_total = Stats::of(&sequential.server_total_ms);
    let loaded = Stats::of(&concurrent.latency_ms);
    let throughput = if concurrent.wall_s > 0.0 { concurrent.ok as f64 / concurrent.wall_s } else { 0.0 };
    let median = |s: &Stats| s.median;
    let p95 = |s: &Stats| s.p95;
    let http_over_pipeline = ratio(http, pipeline, median);
    let http_over_inference = ratio(http, inference, median);
    let grpc = Stats::of(&sequential_grpc.latency_ms);
    let grpc_over_inference = ratio(grpc, inference, median);

    println!();
    println!(
        "load bench ({mode}), {} frames 640x480 -> model input {}x{}, server {server_kind}, {cores} cores",
        frames.len(),
        local.input_hw.1,
        local.input_hw.0
    );
    println!();
    println!("| measurement | n | median ms | p95 ms | p99 ms | max ms |");
    println!("|---|---|---|---|---|---|");
    let row = |name: &str, stats: Option<Stats>| {
        let get = |f: fn(&Stats) -> f64| fmt_ms(stats.as_ref().map(f));
        println!(
            "| {name} | {} | {} | {} | {} | {} |",
            stats.map_or(0, |s| s.n),
            get(|s| s.median),
            get(|s| s.p95),
            get(|s| s.p99),
            get(|s| s.max)
        );
    };
    row("a. in process: inference alone (SceneModel::infer)", inference);
    row("a. in process: pipeline (localize: decode+preprocess+infer+RANSAC)", pipeline);
    row("   stage decode (from the pipeline's timings)", Stats::of(&local.stage_decode_ms));
    row("   stage preprocess", Stats::of(&local.stage_preprocess_ms));
    row("   stage RANSAC", Stats::of(&local.stage_ransac_ms));
    row("b. HTTP end to end, 1 client, sequential", http);
    row("   server-side pipeline total of those requests", server_total);
    row("b'. gRPC end to end (Localize), 1 client, sequential", grpc);
    row("   server-side pipeline total of those calls", Stats::of(&sequential_grpc.server_total_ms));
    row(&format!("c. HTTP end to end, {} concurrent clients", concurrent.clients), loaded);
    println!();
    println!("| ratio | median | p95 |");
    println!("|---|---|---|");
    let fmt_ratio = |v: Option<f64>| v.map_or_else(|| "-".into(), |v| format!("{v:.3}"));
    println!(
        "| HTTP / in-process pipeline | {} | {} |",
        fmt_ratio(http_over_pipeline),
        fmt_ratio(ratio(http, pipeline, p95))
    );
    println!(
        "| HTTP / inference alone (issue 4: overhead at most 10 %, i.e. <= 1.10) | {} | {} |",
        fmt_ratio(http_over_inference),
        fmt_ratio(ratio(http, inference, p95))
    );
    println!(
        "| gRPC / inference alone | {} | {} |",
        fmt_ratio(grpc_over_inference),
        fmt_ratio(ratio(grpc, inference, p95))
    );
    println!(
        "| gRPC / in-process pipeline | {} | {} |",
        fmt_ratio(ratio(grpc, pipeline, median)),
        fmt_ratio(ratio(grpc, pipeline, p95))
    );
    println!(
        "| HTTP / server-side pipeline total (transport + multipart + queueing) | {} | {} |",
        fmt_ratio(ratio(http, server_total, median)),
        fmt_ratio(ratio(http, server_total, p95))
    );
    println!();
    println!(
        "concurrent: {} clients x {} = {} requests in {:.2} s: {throughput:.2} requests/s, p50 {} ms, p99 {} ms, \
         {} non-200, {} transport errors",
        concurrent.clients,
        args.requests_per_client,
        concurrent.requests,
        concurrent.wall_s,
        fmt_ms(loaded.map(|s| s.median)),
        fmt_ms(loaded.map(|s| s.p99)),
        concurrent.non_200,
        concurrent.transport_errors
    );
    println!(
        "localized: in process {}/{}, HTTP {}/{}, gRPC {}/{}; model load in process {:.0} ms, registration over HTTP {:.0} ms",
        local.localized,
        frames.len(),
        sequential.localized,
        frames.len(),
        sequential_grpc.localized,
        frames.len(),
        local.model_load_ms,
        register_ms
    );
    let whose =
        if server_kind == "child" { "the server process" } else { "this whole process (in-process server)" };
    println!(
        "memory of {whose}, MiB: VmRSS idle {} before registration, {} after; VmHWM {} after registration, \
         {} after the load (peak); VmRSS {} after the load",
        fmt_mib(rss_empty),
        fmt_mib(rss_registered),
        fmt_mib(hwm_registered),
        fmt_mib(hwm_after),
        fmt_mib(rss_after)
    );

    if let Some(path) = &args.json {
        let per_frame: Vec<Value> = frames
            .iter()
            .enumerate()
            .map(|(k, frame)| {
                json!({
                    "frame": format!("frame-{frame:06}"),
                    "index": frame,
                    "inference_ms": local.inference_ms.get(k),
                    "pipeline_ms": local.pipeline_ms.get(k),
                    "ransac_ms": local.stage_ransac_ms.get(k),
                })
            })
            .collect();
        let report = json!({
            "schema": "ascore-load-bench-v1",
            "mode": mode,
            "model": args.model.display().to_string(),
            "model_sha256": sha256_hex(&model_bytes),
            "model_input_hw": [local.input_hw.0, local.input_hw.1],
            "image": {"width": 640, "height": 480, "intrinsics_fx_fy_cx_cy": INTRINSICS},
            "frames": frames,
            "cores": cores,
            "in_process": {
                "inference_threads": 1,
                "model_load_ms": local.model_load_ms,
                "inference_ms": stats_json(inference),
                "pipeline_ms": stats_json(pipeline),
                "stage_decode_ms": stats_json(Stats::of(&local.stage_decode_ms)),
                "stage_preprocess_ms": stats_json(Stats::of(&local.stage_preprocess_ms)),
                "stage_ransac_ms": stats_json(Stats::of(&local.stage_ransac_ms)),
                "localized": local.localized,
            },
            "server": {
                "kind": server_kind,
                "description": server_description,
                "workers": args.workers,
                "register_ms": register_ms,
            },
            "http_sequential": {
                "latency_ms": stats_json(http),
                "server_total_ms": stats_json(server_total),
                "localized": sequential.localized,
                "non_200": sequential.non_200,
            },
            "grpc_sequential": {
                "latency_ms": stats_json(grpc),
                "server_total_ms": stats_json(Stats::of(&sequential_grpc.server_total_ms)),
                "localized": sequential_grpc.localized,
                "errors": sequential_grpc.non_200,
            },
            "ratios": {
                "grpc_over_inference_median": grpc_over_inference,
                "grpc_over_pipeline_median": ratio(grpc, pipeline, median),
                "http_over_pipeline_median": http_over_pipeline,
                "http_over_pipeline_p95": ratio(http, pipeline, p95),
                "http_over_inference_median": http_over_inference,
                "http_over_inference_p95": ratio(http, inference, p95),
                "http_over_server_total_median": ratio(http, server_total, median),
            },
            "concurrent": {
                "clients": concurrent.clients,
                "requests_per_client": args.requests_per_client,
                "requests": concurrent.requests,
                "ok": concurrent.ok,
                "non_200": concurrent.non_200,
                "transport_errors": concurrent.transport_errors,
                "wall_s": concurrent.wall_s,
                "throughput_rps": throughput,
                "latency_ms": stats_json(loaded),
            },
            "memory_mib": {
                "process": whose,
                "rss_idle_before_registration": rss_empty,
                "rss_idle_after_registration": rss_registered,
                "hwm_after_registration": hwm_registered,
                "rss_after_load": rss_after,
                "hwm_after_load": hwm_after,
            },
            "per_frame": per_frame,
        });
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
        }
        let text = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
        std::fs::write(path, text + "\n").map_err(|e| format!("{}: {e}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }

    let failed =
        sequential.non_200 + sequential_grpc.non_200 + concurrent.non_200 + concurrent.transport_errors;
    if failed > 0 {
        return Err(format!("{failed} request(s) were not answered with 200"));
    }
    Ok(())
}

fn main() {
    let args = match parse_args() {
        Ok(args) => args,
        Err(message) => {
            eprintln!("{message}");
            std::process::exit(2);
        }
    };
    if args.smoke {
        eprintln!(
            "smoke mode (no --bench): 2 frames, 2 clients x 2 requests, in-process server (unless told otherwise)"
        );
    }
    if let Err(message) = run(&args) {
        eprintln!("error: {message}");
        std::process::exit(1);
    }
}
