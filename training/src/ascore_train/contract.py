"""The model contract's names and how to read and write it in an ONNX file, without importing torch.

`export` writes the contract, `evaluate` (and anything else that only serves a model) reads it; both go through
this module so the key and the tensor names exist once. The fields are documented in `export`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx

from .errors import ExportError

CONTRACT_KEY = "ascore.contract"
CONTRACT_FORMAT = "ascore-scene-v1"
INPUT_NAME = "image"
OUTPUT_NAME = "scene_coordinates"


def read_contract(path: str | Path) -> dict:
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as error:  # protobuf raises its own DecodeError for a file that is not ONNX
        raise ExportError(f"{path}: cannot read ONNX model ({error})") from None
    for prop in model.metadata_props:
        if prop.key == CONTRACT_KEY:
            try:
                return json.loads(prop.value)
            except ValueError as error:
                raise ExportError(f"{path}: {CONTRACT_KEY} is not JSON ({error})") from None
    raise ExportError(f"{path}: no {CONTRACT_KEY} metadata; not an ascore scene model")


def set_contract(model: onnx.ModelProto, contract: dict) -> None:
    """Put `contract` into the model's metadata_props, replacing an earlier one."""
    kept = [(p.key, p.value) for p in model.metadata_props if p.key != CONTRACT_KEY]
    del model.metadata_props[:]
    for key, value in kept:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    entry = model.metadata_props.add()
    entry.key, entry.value = CONTRACT_KEY, json.dumps(contract, sort_keys=True)


def write_contract(path: str | Path, contract: dict) -> None:
    """Replace the contract of an exported file (for instance to add the accuracy measured by `evaluate`)."""
    model = onnx.load(str(path))
    set_contract(model, contract)
    onnx.save(model, str(path))


MAX_MAPPING_CAMERAS = 2000


def mapping_cameras(world_from_camera: list[np.ndarray]) -> dict:
    """The contract's `mapping_cameras`: where the mapping frames were taken, for the server's view from above.

    `positions` are the camera centres (world frame, metres, millimetre precision), at most MAX_MAPPING_CAMERAS of
    them evenly spaced over the frames' order; `up` is the mean of the cameras' up vectors (minus their OpenCV y
    axes), a guess of gravity for a handheld capture, which the server uses as the plan's normal."""
    if not world_from_camera:
        raise ExportError("mapping_cameras needs at least one frame pose")
    poses = np.stack([np.asarray(p, dtype=np.float64) for p in world_from_camera])
    keep = np.unique(np.linspace(0, len(poses) - 1, min(len(poses), MAX_MAPPING_CAMERAS)).round().astype(int))
    up = -poses[:, :3, 1].mean(axis=0)
    norm = float(np.linalg.norm(up))
    return {
        "frame": "world",
        "units": "m",
        "up": [round(float(c), 4) for c in up / norm] if norm > 1e-6 else None,
        "positions": [[round(float(c), 3) for c in poses[i, :3, 3]] for i in keep],
    }


def onnx_session(path: str | Path, threads: int | None = None):
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
