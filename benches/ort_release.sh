# Sourced by the benches that time the server's backends (lookup_curve.sh, mapping_curve.sh): the shared target and
# venv, ORT_DYLIB_PATH at the trainer's onnxruntime wheel, and a release `ascore` linked with --features ort.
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
