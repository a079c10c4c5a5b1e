"""Golden tensors for the model contract between trainer and server.

For one real frame and one exported scene: the network input exactly as the trainer makes it (grayscale, resized,
uint8, saved losslessly as PNG) and ONNX Runtime's output on it. The Rust tests run tract on the same input and
compare (tests/model_contract.rs), and compare the server's own preprocessing of the original JPEG with the PNG.
`test_golden.py` regenerates the output and fails when the committed file drifts from the committed model.

For a sparse scene the record also holds the keypoints of the trainer's torch detector and of the exported graph
under ONNX Runtime, and ONNX Runtime's scene coordinates at those keypoints (sampling and head included), so that
the server's keypoints and coordinates can be checked against the trainer's on real frames.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from PIL import Image

from .contract import INPUT_NAME, onnx_session, read_contract
from .data import read_gray_image


def golden(model_path: str | Path, image_path: str | Path) -> tuple[np.ndarray, dict]:
    """(input image uint8 HxW, golden record) for `image_path` through the model at `model_path`."""
    import onnxruntime

    model_path, image_path = Path(model_path), Path(image_path)
    contract = read_contract(model_path)
    height, width = contract["input"]["height"], contract["input"]["width"]
    image_hw = read_gray_image(image_path, size_wh=(width, height))
    image_b1hw = (image_hw.astype(np.float32) / 255.0 * 2.0 - 1.0)[None, None]
    if contract.get("mode") == "sparse":
        return image_hw, _sparse_record(model_path, contract, image_path, image_hw)
    (coords_b3hw,) = onnx_session(model_path, threads=1).run(None, {INPUT_NAME: image_b1hw})
    record = {
        "model_sha256": hashlib.sha256(model_path.read_bytes()).hexdigest(),
        "image": image_path.name,
        "input_shape": list(image_b1hw.shape),
        "output_shape": list(coords_b3hw.shape),
        "onnxruntime": onnxruntime.__version__,
        "scene_coordinates": [round(float(v), 7) for v in coords_b3hw.ravel()],
    }
    return image_hw, record


def _sparse_record(model_path: Path, contract: dict, image_path: Path, image_hw: np.ndarray) -> dict:
    import onnxruntime

    from .detector import DetectorConfig, detect_keypoints
    from .sparse import SparseLocalizer

    torch_keypoints = detect_keypoints(image_hw, DetectorConfig.from_dict(contract["detector"]))
    result = SparseLocalizer(model_path, contract, threads=1).run(image_hw)
    return {
        "model_sha256": hashlib.sha256(model_path.read_bytes()).hexdigest(),
        "mode": "sparse",
        "image": image_path.name,
        "onnxruntime": onnxruntime.__version__,
        "keypoints_torch": torch_keypoints.astype(int).tolist(),
        "keypoints_onnxruntime": result["keypoints"].astype(int).tolist(),
        "scene_coordinates_n3": [[round(float(v), 7) for v in row] for row in result["coordinates"]],
    }


def write_golden(model_path: str | Path, image_path: str | Path, out_dir: str | Path) -> Path:
    """Writes <out>/<image stem>.input.png and <out>/<image stem>.golden.json; returns the JSON path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    image_hw, record = golden(model_path, image_path)
    stem = Path(image_path).name.split(".")[0]
    Image.fromarray(image_hw).save(out_dir / f"{stem}.input.png")
    record["input_png"] = f"{stem}.input.png"
    path = out_dir / f"{stem}.golden.json"
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path
