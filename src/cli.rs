//! The command line: `ascore serve`, `ascore localize`, `ascore eval`, `ascore health`, `ascore openapi`,
//! `ascore bench pnp`, `ascore bench inference`. Parses arguments,
//! calls one library function per subcommand and turns its error into `error[code]: message` and an exit code.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};

use crate::api::AppState;
use crate::bench::pnp::{BenchMethod, PnpBenchConfig};
use crate::config::{RawConfig, ServeConfig};
use crate::geometry::Camera;
use crate::localize::{AxisConvention, LocalizeOptions};
use crate::model::{BackendKind, BackendOptions, SceneModel};

/// A-SCoRe visual localization.
#[derive(Debug, Parser)]
#[command(name = "ascore", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Runs the HTTP server (configuration: defaults < --config FILE < ASCORE_* environment < flags).
    Serve {
        /// TOML configuration file (keys as in the README's table).
        #[arg(long, env = "ASCORE_CONFIG")]
        config: Option<PathBuf>,
        /// Listen address, ADDR:PORT (default 127.0.0.1:8080) [env: ASCORE_LISTEN].
        #[arg(long)]
        listen: Option<String>,
        /// gRPC listen address, ADDR:PORT (default: none, gRPC off) [env: ASCORE_GRPC_LISTEN].
        #[arg(long)]
        grpc_listen: Option<String>,
        /// Scene directory (default: $XDG_DATA_HOME/ascore/scenes or ~/.local/share/ascore/scenes, created on first
        /// start with the bundled demo scenes) [env: ASCORE_SCENES].
        #[arg(long)]
        scenes: Option<PathBuf>,
        /// Concurrent pipeline runs (default: CPU cores) [env: ASCORE_WORKERS].
        #[arg(long)]
        workers: Option<usize>,
        /// Inference runtime: tract (default) or ort (a build with `--features ort`) [env:
        /// ASCORE_INFERENCE_BACKEND].
        #[arg(long)]
        backend: Option<String>,
    },
    /// Localizes one image in process, printing the JSON answer the HTTP endpoint gives.
    Localize {
        /// The scene: an ONNX file with its contract.
        #[arg(long)]
        scene: PathBuf,
        /// The photo (JPEG or PNG).
        #[arg(long)]
        image: PathBuf,
        /// fx,fy,cx,cy of the photo in pixels.
        #[arg(long, value_delimiter = ',', required = true)]
        intrinsics: Vec<f64>,
        /// Camera axes of the answer: opencv, opengl or arkit.
        #[arg(long, default_value = "opencv")]
        axes: String,
    },
    /// Evaluates a scene on a dataset's frames with the served pipeline (DSAC*/ACE metrics).
    Eval {
        /// The scene: an ONNX file with its contract.
        #[arg(long)]
        scene: PathBuf,
        /// Dataset folder: original 7-Scenes (seq-XX + split files), flat frames, or DSAC*/ACE layout.
        #[arg(long)]
        dataset: PathBuf,
        /// Which part: test, train or all (7-Scenes split files, DSAC*/ACE train/ and test/ folders).
        #[arg(long, default_value = "test")]
        split: String,
        /// Frame numbers: `0-99,200-239,512` (default all of the split).
        #[arg(long)]
        frames: Option<String>,
        /// fx,fy,cx,cy of every image in pixels (default: the dataset's own; 525,525,320,240 for 7-Scenes).
        #[arg(long, value_delimiter = ',')]
        intrinsics: Option<Vec<f64>>,
        /// Inclusive thresholds (error <= X, A-SCoRe's code) instead of strict ones (error < X, DSAC*/ACE).
        #[arg(long)]
        inclusive: bool,
        /// Write the summary and per-frame results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write the per-frame CSV.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// Write positions.svg (camera centres from above) and cumulative.svg (error curves) into this folder.
        #[arg(long)]
        plots: Option<PathBuf>,
        /// Compare with the trainer's `ascore-train evaluate --json` report on the same model and frames.
        #[arg(long)]
        compare: Option<PathBuf>,
    },
    /// Probes a running server's /healthz (exit 0 when it answers 200); the container health check.
    Health {
        /// Server address, ADDR:PORT.
        #[arg(long, default_value = "127.0.0.1:8080")]
        address: String,
    },
    /// Prints the OpenAPI 3.1 document of the HTTP API.
    Openapi,
    /// Benchmarks with peer-comparable output.
    Bench {
        #[command(subcommand)]
        bench: BenchCommand,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// A scene model's inference time on one backend, alone or under concurrency; prints one JSON object.
    Inference {
        /// The scene model (.onnx with its contract).
        #[arg(long)]
        model: PathBuf,
        /// tract or ort.
        #[arg(long, default_value = "tract")]
        backend: String,
        /// Timed runs per client.
        #[arg(long, default_value_t = 20)]
        runs: usize,
        /// Untimed runs per client before timing.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Threads per inference.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Clients at once (the server's workers).
        #[arg(long, default_value_t = 1)]
        concurrency: usize,
        /// A photo to preprocess as the input (default: a fixed pseudo-random image).
        #[arg(long)]
        image: Option<PathBuf>,
        /// libonnxruntime.so for --backend ort (default: ORT_DYLIB_PATH).
        #[arg(long)]
        ort_library: Option<PathBuf>,
        /// Also time every tract operator kind.
        #[arg(long)]
        profile: bool,
    },
    /// The PnP-RANSAC solver on pnp-case-v1 cases; one JSON line per solve (single thread).
    Pnp {
        /// Directory with manifest.json and the case files (from shared/bench/pnp/make_cases.py).
        #[arg(long)]
        cases: PathBuf,
        /// Output JSON-lines file.
        #[arg(long)]
        out: PathBuf,
        /// Comma-separated methods: ascore (LO-RANSAC), ascore_dsacstar (DSAC*-compatible).
        #[arg(long, default_value = "ascore", value_delimiter = ',')]
        methods: Vec<String>,
        /// Comma-separated sets to run (dense, sparse); all when empty.
        #[arg(long, value_delimiter = ',')]
        sets: Vec<String>,
        /// Cases per (set, inlier ratio); 0 runs all.
        #[arg(long, default_value_t = 0)]
        limit: usize,
        /// Inlier threshold in pixels.
        #[arg(long, default_value_t = 10.0)]
        threshold_px: f64,
        /// Time budget per solve in milliseconds (default: the solver's default, 200 ms).
        #[arg(long)]
        time_budget_ms: Option<u64>,
        /// RANSAC seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn report(result: Result<(), crate::Error>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error[{}]: {e}", e.code());
            ExitCode::FAILURE
        }
    }
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("ASCORE_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // A second initialisation (tests calling in) keeps the first subscriber.
    // Colour only on a terminal: redirected to a file or a log collector, escape codes are noise (issue 20).
    let ansi = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .try_init();
}

fn serve(config_file: Option<PathBuf>, flags: RawConfig) -> Result<(), crate::Error> {
    init_tracing();
    let file = config_file.as_deref().map(RawConfig::from_file).transpose()?.unwrap_or_default();
    let env = RawConfig::from_env(|key| std::env::var(key).ok())?;
    let config = ServeConfig::from_raw(file.overridden_by(env).overridden_by(flags))?;
    let (listen, grpc_listen, poll) = (config.listen, config.grpc_listen, config.store_poll_interval);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| crate::Error::Internal(format!("cannot start the async runtime: {e}")))?;
    let served = runtime.block_on(async move {
        let state = tokio::task::spawn_blocking(move || AppState::open(config))
            .await
            .map_err(|e| crate::Error::Internal(e.to_string()))??;
        let bind = |address: std::net::SocketAddr| async move {
            tokio::net::TcpListener::bind(address).await.map_err(|e| crate::Error::io(address.to_string(), e))
        };
        let listener = bind(listen).await?;
        if let Some(interval) = poll {
            tokio::spawn(state.service.clone().poll_store(interval));
        }
        // Capture jobs run until the process ends (a job in progress at shutdown is found by the next start).
        tokio::spawn(state.service.clone().run_jobs());
        // One signal stops both transports; each drains its own calls within drain_timeout_ms.
        let (stop, stopped) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            shutdown_signal().await;
            let _ = stop.send(true);
        });
        let when_stopped = |mut stopped: tokio::sync::watch::Receiver<bool>| async move {
            let _ = stopped.wait_for(|stop| *stop).await;
        };
        let grpc = match grpc_listen {
            Some(address) => {
                let listener = bind(address).await?;
                let service = state.service.clone();
                Some(tokio::spawn(crate::grpc::serve(service, listener, when_stopped(stopped.clone()))))
            }
            None => None,
        };
        let http = crate::api::serve(state, listener, when_stopped(stopped)).await;
        let grpc = match grpc {
            Some(task) => task.await.map_err(|e| crate::Error::Internal(e.to_string()))?,
            None => Ok(()),
        };
        http.and(grpc)
    });
    // A pipeline still running on a blocking thread (its request was cut off by the drain's deadline) must not
    // hold the exit: dropping the runtime would wait for it.
    runtime.shutdown_timeout(RUNTIME_SHUTDOWN);
    served
}

/// How long the runtime waits for blocking work at exit, after the HTTP drain has ended.
const RUNTIME_SHUTDOWN: Duration = Duration::from_millis(500);

/// Resolves on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let interrupt = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => {}
        () = terminate => {}
    }
}

fn localize_once(scene: &Path, image: &Path, intrinsics: &[f64], axes: &str) -> Result<(), crate::Error> {
    let config = offline_config()?;
    let bytes = std::fs::read(scene).map_err(|e| crate::Error::io(scene, e))?;
    let model = SceneModel::from_onnx_bytes(&bytes, &config.inference)?;
    let image_bytes = std::fs::read(image).map_err(|e| crate::Error::io(image, e))?;
    let camera = camera_from(intrinsics)?;
    let options = LocalizeOptions { axes: AxisConvention::parse(axes)?, ..LocalizeOptions::default() };
    let name = scene.file_stem().and_then(|s| s.to_str()).unwrap_or("scene");
    let answer = crate::localize::localize(name, &model, &image_bytes, &camera, &options, &config.pipeline)?;
    println!("{}", serde_json::to_string_pretty(&answer).unwrap_or_default());
    Ok(())
}

/// The settings of `localize` and `eval`: the server's defaults under `ASCORE_*` variables (so the same
/// `ASCORE_INFERENCE_BACKEND`, thresholds and limits apply as in a served query).
fn offline_config() -> Result<ServeConfig, crate::Error> {
    let config = ServeConfig::from_raw(RawConfig::from_env(|key| std::env::var(key).ok())?)?;
    if config.inference.kind == BackendKind::Tract {
        crate::model::set_inference_threads(config.inference.threads);
    }
    Ok(config)
}

/// `--intrinsics fx,fy,cx,cy`, with the checks a served query gets (`service::input::camera`).
fn camera_from(intrinsics: &[f64]) -> Result<Camera, crate::Error> {
    let &[fx, fy, cx, cy] = intrinsics else {
        return Err(crate::Error::InvalidRequest("--intrinsics takes fx,fy,cx,cy".into()));
    };
    crate::service::input::camera(fx, fy, cx, cy, crate::geometry::BrownConrady::default())
}

fn write_file(path: &Path, text: &str) -> Result<(), crate::Error> {
    std::fs::write(path, text).map_err(|e| crate::Error::io(path, e))
}

struct EvalArgs {
    scene: PathBuf,
    dataset: PathBuf,
    split: String,
    frames: Option<String>,
    intrinsics: Option<Vec<f64>>,
    inclusive: bool,
    json: Option<PathBuf>,
    csv: Option<PathBuf>,
    plots: Option<PathBuf>,
    compare: Option<PathBuf>,
}

fn print_summary(title: &str, s: &crate::eval::Summary) {
    let cell = |v: Option<f64>| v.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into());
    println!(
        "{title:<9} {:>6} {:>9} {:>9} {:>8} {:>8} {:>9} {:>8} {:>8} {:>8} {:>8}",
        s.frames,
        cell(s.median_translation_cm),
        cell(s.median_rotation_deg),
        format!("{:.1}", s.pct_5cm_5deg),
        format!("{:.1}", s.pct_2cm_2deg),
        format!("{:.1}", s.pct_10cm_5deg),
        format!("{:.1}", s.pct_1cm_1deg),
        format!("{:.1}", s.pct_not_localized),
        cell(s.median_ms),
        cell(s.p95_ms),
    );
}

fn evaluate(args: EvalArgs) -> Result<(), crate::Error> {
    use crate::eval::{
        Split, Thresholds, compare, csv, evaluate_frame, open_dataset, parse_frame_list, select, summarise,
    };
    let camera = args.intrinsics.as_deref().map(camera_from).transpose()?;
    let split = match args.split.as_str() {
        "test" => Split::Test,
        "train" => Split::Train,
        "all" => Split::All,
        other => {
            return Err(crate::Error::InvalidRequest(format!(
                "--split {other:?}: expected test, train or all"
            )));
        }
    };
    let thresholds = if args.inclusive { Thresholds::Inclusive } else { Thresholds::Strict };
    let trainer_report = args
        .compare
        .as_deref()
        .map(|path| {
            let text = std::fs::read_to_string(path).map_err(|e| crate::Error::io(path, e))?;
            serde_json::from_str::<serde_json::Value>(&text)
                .map_err(|e| crate::Error::format(path, e.to_string()))
        })
        .transpose()?;
    let (layout, mut frames) = open_dataset(&args.dataset, split)?;
    if let Some(list) = args.frames.as_deref() {
        frames = select(frames, &parse_frame_list(list)?)?;
    }
    let config = offline_config()?;
    let bytes = std::fs::read(&args.scene).map_err(|e| crate::Error::io(&args.scene, e))?;
    let model = SceneModel::from_onnx_bytes(&bytes, &config.inference)?;
    let name = args.scene.file_stem().and_then(|s| s.to_str()).unwrap_or("scene").to_owned();
    eprintln!("{} frames ({layout} layout) of {}", frames.len(), args.dataset.display());
    let mut results = Vec::with_capacity(frames.len());
    let progress_in_place = std::io::stderr().is_terminal();
    for (k, frame) in frames.iter().enumerate() {
        let result = evaluate_frame(&name, &model, frame, camera.as_ref(), &config.pipeline);
        if let Some(error) = &result.error {
            eprintln!("\nskipped {}: {error}", frame.name);
        }
        results.push(result);
        // On a terminal one line rewritten in place; elsewhere (a log file) a line per tenth, no carriage returns.
        if progress_in_place {
            eprint!("\reval: {}/{} frames", k + 1, frames.len());
        } else if (k + 1) * 10 / frames.len() != k * 10 / frames.len() {
            eprintln!("eval: {}/{} frames", k + 1, frames.len());
        }
    }
    if progress_in_place {
        eprintln!();
    }
    let summary = summarise(&results, thresholds);
    println!(
        "{:<9} {:>6} {:>9} {:>9} {:>8} {:>8} {:>9} {:>8} {:>8} {:>8} {:>8}",
        "",
        "frames",
        "median cm",
        "deg",
        "5cm/5d %",
        "2cm/2d %",
        "10cm/5d %",
        "1cm/1d %",
        "lost %",
        "ms",
        "p95 ms"
    );
    print_summary("ascore", &summary);
    let comparison =
        trainer_report.as_ref().map(|report| compare(&results, report, thresholds)).transpose()?;
    if let Some(c) = &comparison {
        print_summary("ours", &c.ours);
        print_summary("trainer", &c.trainer);
        if let (Some(ours), Some(theirs)) = (c.our_median_ms, c.trainer_median_ms) {
            println!(
                "on the {} shared frames the served pipeline (decode to pose) takes {ours:.1} ms, the trainer's ONNX \
                 Runtime + PoseLib (inference + PnP only) {theirs:.1} ms: {:.2}x the trainer's time",
                c.frames,
                ours / theirs
            );
        }
    }
    println!("{} unreadable; {}", summary.unreadable, summary.definitions);
    if let Some(path) = &args.csv {
        write_file(path, &csv(&results))?;
    }
    if let Some(dir) = &args.plots {
        std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
        crate::eval::plots::positions_svg(&results, &dir.join("positions.svg"))?;
        crate::eval::plots::cumulative_svg(&results, &dir.join("cumulative.svg"))?;
    }
    if let Some(path) = &args.json {
        let report = serde_json::json!({
            "model": args.scene, "dataset": args.dataset, "layout": layout, "summary": summary,
            "comparison": comparison, "frames": results,
        });
        write_file(path, &(serde_json::to_string_pretty(&report).unwrap_or_default() + "\n"))?;
    }
    Ok(())
}

/// GET /healthz over a plain TCP connection (no HTTP client dependency in the binary), 5 s timeout.
fn health(address: &str) -> Result<(), crate::Error> {
    use std::io::{Read, Write};
    let io = |e| crate::Error::io(address, e);
    let socket: std::net::SocketAddr =
        address.parse().map_err(|e| crate::Error::InvalidRequest(format!("address {address:?}: {e}")))?;
    let timeout = Duration::from_secs(5);
    let mut stream = std::net::TcpStream::connect_timeout(&socket, timeout).map_err(io)?;
    stream.set_read_timeout(Some(timeout)).map_err(io)?;
    write!(stream, "GET /healthz HTTP/1.1\r\nhost: {address}\r\nconnection: close\r\n\r\n").map_err(io)?;
    let mut answer = String::new();
    stream.read_to_string(&mut answer).map_err(io)?;
    match answer.split_whitespace().nth(1) {
        Some("200") => Ok(()),
        status => Err(crate::Error::Internal(format!("/healthz answered {status:?}"))),
    }
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> ExitCode {
    match cli.command {
        Command::Serve { config, listen, grpc_listen, scenes, workers, backend } => report(serve(
            config,
            RawConfig {
                listen,
                grpc_listen,
                scenes,
                workers,
                inference_backend: backend,
                ..RawConfig::default()
            },
        )),
        Command::Localize { scene, image, intrinsics, axes } => {
            report(localize_once(&scene, &image, &intrinsics, &axes))
        }
        Command::Eval { scene, dataset, split, frames, intrinsics, inclusive, json, csv, plots, compare } => {
            report(evaluate(EvalArgs {
                scene,
                dataset,
                split,
                frames,
                intrinsics,
                inclusive,
                json,
                csv,
                plots,
                compare,
            }))
        }
        Command::Health { address } => report(health(&address)),
        Command::Openapi => {
            print!("{}", crate::api::openapi::spec_json());
            ExitCode::SUCCESS
        }
        Command::Bench {
            bench:
                BenchCommand::Inference {
                    model,
                    backend,
                    runs,
                    warmup,
                    threads,
                    concurrency,
                    image,
                    ort_library,
                    profile,
                },
        } => report((|| {
            let config = crate::bench::inference::InferenceBenchConfig {
                model,
                backend: BackendOptions {
                    kind: BackendKind::parse(&backend)?,
                    threads,
                    ort_library,
                    ..BackendOptions::default()
                },
                runs,
                warmup,
                concurrency,
                image,
                profile,
            };
            let result = crate::bench::inference::run(&config)?;
            println!("{}", serde_json::to_string(&result).unwrap_or_default());
            Ok(())
        })()),
        Command::Bench {
            bench: BenchCommand::Pnp { cases, out, methods, sets, limit, threshold_px, time_budget_ms, seed },
        } => {
            let mut parsed = Vec::new();
            for name in &methods {
                match BenchMethod::parse(name) {
                    Some(m) => parsed.push(m),
                    None => {
                        eprintln!("error: unknown method {name:?} (expected ascore or ascore_dsacstar)");
                        return ExitCode::from(2);
                    }
                }
            }
            let config = PnpBenchConfig {
                cases,
                out,
                methods: parsed,
                sets,
                limit,
                threshold_px,
                time_budget: time_budget_ms.map(Duration::from_millis),
                seed,
            };
            report(crate::bench::pnp::run(&config).map(|rows| {
                eprintln!("wrote {rows} rows to {}", config.out.display());
            }))
        }
    }
}
