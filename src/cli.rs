//! The command line: `ascore bench pnp ...`. Parses arguments, calls one library function per subcommand and
//! turns its error into a message and an exit code.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};

use crate::bench::pnp::{BenchMethod, PnpBenchConfig};

/// A-SCoRe visual localization.
#[derive(Debug, Parser)]
#[command(name = "ascore", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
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

/// Runs the parsed command line.
pub fn run(cli: Cli) -> ExitCode {
    match cli.command {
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
            match crate::bench::pnp::run(&config) {
                Ok(rows) => {
                    eprintln!("wrote {rows} rows to {}", config.out.display());
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("error[{}]: {e}", e.code());
                    ExitCode::FAILURE
                }
            }
        }
    }
}
