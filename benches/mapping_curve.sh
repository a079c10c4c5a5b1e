#!/usr/bin/env bash
# Mapping (issue 12): held-out accuracy against CPU minutes for the frozen-encoder recipe, next to the from-scratch
# recipe's earlier runs, and the query-time cost (benches/mapping_curve.py). About 70 minutes on 2 cores (two maps
# at a time, one thread each). Builds `ascore` (release, --features ort) and points ORT_DYLIB_PATH at the trainer's
# onnxruntime wheel.
# Usage: bash benches/mapping_curve.sh [--only n5,n15,...]   (outputs in target/bench/mapping/)
set -euo pipefail
cd "$(dirname "$0")/.."
source benches/ort_release.sh
"$venv/bin/python" benches/mapping_curve.py --ascore "$CARGO_TARGET_DIR/release/ascore" \
  --out "${ASCORE_BENCH_OUT:-target/bench/mapping}" "$@"
