"""Lookup scenes (issue 22): accuracy against map size and query time, to choose the defaults from.

For each setting it builds a lookup scene with `ascore-train map --method lookup` (timed), localizes the 200
held-out RedKitchen frames with `ascore-train evaluate` (ONNX Runtime + PoseLib, 10 px), and times one inference
with `ascore bench inference` on tract and on the server's ONNX Runtime backend (one thread, a real held-out
frame). Settings vary one thing at a time from the default (the 300 frames outside the held-out blocks, 8
retrieved frames, 64 descriptor dimensions, 600 cells per frame): map frames (every 2nd, every 4th, the regression demo's 200),
retrieved frames (4, 16), descriptor dimensions (32, 128) and map cells kept per frame (400, 800, all 1200).

    python benches/lookup_curve.py --ascore target/release/ascore --out target/bench/lookup [--only default,k4]

The `ascore` binary must be built with `--features ort` and ORT_DYLIB_PATH set (benches/lookup_curve.sh does
both). Prints a Markdown table and writes `<out>/curve.json`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATASET = REPO.parent / "shared" / "data" / "7scenes-redkitchen"
ENCODER = REPO.parent / "shared" / "pretrained" / "alike" / "alike-n.pth"
HELD_OUT = "60-99,260-299,460-499,660-699,860-899"
BLOCKS = [(b * 200, b * 200 + 60) for b in range(5)]  # the frames outside the held-out blocks


def frames(step: int) -> str:
    return ",".join(str(i) for start, end in BLOCKS for i in range(start, end, step))


SETTINGS = {
    "default": {"frames": frames(1)},
    "every2": {"frames": frames(2)},
    "every4": {"frames": frames(4)},
    "demo200": {"frames": "0-39,200-239,400-439,600-639,800-839"},
    "k4": {"frames": frames(1), "retrieve": 4},
    "k16": {"frames": frames(1), "retrieve": 16},
    "d32": {"frames": frames(1), "dims": 32},
    "d128": {"frames": frames(1), "dims": 128},
    "c400": {"frames": frames(1), "cells": 400},
    "c800": {"frames": frames(1), "cells": 800},
    "c1200": {"frames": frames(1), "cells": 1200},
}


def run(command: list[str]) -> str:
    result = subprocess.run(command, check=False, capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"{' '.join(command)} failed:\n{result.stderr[-2000:]}")
    return result.stdout


def bench(ascore: str, model: Path, backend: str) -> float:
    image = DATASET / "frames" / "frame-000460.color.jpg"
    out = run(
        [ascore, "bench", "inference", "--model", str(model), "--backend", backend, "--runs", "10"]
        + ["--warmup", "2", "--image", str(image)]
    )
    return json.loads(out)["median_ms"]


def _map_frames(scene: Path) -> int:
    from ascore_train.contract import read_contract  # the trainer's venv runs this script

    return read_contract(scene)["map"]["frames"]


def measure(name: str, setting: dict, ascore: str, out: Path, threads: int) -> dict:
    scene = out / f"{name}.onnx"
    train = str(Path(sys.executable).with_name("ascore-train"))
    command = [train, "map", "--method", "lookup", "--dataset", str(DATASET), "--split", "all"]
    command += ["--frames", setting["frames"], "--encoder", str(ENCODER), "--out", str(scene)]
    command += ["--threads", str(threads), "--retrieve-frames", str(setting.get("retrieve", 8))]
    command += ["--descriptor-dim", str(setting.get("dims", 64)), "--cells-per-frame", str(setting.get("cells", 600))]
    started = time.perf_counter()
    run(command)
    map_s = time.perf_counter() - started
    report = out / f"{name}.eval.json"
    run(
        [train, "evaluate", "--model", str(scene), "--dataset", str(DATASET), "--split", "all", "--frames", HELD_OUT]
        + ["--json", str(report), "--threads", "1"]
    )
    summary = json.loads(report.read_text())["summary"]
    return {
        "setting": name,
        "map_frames": _map_frames(scene),
        "retrieve_frames": setting.get("retrieve", 8),
        "descriptor_dim": setting.get("dims", 64),
        "cells_per_frame": setting.get("cells", 600),
        "file_mb": scene.stat().st_size / 1e6,
        "map_s": map_s,
        "median_cm": summary["median_translation_cm"],
        "median_deg": summary["median_rotation_deg"],
        "pct_5cm_5deg": summary["pct_5cm_5deg"],
        "pct_2cm_2deg": summary["pct_2cm_2deg"],
        "pct_10cm_5deg": summary["pct_10cm_5deg"],
        "tract_ms": bench(ascore, scene, "tract"),
        "ort_ms": bench(ascore, scene, "ort"),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ascore", required=True, help="the release `ascore` binary, built with --features ort")
    parser.add_argument("--out", required=True, help="folder for the scenes, reports and curve.json")
    parser.add_argument("--only", help="comma-separated setting names (default: all)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads for mapping")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = args.only.split(",") if args.only else list(SETTINGS)
    rows = []
    for name in names:
        rows.append(measure(name, SETTINGS[name], args.ascore, out, args.threads))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    (out / "curve.json").write_text(json.dumps(rows, indent=1) + "\n")
    header = "| setting | map frames | retrieved | dims | cells | file MB | map s | median cm / deg | 5cm/5deg % "
    header += "| 2cm/2deg % | 10cm/5deg % | tract ms | ORT ms |"
    print(header)
    print("|" + "---|" * 13)
    for r in rows:
        print(
            f"| {r['setting']} | {r['map_frames']} | {r['retrieve_frames']} | {r['descriptor_dim']} "
            f"| {r['cells_per_frame']} "
            f"| {r['file_mb']:.1f} | {r['map_s']:.0f} | {r['median_cm']:.2f} / {r['median_deg']:.2f} "
            f"| {r['pct_5cm_5deg']:.1f} | {r['pct_2cm_2deg']:.1f} | {r['pct_10cm_5deg']:.1f} "
            f"| {r['tract_ms']:.1f} | {r['ort_ms']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
