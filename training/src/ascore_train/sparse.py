"""A-SCoRe's sparse mode: the dense model's trunk and attention, scene coordinates regressed only at keypoints.

This module owns the sparse network, the bilinear sampling convention, the sparse ONNX export and the ONNX Runtime
side of sparse localization (training/README.md, "Sparse mode", documents the conventions;
shared/docs/reference-facts.md has the reference facts):

- `SparseNet`: SuperPointTrunk + 4 SuperGlue-style attention layers (model.py's classes), the attention output
  L2-normalised per cell (`features_bdhw`, stride 8, cell (i, j) at input pixel (8j+4, 8i+4)), bilinear sampling
  at keypoints (`sample_bilinear`), and a per-keypoint head D -> 512 -> 1024 -> 3 (Linear, ReLU between, none after
  the last) plus the scene offset (the mean of the training points, a buffer added in the graph as in AScoreNet).
- Sampling at keypoint (u, v) (model-input pixels, pixel centres at integers): gx = (u - 4) / 8, gy = (v - 4) / 8,
  clamped to [0, w-1] and [0, h-1], then bilinear between cells x0 = floor(gx), x1 = min(x0 + 1, w - 1) (same for
  y). Written with gathers so the formula is explicit; it is NOT in the exported graph (the server samples).
- Export: one ONNX file, forward(image, descriptors) -> (keypoint_scores, features, scene_coordinates); the two
  halves are independent (image -> scores, features; descriptors -> scene_coordinates) and the server cuts the
  graph into two plans. Contract mode "sparse" (fields in `build_sparse_contract`).
- Localization (`SparseLocalizer`): the same two halves cut out of the file with onnx.utils.Extractor, the
  detector's scores -> `select_keypoints` -> `sample_bilinear_np` -> head -> PoseLib at 12 * W / 640 px.

Input normalisation is the dense contract's x/255*2-1 (the design's choice; the released code uses [0, 1] for
sparse mode), which is also what the Harris detector sees.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import onnx
import torch
import torch.nn.functional as F
from torch import nn

from .contract import INPUT_NAME, OUTPUT_NAME, onnx_session
from .detector import DetectorConfig, HarrisDetector, normalise_image, select_keypoints
from .errors import ExportError
from .export import check_export_size, export_graph
from .model import AttentionEncoder, Preset
from .progress import progress as show_progress

STRIDE = 8
OPSET = 17
DESCRIPTORS_NAME = "descriptors"
SCORES_NAME = "keypoint_scores"
FEATURES_NAME = "features"
PARITY_TOLERANCE = 1e-5
L2_EPS = 1e-12
SAMPLING = "bilinear, gx=(u-4)/8, gy=(v-4)/8, clamped"
SELECTION = "score>0, score desc, ties row-major asc, first max_keypoints"
# PnP-RANSAC threshold of the reference's sparse mode: 12 px at 640x480, scaled to the model input width.
REFERENCE_THRESHOLD_PX_AT_640 = 12.0

SPARSE_PRESETS: dict[str, Preset] = {
    # The paper's sparse model (A-SCoRe S): lite trunk, D = 256, 4 attention layers, head 256-512-1024-3.
    "sparse": Preset("sparse", (64, 64, 128, 128), 256, (256,), 4, 4, (512, 1024), "paper"),
    # Ours, for CPU training: model.py's cpu-small trunk and D = 128, 4 attention layers, head 128-512-1024-3.
    "cpu-small-sparse": Preset("cpu-small-sparse", (32, 32, 64, 64), 128, (128,), 4, 4, (512, 1024), "ascore"),
}


def get_sparse_preset(name: str) -> Preset:
    try:
        return SPARSE_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown sparse preset {name!r}; choose one of {', '.join(SPARSE_PRESETS)}") from None


def l2_normalise_cells(features_bdhw: torch.Tensor) -> torch.Tensor:
    """Each cell's D-vector divided by its L2 norm (norm clamped at 1e-12), in fp32; plain ONNX ops."""
    x = features_bdhw.float()
    norm_b1hw = torch.sqrt(torch.sum(x * x, dim=1, keepdim=True))
    return x / torch.clamp(norm_b1hw, min=L2_EPS)


def sample_bilinear(features_bdhw: torch.Tensor, keypoints_bn2_px: torch.Tensor) -> torch.Tensor:
    """Descriptors [B, N, D] sampled from features [B, D, h, w] at keypoints [B, N, 2] ([x, y], model-input px).

    gx = (u - 4) / 8 and gy = (v - 4) / 8 are clamped to [0, w-1] and [0, h-1]; x0 = floor(gx), x1 = min(x0+1, w-1),
    wx = gx - x0 (same for y); result = (1-wx)(1-wy) F[y0,x0] + wx(1-wy) F[y0,x1] + (1-wx)wy F[y1,x0] + wx wy F[y1,x1].
    Differentiable with respect to the features (not the keypoints)."""
    b, d, h, w = features_bdhw.shape
    n = keypoints_bn2_px.shape[1]
    keypoints = keypoints_bn2_px.to(features_bdhw.dtype)
    gx = torch.clamp((keypoints[..., 0] - 4.0) / STRIDE, 0.0, float(w - 1))
    gy = torch.clamp((keypoints[..., 1] - 4.0) / STRIDE, 0.0, float(h - 1))
    x0f, y0f = torch.floor(gx), torch.floor(gy)
    wx, wy = (gx - x0f)[:, None, :], (gy - y0f)[:, None, :]  # b, 1, n
    x0, y0 = x0f.long(), y0f.long()
    x1, y1 = torch.clamp(x0 + 1, max=w - 1), torch.clamp(y0 + 1, max=h - 1)
    flat_bdm = features_bdhw.reshape(b, d, h * w)

    def cell(yi: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
        return torch.gather(flat_bdm, 2, (yi * w + xi)[:, None, :].expand(b, d, n))  # b, d, n

    sampled_bdn = (
        cell(y0, x0) * (1 - wx) * (1 - wy)
        + cell(y0, x1) * wx * (1 - wy)
        + cell(y1, x0) * (1 - wx) * wy
        + cell(y1, x1) * wx * wy
    )
    return sampled_bdn.transpose(1, 2)


def sample_bilinear_np(features_dhw: np.ndarray, keypoints_n2_px: np.ndarray) -> np.ndarray:
    """The same sampling for one frame in numpy (what the server does in Rust): (N, D) float32."""
    d, h, w = features_dhw.shape
    keypoints = np.asarray(keypoints_n2_px, dtype=np.float32).reshape(-1, 2)
    gx = np.clip((keypoints[:, 0] - np.float32(4.0)) / np.float32(STRIDE), 0.0, w - 1).astype(np.float32)
    gy = np.clip((keypoints[:, 1] - np.float32(4.0)) / np.float32(STRIDE), 0.0, h - 1).astype(np.float32)
    x0, y0 = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    wx, wy = (gx - x0)[:, None], (gy - y0)[:, None]
    f_hwd = np.moveaxis(features_dhw, 0, -1)
    sampled = (
        f_hwd[y0, x0] * (1 - wx) * (1 - wy)
        + f_hwd[y0, x1] * wx * (1 - wy)
        + f_hwd[y1, x0] * (1 - wx) * wy
        + f_hwd[y1, x1] * wx * wy
    )
    return sampled.astype(np.float32)


class KeypointHead(nn.Module):
    """Per-keypoint MLP D -> head_widths... -> 3 (Linear, ReLU between layers, none after the last)."""

    def __init__(self, dim: int, widths: tuple[int, ...]):
        super().__init__()
        sizes = (dim, *widths, 3)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))

    def forward(self, x_nd: torch.Tensor) -> torch.Tensor:
        for linear in self.layers[:-1]:
            x_nd = F.relu(linear(x_nd))
        # The last layer (1024 -> 3, cheap) in fp32 even under autocast: its output is the coordinate relative to
        # the scene centre, which bf16 would round to ~8 mm at 1-2 m.
        with torch.autocast(x_nd.device.type, enabled=False):
            return self.layers[-1](x_nd.float())


class SparseNet(AttentionEncoder):
    """The sparse A-SCoRe model. `features(image_b1hw)` -> L2-normalised attention features [B, D, H/8, W/8];
    `coordinates(descriptors_..d)` -> world coordinates [..., 3] (metres, offset added); `forward(image,
    keypoints_bn2_px)` chains them through `sample_bilinear`."""

    def __init__(self, preset: Preset | str):
        super().__init__(get_sparse_preset(preset) if isinstance(preset, str) else preset)
        self.head = KeypointHead(self.preset.feature_dim, self.preset.head_widths)

    def features(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        return l2_normalise_cells(self.encode(image_b1hw))

    def coordinates(self, descriptors_nd: torch.Tensor) -> torch.Tensor:
        relative_n3 = self.head(descriptors_nd)
        # In fp32 even under autocast: bf16 would round a coordinate of a few metres to centimetres.
        return relative_n3.float() + self.scene_centre_xyz_m.float()

    def forward(self, image_b1hw: torch.Tensor, keypoints_bn2_px: torch.Tensor) -> torch.Tensor:
        return self.coordinates(sample_bilinear(self.features(image_b1hw), keypoints_bn2_px))


class SparseExportGraph(nn.Module):
    """What the ONNX file holds: forward(image, descriptors) -> (keypoint_scores, features, scene_coordinates)."""

    def __init__(self, net: SparseNet, detector: HarrisDetector):
        super().__init__()
        self.net, self.detector = net, detector

    def forward(self, image_b1hw: torch.Tensor, descriptors_kd: torch.Tensor):
        return self.detector(image_b1hw), self.net.features(image_b1hw), self.net.coordinates(descriptors_kd)


def build_sparse_contract(
    model: SparseNet,
    detector: DetectorConfig,
    height: int,
    width: int,
    training: dict | None = None,
    accuracy: dict | None = None,
) -> dict:
    """The dense contract (export.build_contract) with the sparse fields (training/README.md, "Sparse mode")."""
    from .export import build_contract

    contract = build_contract(model, height, width, training, accuracy)
    dim, k = model.preset.feature_dim, detector.max_keypoints
    contract["mode"] = "sparse"
    contract["architecture"]["name"] = "A-SCoRe sparse"
    contract["detector"] = {
        "kind": "harris",
        "threshold": float(detector.threshold),
        "nms_radius_px": int(detector.nms_radius_px),
        "max_keypoints": int(k),
        "border_px": int(detector.border_px),
        "harris_k": 0.04,
        "output": SCORES_NAME,
        "selection": SELECTION,
    }
    contract["features"] = {
        "name": FEATURES_NAME,
        "shape": [1, dim, height // STRIDE, width // STRIDE],
        "normalisation": "l2_per_cell",
        "sampling": SAMPLING,
    }
    contract["head"] = {"input": DESCRIPTORS_NAME, "shape": [k, dim]}
    contract["output"] = {"name": OUTPUT_NAME, "shape": [k, 3], "units": "m", "frame": "world"}
    return json.loads(json.dumps(contract))


def export_sparse_onnx(
    model: SparseNet,
    detector: DetectorConfig,
    path: str | Path,
    height: int,
    width: int,
    training: dict | None = None,
    accuracy: dict | None = None,
) -> dict:
    """Export the sparse model and its detector at a fixed input size into one file; returns the contract."""
    check_export_size(height, width)
    model = model.cpu().float().eval()
    contract = build_sparse_contract(model, detector, height, width, training, accuracy)
    graph = SparseExportGraph(model, HarrisDetector(detector)).eval()
    dummy_image = torch.zeros(1, 1, height, width)
    dummy_descriptors = torch.zeros(detector.max_keypoints, model.preset.feature_dim)
    export_graph(
        model,
        graph,
        (dummy_image, dummy_descriptors),
        [INPUT_NAME, DESCRIPTORS_NAME],
        [SCORES_NAME, FEATURES_NAME, OUTPUT_NAME],
        path,
        contract,
    )
    return contract


def torch_reference(
    model: SparseNet, detector: DetectorConfig, image_b1hw: torch.Tensor, descriptors_kd: torch.Tensor
) -> dict[str, np.ndarray]:
    """PyTorch's (fp32, training attention path) values of the three exported outputs."""
    model = model.cpu().float().eval()
    with torch.no_grad():
        scores, features, coords = SparseExportGraph(model, HarrisDetector(detector))(
            image_b1hw.float(), descriptors_kd.float()
        )
    return {SCORES_NAME: scores.numpy(), FEATURES_NAME: features.numpy(), OUTPUT_NAME: coords.numpy()}


def parity_differences(
    model: SparseNet,
    detector: DetectorConfig,
    path: str | Path,
    image_b1hw: torch.Tensor,
    descriptors_kd: torch.Tensor | None = None,
) -> dict[str, float]:
    """Largest |ONNX Runtime - PyTorch| of each output. Scores are compared relative to max(1, max |score|) (the
    Harris response can reach thousands, where fp32 itself has ~1e-4 steps); features and coordinates absolutely.
    Without `descriptors_kd` the descriptors are PyTorch's features sampled at its own keypoints, zero-padded."""
    if descriptors_kd is None:
        with torch.no_grad():
            features = model.cpu().float().eval().features(image_b1hw.float())
            scores = HarrisDetector(detector)(image_b1hw.float())
        keypoints = torch.from_numpy(select_keypoints(scores[0, 0], detector.max_keypoints))[None]
        descriptors_kd = torch.zeros(detector.max_keypoints, model.preset.feature_dim)
        descriptors_kd[: keypoints.shape[1]] = sample_bilinear(features, keypoints)[0]
    expected = torch_reference(model, detector, image_b1hw, descriptors_kd)
    session = onnx_session(path)
    names = [SCORES_NAME, FEATURES_NAME, OUTPUT_NAME]
    actual = session.run(
        names, {INPUT_NAME: image_b1hw.float().numpy(), DESCRIPTORS_NAME: descriptors_kd.float().numpy()}
    )
    differences = {}
    for name, value in zip(names, actual, strict=True):
        if value.shape != expected[name].shape:
            raise ExportError(f"{path}: ONNX output {name} has shape {value.shape}, PyTorch {expected[name].shape}")
        difference = float(np.abs(value - expected[name]).max())
        if name == SCORES_NAME:
            difference /= max(1.0, float(np.abs(expected[name]).max()))
        differences[name] = difference
    return differences


def check_sparse_parity(
    model: SparseNet,
    detector: DetectorConfig,
    path: str | Path,
    image_b1hw: torch.Tensor,
    tolerance: float = PARITY_TOLERANCE,
) -> dict[str, float]:
    differences = parity_differences(model, detector, path, image_b1hw)
    for name, difference in differences.items():
        if not difference <= tolerance:
            raise ExportError(
                f"{path}: ONNX Runtime differs from PyTorch on {name} by {difference:.3g} (> {tolerance:g})"
            )
    return differences


# ---------------------------------------------------------------------------------------------------------------
# Checkpoints (written by train_sparse) and the CLI's export path.


def is_sparse_checkpoint(payload: dict) -> bool:
    return payload.get("mode") == "sparse"


def model_from_sparse_checkpoint(payload: dict) -> tuple[SparseNet, DetectorConfig]:
    model = SparseNet(payload["preset"])
    model.load_state_dict(payload["model"])
    return model, DetectorConfig.from_dict(payload["detector"])


def export_sparse_checkpoint(
    payload: dict, out: str | Path, height: int | None = None, width: int | None = None, accuracy: dict | None = None
) -> tuple[dict, dict[str, float]]:
    """Export a train_sparse checkpoint; returns (contract, parity differences). Parity is checked on a training
    frame of the sparse cache when it is still there and has the export size, else on a zero image."""
    from .errors import AscoreError

    model, detector = model_from_sparse_checkpoint(payload)
    height = height or payload["resolution"][0]
    width = width or payload["resolution"][1]
    config = payload["config"]
    training = {
        **payload["training_data"],
        "iterations": payload["iteration"],
        "resolution": payload["resolution"],
        "last_loss_m": payload.get("last_loss_m"),
        "hardware": payload.get("hardware"),
        "config": {k: config[k] for k in ("batch_size", "lr", "schedule", "seed", "augment", "precision")},
    }
    contract = export_sparse_onnx(model, detector, out, height, width, training=training, accuracy=accuracy)
    image_b1hw = torch.zeros(1, 1, height, width)
    try:
        from .triangulate import load_sparse_cache

        _, samples = load_sparse_cache(Path(config["cache"]))
        if samples and samples[0].image_hw.shape == (height, width):
            image_b1hw = normalise_image(samples[0].image_hw)
    except (AscoreError, OSError):
        pass
    return contract, check_sparse_parity(model, detector, out, image_b1hw)


# ---------------------------------------------------------------------------------------------------------------
# Localization with ONNX Runtime + PoseLib (the Python peer of the server's sparse pipeline).


def default_threshold_px(width: int) -> float:
    """The reference's 12 px at 640x480 in model-input pixels."""
    return REFERENCE_THRESHOLD_PX_AT_640 * width / 640.0


def _session_from_bytes(model_bytes: bytes, threads: int | None):
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(model_bytes, sess_options=options, providers=["CPUExecutionProvider"])


class SparseLocalizer:
    """The file's two halves as separate ONNX Runtime sessions (as the server cuts them): image -> (scores,
    features) and descriptors -> scene_coordinates."""

    def __init__(self, path: str | Path, contract: dict, threads: int | None = None):
        from onnx.utils import Extractor

        self.contract = contract
        self.height, self.width = contract["input"]["height"], contract["input"]["width"]
        self.max_keypoints = contract["detector"]["max_keypoints"]
        self.dim = contract["head"]["shape"][1]
        extractor = Extractor(onnx.load(str(path)))
        image_half = extractor.extract_model([INPUT_NAME], [SCORES_NAME, FEATURES_NAME])
        head_half = extractor.extract_model([DESCRIPTORS_NAME], [OUTPUT_NAME])
        self.image_session = _session_from_bytes(image_half.SerializeToString(), threads)
        self.head_session = _session_from_bytes(head_half.SerializeToString(), threads)

    def run(self, image_hw: np.ndarray) -> dict:
        """keypoints (N, 2) [x, y], descriptors (N, D), coordinates (N, 3) world metres, inference_ms."""
        image_b1hw = (image_hw.astype(np.float32) / 255.0 * 2.0 - 1.0)[None, None]
        started = time.perf_counter()
        scores_b1hw, features_bdhw = self.image_session.run([SCORES_NAME, FEATURES_NAME], {INPUT_NAME: image_b1hw})
        keypoints_n2 = select_keypoints(scores_b1hw[0, 0], self.max_keypoints)
        descriptors_nd = sample_bilinear_np(features_bdhw[0], keypoints_n2)
        padded_kd = np.zeros((self.max_keypoints, self.dim), dtype=np.float32)
        padded_kd[: len(keypoints_n2)] = descriptors_nd
        (coords_k3,) = self.head_session.run([OUTPUT_NAME], {DESCRIPTORS_NAME: padded_kd})
        inference_ms = (time.perf_counter() - started) * 1000.0
        coords_n3 = coords_k3[: len(keypoints_n2)]
        if self.contract.get("scene_offset_applied") != "in_graph":
            coords_n3 = coords_n3 + np.asarray(self.contract["scene_offset"], dtype=np.float32)
        return {
            "keypoints": keypoints_n2,
            "descriptors": descriptors_nd,
            "coordinates": coords_n3,
            "inference_ms": inference_ms,
        }


def localize_frame_sparse(localizer: SparseLocalizer, frame, threshold_px: float, min_inliers: int) -> dict:
    """One held-out frame: the same per-frame record as evaluate.localize_frame, plus the keypoint count."""
    from .data import read_gray_image
    from .evaluate import solve_frame

    width, height = localizer.width, localizer.height
    image_hw = read_gray_image(frame.color_path, expected=frame.intrinsics, size_wh=(width, height))
    out = localizer.run(image_hw)
    points2d_n2 = out["keypoints"].astype(np.float64)
    points3d_n3 = out["coordinates"].astype(np.float64)
    result = solve_frame(
        frame, points2d_n2, points3d_n3, (height, width), threshold_px, min_inliers, out["inference_ms"]
    )
    return {"frame": result["frame"], "keypoints": int(len(points2d_n2)), **result}


def evaluate_sparse(
    model_path: str | Path,
    contract: dict,
    dataset,
    threshold_px: float | None = None,
    min_inliers: int = 10,
    threads: int | None = None,
    progress: bool = True,
) -> dict:
    """Localize every frame of `dataset` with a sparse model; the same report as evaluate.evaluate."""

    from .evaluate import summarise

    localizer = SparseLocalizer(model_path, contract, threads)
    if threshold_px is None:
        threshold_px = default_threshold_px(localizer.width)
    per_frame = [
        localize_frame_sparse(localizer, frame, threshold_px, min_inliers)
        for frame in show_progress(dataset.frames, "evaluate", enabled=progress)
    ]
    return {
        "model": str(model_path),
        "mode": "sparse",
        "dataset": dataset.summary(),
        "solver": {"name": "poselib.estimate_absolute_pose", "threshold_px": threshold_px, "min_inliers": min_inliers},
        "summary": summarise(per_frame),
        "frames": per_frame,
    }
