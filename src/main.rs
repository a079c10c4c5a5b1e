//! The `ascore` binary: parses the command line and hands over to [`ascore::cli`].

use clap::Parser;

fn main() -> std::process::ExitCode {
    ascore::cli::run(ascore::cli::Cli::parse())
}
