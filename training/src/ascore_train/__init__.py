"""ascore_train: trains A-SCoRe dense scene coordinate regression models and exports them to ONNX.

Modules: `model` (the network), `data` (dataset readers, depth registration), `targets` (per-cell ground truth and
its disk cache), `augment` (HSCNet-style warps), `train` (loss, schedule, loop, checkpoints), `export` (ONNX and the
embedded contract), `evaluate` (ONNX Runtime + PoseLib reference pipeline), `cli` (the `ascore-train` command).
"""

__version__ = "0.1.0"
