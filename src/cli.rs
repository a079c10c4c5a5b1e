//! The command line: `ascore serve`, `ascore localize`, `ascore openapi`, `ascore bench pnp`. Parses arguments,
//! calls one library function per subcommand and turns its error into `error[code]: message` and an exit code.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};

use crate::api::AppState;
use crate::bench::pnp::{BenchMethod, PnpBenchConfig};
use crate::config::{RawConfig, ServeConfig};
use crate::geometry::Camera;
use crate::localize::{AxisConvention, LocalizeOptions};
use crate::model::SceneModel;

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
        /// Listen address, ADDR:PORT (default 127.0.0.1:8080).
        #[arg(long)]
        listen: Option<String>,
        /// Scene directory (default models/).
        #[arg(long)]
        scenes: Option<PathBuf>,
        /// Concurrent pipeline runs (default: CPU cores).
        #[arg(long)]
        workers: Option<usize>,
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
        #[arg(long, value_delimiter = ',', num_args = 4)]
        intrinsics: Vec<f64>,
        /// Camera axes of the answer: opencv, opengl or arkit.
        #[arg(long, default_value = "opencv")]
        axes: String,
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
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

fn serve(config_file: Option<PathBuf>, flags: RawConfig) -> Result<(), crate::Error> {
    init_tracing();
    let file = config_file.as_deref().map(RawConfig::from_file).transpose()?.unwrap_or_default();
    let env = RawConfig::from_env(|key| std::env::var(key).ok())?;
    let config = ServeConfig::from_raw(file.overridden_by(env).overridden_by(flags))?;
    let listen = config.listen;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| crate::Error::Internal(format!("cannot start the async runtime: {e}")))?;
    runtime.block_on(async move {
        let state = tokio::task::spawn_blocking(move || AppState::open(config))
            .await
            .map_err(|e| crate::Error::Internal(e.to_string()))??;
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .map_err(|e| crate::Error::io(listen.to_string(), e))?;
        crate::api::serve(state, listener, shutdown_signal()).await
    })
}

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
    let bytes = std::fs::read(scene).map_err(|e| crate::Error::io(scene, e))?;
    let model = SceneModel::from_onnx_bytes(&bytes)?;
    let image_bytes = std::fs::read(image).map_err(|e| crate::Error::io(image, e))?;
    let &[fx, fy, cx, cy] = intrinsics else {
        return Err(crate::Error::InvalidRequest("--intrinsics takes fx,fy,cx,cy".into()));
    };
    let camera = Camera::pinhole(fx, fy, cx, cy)?;
    let options = LocalizeOptions { axes: AxisConvention::parse(axes)?, ..LocalizeOptions::default() };
    let config = ServeConfig::from_raw(RawConfig::default())?;
    let name = scene.file_stem().and_then(|s| s.to_str()).unwrap_or("scene");
    let answer = crate::localize::localize(name, &model, &image_bytes, &camera, &options, &config.pipeline)?;
    println!("{}", serde_json::to_string_pretty(&answer).unwrap_or_default());
    Ok(())
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> ExitCode {
    match cli.command {
        Command::Serve { config, listen, scenes, workers } => {
            report(serve(config, RawConfig { listen, scenes, workers, ..RawConfig::default() }))
        }
        Command::Localize { scene, image, intrinsics, axes } => {
            report(localize_once(&scene, &image, &intrinsics, &axes))
        }
        Command::Openapi => {
            print!("{}", crate::api::openapi::spec_json());
            ExitCode::SUCCESS
        }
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
