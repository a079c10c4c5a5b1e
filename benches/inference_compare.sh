#!/usr/bin/env bash
# Inference speed, tract vs ONNX Runtime (issue 6): builds `ascore` with the `ort` feature, exports the paper's lite
# and big models (seeded random weights) at 240x320 and 480x640 with the trainer, and runs
# benches/inference_compare.py on those and the demo scene. Usage: bash benches/inference_compare.sh [--rounds N]
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/ascore/target}"
venv="${ASCORE_VENV:-$HOME/.cache/ascore/venv}"
models="${ASCORE_BENCH_MODELS:-$HOME/.cache/ascore/bench-models}"
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  ORT_DYLIB_PATH="$(ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)"
  export ORT_DYLIB_PATH
fi
cargo build --locked --release --features ort --bin ascore
"$venv/bin/python" benches/export_bench_models.py "$models"
"$venv/bin/python" benches/inference_compare.py --ascore "$CARGO_TARGET_DIR/release/ascore" --profile \
  --json "${ASCORE_BENCH_JSON:-/tmp/inference_compare.json}" "$@" \
  --models models/redkitchen.onnx "$models"/lite-240x320.onnx "$models"/lite-480x640.onnx \
  "$models"/big-240x320.onnx "$models"/big-480x640.onnx
