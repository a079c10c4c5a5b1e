#!/usr/bin/env bash
# The project's whole test suite; README's test command and what CI runs (.ci/run).
# Formatting and lints first (cheap), then every Rust test (unit, property, integration).
set -euo pipefail
cd "$(dirname "$0")/.."

# Build outputs outside the clone survive between CI runs on the same machine (a clean build of the
# dependencies is the slowest step); override with CARGO_TARGET_DIR.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/ascore/target}"
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"

# Python tooling (ruff now; pytest and the trainer later) lives in a virtual environment that this script
# creates on first use and reuses afterwards.
venv="${ASCORE_VENV:-$HOME/.cache/ascore/venv}"
if [ ! -x "$venv/bin/ruff" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet ruff
fi
echo "== ruff"
"$venv/bin/ruff" check --line-length 120 benches
"$venv/bin/ruff" format --check --line-length 120 benches

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
cargo clippy --locked --all-targets -- -D warnings
echo "== cargo test"
cargo test --locked --all-targets
