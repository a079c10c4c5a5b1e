#!/usr/bin/env bash
# The README's two commands on a fresh clone with empty caches, timed, with the peak disk (issue 20):
#   bash benches/fresh_clone.sh [WORK_DIR]     (default /tmp/ascore-fresh; about 40 minutes on 2 cores)
# A new HOME gives an empty venv and build cache; the toolchain (RUSTUP_HOME), the crates already downloaded
# (CARGO_HOME) and pyenv's Python stay the machine's. Clones this checkout's HEAD next to a link to its ../shared,
# runs `cargo run --release -- serve` until it answers one localize query, stops it, runs `bash tests/run.sh`, and
# prints both times, the peak of the clone plus HOME (sampled every 15 s) and what `git status` says after.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="${1:-/tmp/ascore-fresh}"
rm -rf "$work" && mkdir -p "$work/home"
git clone -q "$repo" "$work/ascore"
ln -s "$(cd "$repo/../shared" && pwd)" "$work/shared"
export RUSTUP_HOME="${RUSTUP_HOME:-$HOME/.rustup}" CARGO_HOME="${CARGO_HOME:-$HOME/.cargo}"
export PYENV_ROOT="${PYENV_ROOT:-$HOME/.pyenv}" HOME="$work/home"
cd "$work/ascore"
(while true; do du -sxb "$work/home" "$work/ascore" 2>/dev/null | awk '{s += $1} END {print s}' >>"$work/du.log"; sleep 15; done) &
sampler=$!
trap 'kill $sampler 2>/dev/null || true' EXIT
started=$(date +%s)
cargo run --release -- serve >"$work/serve.log" 2>&1 &
server=$!
until curl -sf -F image=@../shared/data/7scenes-redkitchen/frames/frame-000460.color.jpg -F fx=525 -F fy=525 \
    -F cx=320 -F cy=240 http://127.0.0.1:8080/v1/scenes/redkitchen/localize >"$work/answer.json"; do
  kill -0 $server 2>/dev/null || { echo "serve stopped: see $work/serve.log"; exit 1; }
  sleep 2
done
answered=$(date +%s)
kill $server && wait $server 2>/dev/null || true
bash tests/run.sh >"$work/tests.log" 2>&1 || { echo "tests failed: see $work/tests.log"; exit 1; }
finished=$(date +%s)
echo "first command: $((answered - started)) s until it answered a query"
echo "second command: $((finished - answered)) s"
echo "peak disk: $(sort -g "$work/du.log" | tail -1 | awk '{printf "%.1f GB", $1 / 1e9}')"
grep -E "^== |Finished" "$work/tests.log"
echo "git status after both: $(git status --porcelain | wc -l) changed files"
