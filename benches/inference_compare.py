"""Times tract (`ascore bench inference --backend tract`), the server's ONNX Runtime backend (`--backend ort`) and
Python ONNX Runtime (the peer: the library and version the trainer uses) on the same exported models, interleaved
round by round so that the machine's speed changes hit all three alike, and prints the ratios.

    python benches/inference_compare.py --ascore target/release/ascore --models a.onnx b.onnx [--rounds 3]

Settings per model: `single` (one query, one thread), `server` (as many concurrent queries as cores, one thread
each: the server's default), `threads` (one query using every core). The ratio of a round is backend time / Python
ONNX Runtime time in that round; the table shows the median over rounds. `--profile` also prints tract's and ONNX
Runtime's time per node kind for the first model (one thread).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


def synthetic_input(shape: tuple[int, ...]) -> np.ndarray:
    """The same fixed pseudo-random image as `ascore bench inference` (xorshift32, seed 0x9E3779B9)."""
    n = int(np.prod(shape))
    out = np.empty(n, dtype=np.float32)
    state = 0x9E3779B9
    for i in range(n):
        state ^= (state << 13) & 0xFFFFFFFF
        state ^= state >> 17
        state ^= (state << 5) & 0xFFFFFFFF
        out[i] = (state >> 8) / float(1 << 23) - 1.0
    return out.reshape(shape)


def python_ort(path: str, threads: int, concurrency: int, runs: int, warmup: int, image: np.ndarray) -> dict:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(path, sess_options=options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    times: list[float] = []
    lock = threading.Lock()
    barrier = threading.Barrier(concurrency)

    def client() -> None:
        for _ in range(warmup):
            session.run(None, {name: image})
        barrier.wait()
        mine = []
        for _ in range(runs):
            start = time.perf_counter()
            session.run(None, {name: image})
            mine.append((time.perf_counter() - start) * 1e3)
        with lock:
            times.extend(mine)

    start = time.perf_counter()
    workers = [threading.Thread(target=client) for _ in range(concurrency)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    window = time.perf_counter() - start
    return {"median_ms": statistics.median(times), "throughput_per_s": len(times) / window}


def rust(ascore: str, path: str, backend: str, threads: int, concurrency: int, runs: int, warmup: int) -> dict:
    command = [ascore, "bench", "inference", "--model", path, "--backend", backend, "--threads", str(threads)]
    command += ["--concurrency", str(concurrency), "--runs", str(runs), "--warmup", str(warmup)]
    out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def ort_profile(path: str, image: np.ndarray) -> list[tuple[str, float]]:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.enable_profiling = True
    options.profile_file_prefix = str(Path(tempfile.mkdtemp()) / "ort_profile")
    session = ort.InferenceSession(path, sess_options=options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    for _ in range(10):
        session.run(None, {name: image})
    trace_path = Path(session.end_profiling())
    trace = json.loads(trace_path.read_text())
    shutil.rmtree(trace_path.parent, ignore_errors=True)
    by_op: dict[str, float] = {}
    for event in trace:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            op = event["args"].get("op_name", "?")
            by_op[op] = by_op.get(op, 0.0) + event["dur"] / 1e3 / 10
    return sorted(by_op.items(), key=lambda kv: -kv[1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--ascore", required=True, help="an ascore binary built with --features ort")
    parser.add_argument("--models", nargs="+", required=True)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", help="write every measurement here")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    settings = [("single", 1, 1), ("server", 1, cores), ("threads", cores, 1)]
    rows = []
    for path in args.models:
        session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        shape = tuple(session.get_inputs()[0].shape)
        image = synthetic_input(shape)
        # Enough runs for a stable median in a few seconds of tract time per round.
        probe = rust(args.ascore, path, "tract", 1, 1, 1, 0)["median_ms"]
        runs = max(2, min(20, int(3000 / probe)))
        for setting, threads, concurrency in settings:
            per_round = []
            for _ in range(args.rounds):
                result = {"tract": rust(args.ascore, path, "tract", threads, concurrency, runs, 1)}
                result["ort"] = rust(args.ascore, path, "ort", threads, concurrency, runs, 1)
                result["python_ort"] = python_ort(path, threads, concurrency, runs, 1, image)
                per_round.append(result)
            row = {"model": Path(path).name, "input": list(shape[2:]), "setting": setting, "threads": threads}
            row["concurrency"] = concurrency
            for backend in ("tract", "ort", "python_ort"):
                row[f"{backend}_ms"] = statistics.median(r[backend]["median_ms"] for r in per_round)
                row[f"{backend}_per_s"] = statistics.median(r[backend]["throughput_per_s"] for r in per_round)
            for backend in ("tract", "ort"):
                row[f"{backend}_ratio"] = statistics.median(
                    r[backend]["median_ms"] / r["python_ort"]["median_ms"] for r in per_round
                )
            row["runs_per_round"], row["rounds"] = runs, args.rounds
            rows.append(row)
            print(
                f"{row['model']:<22} {setting:<7} t{threads} c{concurrency}  tract {row['tract_ms']:8.1f} ms  "
                f"ort {row['ort_ms']:8.1f} ms  python ort {row['python_ort_ms']:8.1f} ms  "
                f"tract/ort_py {row['tract_ratio']:.2f}x  ort/ort_py {row['ort_ratio']:.3f}x",
                flush=True,
            )
    if args.profile:
        path = args.models[0]
        shape = tuple(ort.InferenceSession(path, providers=["CPUExecutionProvider"]).get_inputs()[0].shape)
        command = [args.ascore, "bench", "inference", "--model", path, "--runs", "10", "--profile"]
        tract = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout)
        print(f"\nper operator kind, {Path(path).name}, one thread, ms per inference")
        print("tract:", ", ".join(f"{p['op']} {p['total_ms']:.1f}" for p in tract["profile"]["ops"][:8]))
        print("ONNX Runtime:", ", ".join(f"{op} {ms:.1f}" for op, ms in ort_profile(path, synthetic_input(shape))[:8]))
        print("tract's slowest nodes:")
        for node in tract["profile"]["slowest"][:10]:
            print(f"  {node['ms']:6.2f} ms  {node['op']:<14} {node['name']}  {node['output'][:40]}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
