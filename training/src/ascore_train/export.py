"""ONNX export with the model contract embedded, and the ONNX Runtime parity check.

This module owns the trainer's side of the contract between trainer and server: one ONNX file is one scene. The
contract is JSON under metadata_props key "ascore.contract" (format "ascore-scene-v1"):

- input: name, height, width (fixed, multiples of 8), channels 1, layout NCHW, grayscale conversion, resize
  method, normalisation "x/255*2-1";
- stride 8, cell_centre "8j+4,8i+4" (cell (i, j) is input pixel (8j+4, 8i+4));
- output: name, shape, units "m", frame "world";
- scene_offset [x, y, z] with scene_offset_applied "in_graph": the offset (the training scene centre) is already
  added inside the graph, so outputs are in the dataset's frame and poses solved from them are too; a server
  must NOT add it again (it is recorded for information and for models that might carry it outside);
- architecture (preset, sizes, parameter count), training (data summary, iterations, hardware, settings, and for a
  fine-tune `init_from`, the run it started from, and `total_iterations`: `train.training_summary`), accuracy (the
  `evaluate` summary when known, else null);
- mapping_cameras (optional): frame "world", units "m", `up` and `positions` of the mapping cameras
  (`contract.mapping_cameras`; written by `map` and `annotate`), for the server's view from above.

The contract is read and written through `contract` (no torch needed there). The exported graph uses the
"matmul" attention path (MatMul/Softmax only) at opset 17 with the legacy exporter (dynamo=False), which
tract-onnx and ONNX Runtime both run.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from .contract import CONTRACT_FORMAT, INPUT_NAME, OUTPUT_NAME, onnx_session, set_contract
from .errors import ExportError
from .model import AScoreNet, MultiHeadAttention, count_parameters, preset_summary

OPSET = 17
PARITY_TOLERANCE = 1e-4


def dense_io_contract(height: int, width: int) -> dict:
    """The input, stride, cell centre and output fields of a dense scene, shared by regression and lookup scenes."""
    stride = AScoreNet.stride
    return {
        "input": {
            "name": INPUT_NAME,
            "height": height,
            "width": width,
            "channels": 1,
            "layout": "NCHW",
            "dtype": "float32",
            "color": "grayscale, ITU-R 601-2 luma (L = 0.299 R + 0.587 G + 0.114 B)",
            "resize": "PIL bilinear (antialiased triangle filter) to width x height; K scaled by width/W, height/H",
            "normalisation": "x/255*2-1",
        },
        "stride": stride,
        "cell_centre": "8j+4,8i+4",
        "output": {
            "name": OUTPUT_NAME,
            "shape": [1, 3, height // stride, width // stride],
            "units": "m",
            "frame": "world",
        },
    }


def build_contract(
    model: AScoreNet, height: int, width: int, training: dict | None = None, accuracy: dict | None = None
) -> dict:
    contract = {
        "format": CONTRACT_FORMAT,
        "mode": "dense",
        **dense_io_contract(height, width),
        "scene_offset": [float(x) for x in model.scene_centre_xyz_m.tolist()],
        "scene_offset_applied": "in_graph",
        "architecture": {
            "name": "A-SCoRe dense",
            "preset": model.preset.name,
            "preset_origin": model.preset.origin,
            **{k: v for k, v in preset_summary(model.preset).items() if k not in ("name", "origin")},
            "parameters": count_parameters(model),
        },
        "training": training or {},
        "accuracy": accuracy,
    }
    return json.loads(json.dumps(contract))  # exactly what a reader gets back (tuples become lists)


def check_export_size(height: int, width: int) -> None:
    if height % AScoreNet.stride or width % AScoreNet.stride or height <= 0 or width <= 0:
        raise ExportError(f"input size {width}x{height} must be positive multiples of {AScoreNet.stride}")


def legacy_onnx_export(
    graph: torch.nn.Module,
    inputs: tuple[torch.Tensor, ...],
    path: str | Path,
    input_names: list[str],
    output_names: list[str],
) -> None:
    """`graph` traced at the inputs' shapes to ONNX at opset OPSET with PyTorch's TorchScript-based exporter.

    That exporter is deprecated since PyTorch 2.9 and chosen on purpose: the torch.export-based one needs
    onnxscript (stack-notes), and every golden tensor and parity test was made with this one. pyproject.toml
    caps torch below the first release not tested here, so that the exporter cannot disappear under a user; the
    move to the new exporter is its own change, checked against the same golden files."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        # Slices with a step (the lookup encoder's cell-centre pixels) are exported as Slice nodes, not folded.
        warnings.filterwarnings("ignore", message="Constant folding - Only steps=1")
        torch.onnx.export(
            graph,
            inputs,
            str(path),
            input_names=input_names,
            output_names=output_names,
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )


def export_graph(
    model: torch.nn.Module,
    graph: torch.nn.Module,
    inputs: tuple[torch.Tensor, ...],
    input_names: list[str],
    output_names: list[str],
    path: str | Path,
    contract: dict,
) -> None:
    """Both modes' export: `graph` (which runs `model`) traced at the inputs' fixed shapes with the legacy exporter
    at opset 17, the attention switched to the plain MatMul/Softmax path for the trace and back after, and
    `contract` embedded and checked."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    previous = {m: m.impl for m in model.modules() if isinstance(m, MultiHeadAttention)}
    for module in previous:
        module.impl = "matmul"
    try:
        legacy_onnx_export(graph, inputs, path, input_names, output_names)
    finally:
        for module, impl in previous.items():
            module.impl = impl
    onnx_model = onnx.load(str(path))
    set_contract(onnx_model, contract)
    onnx_model.producer_name = "ascore-train"
    onnx.checker.check_model(onnx_model)
    onnx.save(onnx_model, str(path))


def export_onnx(
    model: AScoreNet,
    path: str | Path,
    height: int,
    width: int,
    training: dict | None = None,
    accuracy: dict | None = None,
) -> dict:
    """Export `model` at a fixed input size; returns the embedded contract."""
    check_export_size(height, width)
    model = model.cpu().float().eval()
    contract = build_contract(model, height, width, training, accuracy)
    dummy_b1hw = torch.zeros(1, 1, height, width)
    export_graph(model, model, (dummy_b1hw,), [INPUT_NAME], [OUTPUT_NAME], path, contract)
    return contract


def parity_max_abs_m(model: torch.nn.Module, path: str | Path, image_b1hw: torch.Tensor) -> float:
    """Largest |ONNX Runtime - PyTorch| over the output (metres) for one input; PyTorch in fp32 with the training
    attention path, so the check also covers the switch to plain MatMul/Softmax."""
    model = model.cpu().float().eval()
    with torch.no_grad():
        expected_b3hw = model(image_b1hw.float()).numpy()
    session = onnx_session(path)
    (actual_b3hw,) = session.run([OUTPUT_NAME], {INPUT_NAME: image_b1hw.float().numpy()})
    if actual_b3hw.shape != expected_b3hw.shape:
        raise ExportError(f"{path}: ONNX output shape {actual_b3hw.shape} != PyTorch {expected_b3hw.shape}")
    return float(np.abs(actual_b3hw - expected_b3hw).max())


def check_parity(
    model: torch.nn.Module, path: str | Path, image_b1hw: torch.Tensor, tolerance: float = PARITY_TOLERANCE
):
    difference = parity_max_abs_m(model, path, image_b1hw)
    if not difference <= tolerance:
        raise ExportError(f"{path}: ONNX Runtime differs from PyTorch by {difference:.3g} m (> {tolerance:g})")
    return difference


def image_tensor(image_hw: np.ndarray) -> torch.Tensor:
    """uint8 grayscale (H, W) -> image_b1hw normalised as the contract says."""
    return torch.from_numpy(image_hw.astype(np.float32) / 255.0 * 2.0 - 1.0)[None, None]
