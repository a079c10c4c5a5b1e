"""Mapping (issue 12): held-out accuracy against CPU minutes of mapping, per recipe, with query-time cost.

Each setting maps RedKitchen with `ascore-train map` (regression on the frozen ALIKE-n encoder) from the demo's 200
mapping frames (0-39, 200-239, ..., 800-839), evaluates the 200 held-out frames (60-99, 260-299, ..., 860-899; map
does it itself, `--json`), with one torch thread per run and two runs at a time on the two cores: the budget is
wall-clock minutes of one core, so the x axis is CPU minutes. One scene per resolution is then timed with `ascore
bench inference` on tract and on the server's ONNX Runtime backend (one thread, a real held-out frame).

    python benches/mapping_curve.py --ascore target/release/ascore --out target/bench/mapping [--only n5,n15]

Settings whose scene and report are already in --out are not mapped again (delete them to remeasure). The
from-scratch recipe's points come from `--reference` (benches/mapping_reference.json: earlier runs of the same
held-out frames, with their source), and are plotted, not rerun. Prints a Markdown table and writes
`<out>/curve.json` and `<out>/curve.svg`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from lookup_curve import DATASET, ENCODER, HELD_OUT, bench  # benches/ is on sys.path when run as a script

MAPPING = "0-39,60-99,200-239,260-299,400-439,460-499,600-639,660-699,800-839,860-899"
# name: (minutes, height, width, extra arguments)
SETTINGS = {
    "n5": (5, 240, 320, []),
    "n15": (15, 240, 320, []),
    "n30": (30, 240, 320, []),
    "n60": (60, 240, 320, []),
    "n15-120x160": (15, 120, 160, []),
    "n15-480x640": (15, 480, 640, []),
}


def command(name: str, out: Path) -> list[str]:
    minutes, height, width, extra = SETTINGS[name]
    train = str(Path(sys.executable).with_name("ascore-train"))
    return (
        [train, "map", "--dataset", str(DATASET), "--frames", MAPPING, "--holdout", HELD_OUT, "--holdout-gap", "20"]
        + ["--encoder", str(ENCODER), "--minutes", str(minutes), "--height", str(height), "--width", str(width)]
        + ["--min-accuracy", "0", "--threads", "1", "--out", str(out / f"{name}.onnx")]
        + ["--json", str(out / f"{name}.json")]
        + extra
    )


def map_all(names: list[str], out: Path) -> None:
    """Two at a time, one thread each."""
    todo = [n for n in names if not ((out / f"{n}.onnx").is_file() and (out / f"{n}.json").is_file())]
    running: list[tuple[str, subprocess.Popen]] = []
    while todo or running:
        while todo and len(running) < 2:
            name = todo.pop(0)
            log = (out / f"{name}.log").open("w")
            running.append((name, subprocess.Popen(command(name, out), stdout=log, stderr=subprocess.STDOUT)))
        name, process = running.pop(0)
        if process.wait() != 0:
            sys.exit(f"{name} failed; see {out / (name + '.log')}")


def row(name: str, out: Path, ascore: str, timed: dict) -> dict:
    from ascore_train.contract import read_contract  # the trainer's venv runs this script

    contract = read_contract(out / f"{name}.onnx")
    summary, training = contract["accuracy"], contract["training"]
    resolution = tuple(training["resolution"])
    if resolution not in timed:
        timed[resolution] = {b: bench(ascore, out / f"{name}.onnx", b) for b in ("tract", "ort")}
    return {
        "setting": name,
        "recipe": f"ALIKE-n frozen + {contract['architecture']['head']['name']}",
        "resolution": list(resolution),
        "minutes": training["budget_minutes"],
        "draws": training["draws"],
        "iterations": training["iterations"],
        "bank_s": training["bank_seconds"],
        "median_cm": summary["median_translation_cm"],
        "median_deg": summary["median_rotation_deg"],
        "pct_5cm_5deg": summary["pct_5cm_5deg"],
        "pct_10cm_5deg": summary["pct_10cm_5deg"],
        "file_mb": (out / f"{name}.onnx").stat().st_size / 1e6,
        "tract_ms": timed[resolution]["tract"],
        "ort_ms": timed[resolution]["ort"],
    }


def svg(rows: list[dict], reference: list[dict]) -> str:
    """Two panels over log CPU minutes: median error (cm, log) and % within 10 cm / 5 deg."""
    import math

    series: dict[str, list[tuple[float, float, float]]] = {}
    for r in rows + reference:
        label = f"{r['recipe']}, {r['resolution'][0]}x{r['resolution'][1]}"
        series.setdefault(label, []).append((r["minutes"], r["median_cm"], r["pct_10cm_5deg"]))
    colours = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e"]
    width, height, pad = 420, 260, 50

    def x(minutes: float) -> float:  # log axis from 1 to 200 minutes
        return pad + math.log10(minutes) / math.log10(200) * (width - 2 * pad)

    panels = [
        ("median error, cm (log)", lambda v: math.log10(max(v, 1)) / math.log10(100), [1, 3, 10, 30, 100], 1),
        ("% within 10 cm / 5 deg", lambda v: v / 100, [0, 25, 50, 75, 100], 2),
    ]
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{2 * width}" height="{height + 20 * len(series) + 20}"',
        ' font-family="sans-serif" font-size="11">',
    ]
    for p, (title, scale, ticks, column) in enumerate(panels):
        ox = p * width

        def y(value: float, scale=scale) -> float:
            return height - pad - scale(value) * (height - 2 * pad)

        parts.append(f'<text x="{ox + width / 2}" y="16" text-anchor="middle">{title}</text>')
        parts.append(
            f'<rect x="{ox + pad}" y="{pad}" width="{width - 2 * pad}" height="{height - 2 * pad}" '
            'fill="none" stroke="#888"/>'
        )
        for t in ticks:
            parts.append(f'<text x="{ox + pad - 4}" y="{y(t) + 4:.1f}" text-anchor="end">{t}</text>')
        for m in (1, 5, 15, 30, 60, 120):
            parts.append(f'<text x="{ox + x(m):.1f}" y="{height - pad + 14}" text-anchor="middle">{m}</text>')
        parts.append(f'<text x="{ox + width / 2}" y="{height - 12}" text-anchor="middle">CPU minutes of mapping</text>')
        for (label, points), colour in zip(series.items(), colours, strict=False):
            points = sorted(points)
            path = " ".join(f"{ox + x(m):.1f},{y(v[column - 1]):.1f}" for m, *v in points)
            parts.append(f'<polyline points="{path}" fill="none" stroke="{colour}" stroke-width="1.5"/>')
            for m, *v in points:
                parts.append(f'<circle cx="{ox + x(m):.1f}" cy="{y(v[column - 1]):.1f}" r="3" fill="{colour}"/>')
    for i, (label, colour) in enumerate(zip(series, colours, strict=False)):
        parts.append(f'<text x="{pad}" y="{height + 16 + 18 * i}" fill="{colour}">{label}</text>')
    parts.append("</svg>")
    return "\n".join(parts) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ascore", required=True, help="the release `ascore` binary, built with --features ort")
    parser.add_argument("--out", required=True, help="folder for the scenes, reports, curve.json and curve.svg")
    parser.add_argument("--only", help="comma-separated setting names (default: all)")
    parser.add_argument("--reference", default=str(Path(__file__).with_name("mapping_reference.json")))
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = args.only.split(",") if args.only else list(SETTINGS)
    map_all(names, out)
    timed: dict = {}
    rows = [row(name, out, args.ascore, timed) for name in names]
    reference = json.loads(Path(args.reference).read_text())["points"]
    (out / "curve.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "curve.svg").write_text(svg(rows, reference))
    print(
        "| recipe | input | CPU min | draws | iterations | median cm / deg | 5cm/5deg % | 10cm/5deg % | file MB "
        "| tract ms | ORT ms |"
    )
    print("|" + "---|" * 11)
    for r in rows:
        print(
            f"| {r['recipe']} | {r['resolution'][0]}x{r['resolution'][1]} | {r['minutes']:g} | {r['draws']} "
            f"| {r['iterations']} | {r['median_cm']:.1f} / {r['median_deg']:.2f} | {r['pct_5cm_5deg']:.1f} "
            f"| {r['pct_10cm_5deg']:.1f} | {r['file_mb']:.1f} | {r['tract_ms']:.1f} | {r['ort_ms']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
