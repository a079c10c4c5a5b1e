#!/usr/bin/env bash
# Lookup scenes (issue 22): accuracy against map size and query time (benches/lookup_curve.py), on one machine in
# one run. Builds `ascore` (release, --features ort) and points ORT_DYLIB_PATH at the trainer's onnxruntime wheel.
# Usage: bash benches/lookup_curve.sh [--only default,k4,...]   (outputs in target/bench/lookup/)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/ascore/target}"
venv="${ASCORE_VENV:-$HOME/.cache/ascore/venv}"
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  ORT_DYLIB_PATH="$(ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)"
  export ORT_DYLIB_PATH
fi
# target/release/ascore is whichever feature set was linked last (tests/run.sh builds it without `ort`), and cargo
# does not copy a fresh build over it again: touching the binary's root forces the link of this feature set.
touch src/main.rs
cargo build --locked --release --features ort --bin ascore
"$venv/bin/python" benches/lookup_curve.py --ascore "$CARGO_TARGET_DIR/release/ascore" \
  --out "${ASCORE_BENCH_OUT:-target/bench/lookup}" "$@"
