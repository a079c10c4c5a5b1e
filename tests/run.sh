#!/usr/bin/env bash
# The project's whole test suite; README's test command and what CI runs (.ci/run).
# Formatting and lints first (cheap), then every Rust test (unit, property, integration).
set -euo pipefail
cd "$(dirname "$0")/.."

# One build for the README's two commands: `cargo run --release -- serve` builds into ./target, and so does this
# script (the release binary is the same build). Where ./target does not exist yet (a fresh clone, as CI's every
# run) it becomes a link to ~/.cache/ascore/target, so that build outputs outlive the clone (a clean build of the
# dependencies is the slowest step) and either command reuses them. Override with CARGO_TARGET_DIR.
if [ -z "${CARGO_TARGET_DIR:-}" ]; then
  if [ ! -e target ] && [ ! -L target ]; then
    mkdir -p "$HOME/.cache/ascore/target"
    ln -s "$HOME/.cache/ascore/target" target
  fi
  export CARGO_TARGET_DIR="$PWD/target"
fi
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"

# Python tooling (ruff now; pytest and the trainer later) lives in a virtual environment that this script
# creates on first use and reuses afterwards.
venv="${ASCORE_VENV:-$HOME/.cache/ascore/venv}"
if [ ! -x "$venv/bin/ruff" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet ruff
fi
# The trainer (training/, editable) and its test dependencies, reinstalled only when its pyproject.toml or this
# checkout's path changes (CI clones elsewhere): the stamp holds both. The first install takes minutes (torch from
# PyPI is the CUDA build, 5.5 GiB); a reinstall with the dependencies present takes seconds.
trainer_stamp="$venv/.ascore-training-stamp"
trainer_hash="$(sha256sum training/pyproject.toml | cut -d' ' -f1) $PWD"
if [ ! -f "$trainer_stamp" ] || [ "$(cat "$trainer_stamp")" != "$trainer_hash" ] \
    || ! "$venv/bin/python" -c "import ascore_train" 2>/dev/null; then
  "$venv/bin/pip" install --quiet -e "training[test]"
  echo "$trainer_hash" >"$trainer_stamp"
fi
# The ONNX Runtime backend's tests (cargo feature `ort`) load the library inside the trainer's onnxruntime wheel.
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  ORT_DYLIB_PATH="$(ls "$venv"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* | head -n 1)"
  export ORT_DYLIB_PATH
fi
echo "== ruff"
"$venv/bin/ruff" check --line-length 120 benches tests
"$venv/bin/ruff" format --check --line-length 120 benches tests
"$venv/bin/ruff" check --line-length 120 training
"$venv/bin/ruff" format --check --line-length 120 training
echo "== pytest (training)"
"$venv/bin/python" -m pytest -q training/tests

# The trainer the capture-job tests run as the server's jobs_trainer (tests/capture_jobs.rs, issue 17).
export ASCORE_TRAINER="$venv/bin/ascore-train"

echo "== encoder scenes for the Rust tests (ascore-train map: lookup, issue 22; regression, issue 12)"
# Built from the shared frames and encoder on every run (about three minutes): the encoder's weights are not
# committed, so neither is a scene that embeds them. tests/encoder_scenes.rs reads these files.
lookup_dir="$CARGO_TARGET_DIR/ascore-test-scenes"
mkdir -p "$lookup_dir"
export ASCORE_LOOKUP_SCENE="$lookup_dir/redkitchen-lookup.onnx"
export ASCORE_LOOKUP_TRAINER_EVAL="$lookup_dir/redkitchen-lookup.trainer-eval.json"
"$venv/bin/ascore-train" map --method lookup --dataset ../shared/data/7scenes-redkitchen --split all \
  --frames 0-59,200-259,400-459,600-659,800-859 --encoder ../shared/pretrained/alike/alike-n.pth \
  --out "$ASCORE_LOOKUP_SCENE" --threads 2
"$venv/bin/ascore-train" evaluate --model "$ASCORE_LOOKUP_SCENE" --dataset ../shared/data/7scenes-redkitchen \
  --split all --frames 60-67,260-267,460-467,660-667,860-867 --json "$ASCORE_LOOKUP_TRAINER_EVAL" --threads 2 \
  >/dev/null
# The regression scene: 120 mapping frames (0-39, 400-439, 800-839), 500 steps, evaluated by map itself on the
# held-out 60-79, 460-479, 860-879 (--json); --min-accuracy 0 because a test build is not a product build (it places
# them at about 38 cm). A step count, not --minutes: a time budget gives a slower CPU a worse scene (CI's was
# 36 cm with 2 minutes), a step count the same training everywhere (3.5 minutes on one AVX2 core).
# One torch thread: two threads on a CPU that other work shares wait in OpenMP (1 s per step instead of 0.1).
export ASCORE_FROZEN_SCENE="$lookup_dir/redkitchen-frozen.onnx"
export ASCORE_FROZEN_TRAINER_EVAL="$lookup_dir/redkitchen-frozen.trainer-eval.json"
"$venv/bin/ascore-train" map --dataset ../shared/data/7scenes-redkitchen --frames 0-99,400-499,800-899 \
  --holdout 60-79,460-479,860-879 --holdout-gap 20 --encoder ../shared/pretrained/alike/alike-n.pth \
  --iterations 500 --draws 4 --min-accuracy 0 --out "$ASCORE_FROZEN_SCENE" --json "$ASCORE_FROZEN_TRAINER_EVAL" \
  --threads 1

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
cargo clippy --locked --all-targets --features ort -- -D warnings
echo "== cargo bench (smoke run of benches/solver.rs: prints timings, asserts nothing)"
cargo test --locked --features ort --benches
echo "== cargo test (with the ONNX Runtime backend)"
cargo test --locked --features ort --lib --bins --tests
echo "== cargo build --release (the Dockerfile's build step)"
cargo build --locked --release --bin ascore

# Debian's prometheus, chromium, buildah and debootstrap for the checks below, installed here when missing (a package
# registry is the one network CI has), and Playwright (PyPI) to drive chromium; Playwright's own browser download is
# never used.
missing=""
command -v prometheus >/dev/null || missing="$missing prometheus"
command -v chromium >/dev/null || missing="$missing chromium"
command -v buildah >/dev/null || missing="$missing buildah"
command -v debootstrap >/dev/null || missing="$missing debootstrap"
command -v node >/dev/null || missing="$missing nodejs"
command -v npm >/dev/null || missing="$missing npm"
if [ -n "$missing" ]; then
  sudo_="$( [ "$(id -u)" = 0 ] || echo sudo )"
  $sudo_ apt-get -qq update
  # shellcheck disable=SC2086 # the package names are meant to split
  DEBIAN_FRONTEND=noninteractive $sudo_ apt-get -qq install -y --no-install-recommends $missing >/dev/null
fi
# Playwright drives chromium; grpcio and its tools are the gRPC client that is not ours (stubs generated from proto/);
# kubernetes-validate holds the Kubernetes schemas.
if ! "$venv/bin/python" -c "import playwright.sync_api, grpc_tools, grpc_health, grpc_reflection, grpc_status" \
    2>/dev/null || ! "$venv/bin/pip" show kubernetes-validate 2>/dev/null | grep -qx "Version: 1.37.0"; then
  "$venv/bin/pip" install --quiet "playwright==1.66.0" "grpcio==1.86.1" "grpcio-tools==1.86.0" \
    "grpcio-health-checking==1.86.0" "grpcio-reflection==1.85.5" "grpcio-status==1.86.0" \
    "kubernetes-validate==1.37.0"
fi
# prometheus-operator's ServiceMonitor schema (npm, the versions of tests/npm/package-lock.json), kept outside the
# clone and reinstalled when the lock file changes.
npm_dir="$HOME/.cache/ascore/npm"
node_modules="$npm_dir/node_modules"
if [ ! -d "$node_modules" ] || ! cmp -s tests/npm/package-lock.json "$npm_dir/package-lock.json"; then
  mkdir -p "$npm_dir"
  cp tests/npm/package.json tests/npm/package-lock.json "$npm_dir/"
  npm ci --silent --no-audit --no-fund --prefix "$npm_dir"
fi

echo "== gRPC from grpcio, a client that is not ours (issue 13)"
"$venv/bin/python" tests/grpc_check.py --ascore "$CARGO_TARGET_DIR/release/ascore"

echo "== the Grafana dashboard against a real Prometheus (issue 14)"
"$venv/bin/python" tests/prometheus_check.py --ascore "$CARGO_TARGET_DIR/release/ascore" \
  --prometheus "$(command -v prometheus)"

echo "== the built-in status page in headless Chromium (issue 14); screenshot in target/ascore-test-artifacts"
"$venv/bin/python" tests/browser_check.py --ascore "$CARGO_TARGET_DIR/release/ascore" \
  --chromium "$(command -v chromium)" --out "$CARGO_TARGET_DIR/ascore-test-artifacts"

echo "== the Kubernetes manifests: schemas, consistency, and the container's settings run (issue 15)"
"$venv/bin/python" tests/kubernetes_check.py --ascore "$CARGO_TARGET_DIR/release/ascore" --node-modules "$node_modules"

echo "== the container image: Dockerfile drift, then built with buildah and run (issue 19)"
# Root for buildah's chroot isolation and the network namespace the image runs in; the base image and the image
# store are cached outside the clone. Exit 3: buildah cannot run on this machine (printed), the drift check passed.
as_root="$( [ "$(id -u)" = 0 ] || echo sudo )"
status=0
$as_root "$venv/bin/python" tests/container_check.py --ascore "$CARGO_TARGET_DIR/release/ascore" \
  --cache "$HOME/.cache/ascore/container" || status=$?
if [ "$status" = 3 ]; then
  echo "container image check skipped (reason above)"
elif [ "$status" != 0 ]; then
  exit "$status"
fi
