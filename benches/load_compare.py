#!/usr/bin/env python3
"""ascore's load benchmark next to the trainer's Python pipeline, measured in the same run (benches/load_compare.sh).

Usage: python3 benches/load_compare.py load.json python.json

load.json is written by `cargo bench --bench load -- --json` (benches/load.rs); python.json by `ascore-train
evaluate` (training/src/ascore_train/evaluate.py) on the same model and frames. Python's time per frame is its
`inference_ms` (ONNX Runtime) plus `pnp_ms` (poselib.estimate_absolute_pose); its image read, grayscale and resize
(PIL) are not timed there, while ascore's in-process pipeline includes decode and preprocess and the HTTP time
includes everything from the request to the last byte of the answer. Percentiles interpolate linearly (numpy's
default), as load.rs does.
"""

import json
import sys


def percentile(values, p):
    ordered = sorted(values)
    if not ordered:
        return None
    position = p * (len(ordered) - 1)
    lo, hi = int(position // 1), min(int(position // 1) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (position - lo)


def fmt(value, digits=1):
    return "-" if value is None else f"{value:.{digits}f}"


def ratio(a, b):
    return None if a is None or not b else a / b


def main(load_path, python_path):
    with open(load_path) as f:
        ours = json.load(f)
    with open(python_path) as f:
        python = json.load(f)
    frames = python["frames"]
    ours_frames = {f"frame-{i:06d}" for i in ours["frames"]}
    python_frames = {f["frame"] for f in frames}
    if ours_frames != python_frames:
        sys.exit(f"frame sets differ: {len(ours_frames)} in {load_path}, {len(python_frames)} in {python_path}")

    py_inference = [f["inference_ms"] for f in frames]
    py_pnp = [f["pnp_ms"] for f in frames]
    py_total = [f["inference_ms"] + f["pnp_ms"] for f in frames]
    py_localized = sum(1 for f in frames if f["localized"])
    local = ours["in_process"]
    http = ours["http_sequential"]
    concurrent = ours["concurrent"]

    def row(name, stats, py_values, note=""):
        med, p95 = (stats or {}).get("median"), (stats or {}).get("p95")
        py_med, py_p95 = percentile(py_values, 0.5), percentile(py_values, 0.95)
        print(
            f"| {name} | {fmt(med)} | {fmt(p95)} | {fmt(py_med)} | {fmt(py_p95)} | {fmt(ratio(med, py_med), 2)} |"
            f" {note} |"
        )

    print()
    print(
        f"ascore vs the trainer's Python pipeline, {len(frames)} frames, model {ours['model']} "
        f"(sha256 {ours['model_sha256'][:16]}...), input {ours['model_input_hw'][1]}x{ours['model_input_hw'][0]}"
    )
    print()
    print("| ascore | median ms | p95 ms | Python median ms | Python p95 ms | ascore / Python (median) | Python side |")
    print("|---|---|---|---|---|---|---|")
    row("inference alone (tract)", local["inference_ms"], py_inference, "ONNX Runtime `session.run`")
    row("RANSAC stage (ascore LO-RANSAC)", local["stage_ransac_ms"], py_pnp, "PoseLib `estimate_absolute_pose`")
    row(
        "in-process pipeline (decode + preprocess + infer + RANSAC)",
        local["pipeline_ms"],
        py_total,
        "inference_ms + pnp_ms; image decode and resize NOT timed",
    )
    row(
        "HTTP end to end, 1 client",
        http["latency_ms"],
        py_total,
        "inference_ms + pnp_ms; image decode and resize NOT timed",
    )
    print()
    print(
        f"localized: ascore in process {local['localized']}/{len(frames)}, HTTP {http['localized']}/{len(frames)}, "
        f"Python {py_localized}/{len(frames)}; Python median error "
        f"{fmt(python['summary'].get('median_translation_cm'))} cm / {fmt(python['summary'].get('median_rotation_deg'))}"
        " deg"
    )
    ratios = ours["ratios"]
    print(
        f"HTTP / in-process pipeline {fmt(ratios['http_over_pipeline_median'], 3)} (median), "
        f"HTTP / inference alone {fmt(ratios['http_over_inference_median'], 3)} (issue 4: at most 1.10)"
    )
    latency = concurrent["latency_ms"] or {}
    print(
        f"{concurrent['clients']} concurrent clients: {fmt(concurrent['throughput_rps'], 2)} requests/s, "
        f"p50 {fmt(latency.get('median'))} ms, p99 {fmt(latency.get('p99'))} ms, {concurrent['non_200']} non-200"
    )
    memory = ours["memory_mib"]
    print(
        f"server memory ({memory['process']}): VmRSS idle after registration "
        f"{fmt(memory['rss_idle_after_registration'])} MiB, VmHWM after the load {fmt(memory['hwm_after_load'])} MiB"
    )
    print(
        "Note: Python's times exclude reading and decoding the JPEG and the grayscale resize (evaluate.py times "
        "only session.run and PoseLib); ascore's pipeline and HTTP times include them."
    )


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
