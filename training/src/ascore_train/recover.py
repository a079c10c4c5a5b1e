"""A dense scene file back into a trainer checkpoint, for fine-tuning a scene whose training run is gone (issue 21:
the bundled demo, then `train --init-from`).

The exporter keeps the state-dict names on the graph's initialisers, so the weights are read back by name and
shape; the scene centre comes from the contract's `scene_offset`. The recovered model is checked against ONNX
Runtime on the file itself before anything is written.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from .contract import read_contract
from .errors import ExportError
from .export import check_parity, image_tensor
from .model import AScoreNet, count_parameters
from .train import CHECKPOINT_VERSION, save_checkpoint

# Keys of the contract's `training` section that describe the run rather than its data (`train.training_summary`).
RUN_KEYS = ("iterations", "resolution", "last_loss_m", "hardware", "config", "init_from", "total_iterations")


def checkpoint_from_onnx(model_path: str | Path, out_path: str | Path, tolerance_m: float = 1e-4) -> dict:
    """Writes `out_path` (a checkpoint `export` and `train --init-from` read; it has no optimiser state, so not one
    to `--resume`) from the dense scene file
    `model_path`; returns {"checkpoint", "preset", "iteration", "max_difference_m"}."""
    import onnx
    from onnx import numpy_helper

    model_path, out_path = Path(model_path), Path(out_path)
    contract = read_contract(model_path)
    if contract.get("mode") != "dense":
        raise ExportError(f"{model_path}: only dense scene files can be read back, not {contract.get('mode')!r}")
    preset = contract["architecture"]["preset"]
    model = AScoreNet(preset)
    initialisers = {i.name: numpy_helper.to_array(i) for i in onnx.load(str(model_path)).graph.initializer}
    state = {}
    for key, tensor in model.state_dict().items():
        if key == "scene_centre_xyz_m":
            state[key] = torch.tensor(contract["scene_offset"], dtype=torch.float32)
            continue
        array = initialisers.get(key)
        if array is None or tuple(array.shape) != tuple(tensor.shape):
            raise ExportError(
                f"{model_path}: no initialiser {key} of shape {tuple(tensor.shape)}; not a {preset} file written by "
                "ascore-train export, or one whose equal constants the exporter merged (an untrained model)"
            )
        state[key] = torch.from_numpy(array.copy())
    model.load_state_dict(state)
    model.eval()
    height, width = contract["input"]["height"], contract["input"]["width"]
    image_hw = np.random.default_rng(0).integers(0, 256, (height, width), dtype=np.uint8)
    difference = check_parity(model, model_path, image_tensor(image_hw), tolerance=tolerance_m)
    training = contract.get("training") or {}
    config = dict(training.get("config") or {})
    # No cache travels with a scene file: `export` then checks parity on a zero image.
    config.update(preset=preset, cache="", iterations=training.get("iterations", 0))
    payload = {
        "version": CHECKPOINT_VERSION,
        "iteration": int(training.get("iterations", 0)),
        "preset": preset,
        "resolution": training.get("resolution", [height, width]),
        "model": model.state_dict(),
        "optimizer": None,
        "scaler": None,
        "config": config,
        "scene_centre_xyz_m": contract["scene_offset"],
        "parameters": count_parameters(model),
        "training_data": {k: v for k, v in training.items() if k not in RUN_KEYS},
        "last_loss_m": training.get("last_loss_m"),
        "hardware": training.get("hardware"),
        "init_from": training.get("init_from"),
        "recovered_from": model_path.name,
        "recovered_from_sha256": hashlib.sha256(model_path.read_bytes()).hexdigest(),
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out_path, payload)
    return {
        "checkpoint": str(out_path),
        "preset": preset,
        "iteration": payload["iteration"],
        "max_difference_m": difference,
    }
