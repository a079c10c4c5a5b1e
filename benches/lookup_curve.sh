#!/usr/bin/env bash
# Lookup scenes (issue 22): accuracy against map size and query time (benches/lookup_curve.py), on one machine in
# one run. Builds `ascore` (release, --features ort) and points ORT_DYLIB_PATH at the trainer's onnxruntime wheel.
# Usage: bash benches/lookup_curve.sh [--only default,k4,...]   (outputs in target/bench/lookup/)
set -euo pipefail
cd "$(dirname "$0")/.."
source benches/ort_release.sh
"$venv/bin/python" benches/lookup_curve.py --ascore "$CARGO_TARGET_DIR/release/ascore" \
  --out "${ASCORE_BENCH_OUT:-target/bench/lookup}" "$@"
