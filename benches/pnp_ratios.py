#!/usr/bin/env python3
"""Ratios of ascore's pose solver against the peers measured in the same run, and the targets of issue 2.

Usage: python3 benches/pnp_ratios.py ours.jsonl peers.jsonl

Per (set, inlier ratio): ascore's median rotation error over PoseLib's, its median solve time over OpenCV USAC's,
the share of cases within 5 cm / 5 deg and 1 cm / 1 deg, and the worst solve time. Summaries follow
shared/bench/pnp/bench_peers.py (a failed solve counts as an infinite error; medians are numpy's).
Targets (dense set): 100 % within 5 cm / 5 deg, >= 99 % within 1 cm / 1 deg, median rotation <= 1.1x PoseLib,
median time <= 0.5x OpenCV USAC. Sparse set: accuracy as PoseLib's (median rotation <= 1.1x, same 5 cm / 5 deg).
"""

import json
import sys
from collections import defaultdict

import numpy as np


def load(paths):
    rows = []
    for path in paths:
        with open(path) as f:
            rows += [json.loads(line) for line in f if line.strip()]
    return rows


def summary(rows):
    rot = np.array([r["rot_deg"] if r["ok"] else np.inf for r in rows])
    trans = np.array([r["trans_cm"] if r["ok"] else np.inf for r in rows])
    ms = np.array([r["time_ms"] for r in rows])
    return {
        "n": len(rows),
        "rot": float(np.median(rot)),
        "pct5": 100.0 * float(np.mean((rot < 5) & (trans < 5))),
        "pct1": 100.0 * float(np.mean((rot < 1) & (trans < 1))),
        "ms": float(np.median(ms)),
        "max_ms": float(np.max(ms)),
    }


def main():
    groups = defaultdict(list)
    for r in load(sys.argv[1:]):
        groups[(r["set"], r["ratio"], r["method"])].append(r)
    keys = sorted({(s, q) for s, q, _ in groups}, key=lambda k: (k[0], -k[1]))
    print(
        "| set | inlier ratio | ascore med rot (deg) | PoseLib med rot | rot ratio | ascore med ms | USAC med ms "
        "| time ratio | ascore % <5cm/5deg | % <1cm/1deg | ascore max ms | targets |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    failures = 0
    for s, q in keys:
        ours = groups.get((s, q, "ascore"))
        pl = groups.get((s, q, "poselib"))
        usac = groups.get((s, q, "cv_usac"))
        if not ours:
            continue
        o = summary(ours)
        p = summary(pl) if pl else None
        u = summary(usac) if usac else None
        rot_ratio = o["rot"] / p["rot"] if p else float("nan")
        time_ratio = o["ms"] / u["ms"] if u else float("nan")
        missed = []
        if s == "dense":
            if o["pct5"] < 100:
                missed.append("5cm/5deg")
            if o["pct1"] < 99:
                missed.append("1cm/1deg")
            if p and rot_ratio > 1.1:
                missed.append("rot")
            if u and time_ratio > 0.5:
                missed.append("time")
        elif p:
            if rot_ratio > 1.1:
                missed.append("rot")
            if o["pct5"] < p["pct5"]:
                missed.append("5cm/5deg")
        failures += bool(missed)
        verdict = "met" if not missed else "MISSED: " + ", ".join(missed)
        print(
            f"| {s} | {q:g} | {o['rot']:.4f} | {p['rot'] if p else float('nan'):.4f} | {rot_ratio:.2f} "
            f"| {o['ms']:.1f} | {u['ms'] if u else float('nan'):.1f} | {time_ratio:.2f} | {o['pct5']:.0f} "
            f"| {o['pct1']:.0f} | {o['max_ms']:.1f} | {verdict} |"
        )
    print(f"\n{failures} group(s) missing a target")


if __name__ == "__main__":
    main()
