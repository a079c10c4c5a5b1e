"""Export the paper's lite and big models (seeded random weights) at 240x320 and 480x640 for the inference
benchmarks: speed does not depend on the weights, only on the graph, which is the trainer's real export path.

    python benches/export_bench_models.py OUT_DIR   # writes lite-240x320.onnx ... big-480x640.onnx
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from ascore_train.export import export_onnx
from ascore_train.model import AScoreNet

SIZES = ((240, 320), (480, 640))


def main(out_dir: str) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for preset in ("lite", "big"):
        torch.manual_seed(0)
        model = AScoreNet(preset)
        for height, width in SIZES:
            path = out / f"{preset}-{height}x{width}.onnx"
            if not path.exists():
                export_onnx(model, path, height, width, training={"note": "random weights, benchmark only"})
            print(path)


if __name__ == "__main__":
    main(sys.argv[1])
