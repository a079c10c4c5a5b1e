#!/usr/bin/env bash
# The load benchmark of issue 4 in one run, on one machine: builds the release binary, runs
# `cargo bench --bench load` (in-process inference and pipeline, the `ascore serve` child process over HTTP with
# one client and with concurrent clients, the server's memory; see benches/load.rs), then the trainer's Python
# pipeline (`ascore-train evaluate`: ONNX Runtime + PoseLib) on the same model file and the same frames, and
# prints the comparison (benches/load_compare.py).
#
# Usage: benches/load_compare.sh [NAME] [benches/load.rs arguments...]
#   NAME names the output folder target/bench/load-NAME (default: default); the bench's own arguments follow
#   (--frames N, --concurrency N, --requests-per-client N, --workers N; --model and --json are set here).
# Environment:
#   MODEL             the scene model (default: models/redkitchen.onnx); copied to the output folder first, so
#                     that both sides read the same bytes even if the file is replaced during the run
#   ASCORE_SHARED     the shared folder (default: ../shared beside the repository)
#   ASCORE_VENV       the trainer's virtual environment with ascore-train (default: ~/.cache/ascore/venv, made
#                     by tests/run.sh)
#   PY_THREADS        ONNX Runtime intra-op threads for the Python side (default 1, as tract in the server)
#   CARGO_TARGET_DIR  build outputs (default: ~/.cache/ascore/target)
set -euo pipefail
cd "$(dirname "$0")/.."
name="${1:-default}"
shift || true
shared="${ASCORE_SHARED:-$(cd .. && pwd)/shared}"
venv="${ASCORE_VENV:-$HOME/.cache/ascore/venv}"
model="${MODEL:-models/redkitchen.onnx}"
py_threads="${PY_THREADS:-1}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/ascore/target}"
out="target/bench/load-$name"
mkdir -p "$out"

if [ ! -x "$venv/bin/ascore-train" ]; then
  echo "error: $venv/bin/ascore-train is missing; run tests/run.sh once (it installs the trainer)" >&2
  exit 1
fi
py="$venv/bin/python"
cp "$model" "$out/model.onnx"

echo "== machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "== model: $model ($(sha256sum "$out/model.onnx" | cut -c1-16)...), copied to $out/model.onnx"

echo "== ascore: cargo build --release, cargo bench --bench load"
cargo build --release --locked --quiet
ASCORE_BIN="${ASCORE_BIN:-$CARGO_TARGET_DIR/release/ascore}" \
  cargo bench --locked --quiet --bench load -- --model "$out/model.onnx" --json "$out/load.json" "$@" \
  | tee "$out/load.md"

frames="$("$py" -c 'import json, sys; print(",".join(str(i) for i in json.load(open(sys.argv[1]))["frames"]))' \
  "$out/load.json")"
echo "== python: ascore-train evaluate (ONNX Runtime + PoseLib, $py_threads thread(s)) on the same frames"
"$venv/bin/ascore-train" evaluate --model "$out/model.onnx" --dataset "$shared/data/7scenes-redkitchen" \
  --frames "$frames" --threads "$py_threads" --json "$out/python.json" > /dev/null

"$py" benches/load_compare.py "$out/load.json" "$out/python.json" | tee "$out/compare.md"
