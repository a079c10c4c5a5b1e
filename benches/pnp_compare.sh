#!/usr/bin/env bash
# The pose-solver benchmark of BENCHMARKS.md in one run, on one machine, single thread: makes the
# pnp-case-v1 cases with shared/bench/pnp/make_cases.py, solves them with `ascore bench pnp` and with the
# peers (shared/bench/pnp/bench_peers.py: PoseLib, OpenCV USAC, pycolmap), then prints the merged table and
# the ratios against the peers measured in the same run (benches/pnp_ratios.py).
#
# Usage: benches/pnp_compare.sh NAME [make_cases.py arguments...]
#   NAME names the output folder target/bench/pnp-NAME (cases, JSON lines, tables).
# Environment:
#   ASCORE_SHARED     the shared folder (default: ../shared beside the repository)
#   ASCORE_BENCH_VENV a virtual environment for the peers (default: ~/.cache/ascore/bench-venv; created and
#                     filled from PyPI when missing)
#   PEERS             peer methods for bench_peers.py (default: cv_usac,poselib,colmap)
#   PEER_LIMIT        cases per (set, ratio) for the peers and for ascore alike (default: all)
set -euo pipefail
cd "$(dirname "$0")/.."
name="${1:?usage: benches/pnp_compare.sh NAME [make_cases.py arguments...]}"
shift
shared="${ASCORE_SHARED:-$(cd .. && pwd)/shared}"
venv="${ASCORE_BENCH_VENV:-$HOME/.cache/ascore/bench-venv}"
peers="${PEERS:-cv_usac,poselib,colmap}"
limit="${PEER_LIMIT:-0}"
out="target/bench/pnp-$name"
mkdir -p "$out"

if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet numpy opencv-python-headless poselib pycolmap
fi
py="$venv/bin/python"

echo "== machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "== cases: make_cases.py $*"
rm -rf "$out/cases"
"$py" "$shared/bench/pnp/make_cases.py" --out "$out/cases" "$@"

echo "== ascore"
cargo build --release --locked --quiet
./target/release/ascore bench pnp --cases "$out/cases" --out "$out/ours.jsonl" \
  --methods ascore,ascore_dsacstar --limit "$limit"

echo "== peers: $peers"
"$py" "$shared/bench/pnp/bench_peers.py" --cases "$out/cases" --methods "$peers" --limit "$limit" \
  --jsonl "$out/peers.jsonl" > /dev/null

(cd "$shared/bench/pnp" && "$py" tables.py "$OLDPWD/$out/ours.jsonl" "$OLDPWD/$out/peers.jsonl") | tee "$out/table.md"
"$py" benches/pnp_ratios.py "$out/ours.jsonl" "$out/peers.jsonl" | tee "$out/ratios.md"
