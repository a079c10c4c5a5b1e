"""Reference evaluation: ONNX Runtime + PoseLib over held-out frames, with the DSAC*/ACE metrics.

This module owns the Python peer pipeline that the server's benchmarks compare against. Per frame: grayscale,
resize to the contract's input size, normalise, run the ONNX model, pair each cell's scene coordinate with its
pixel (8j+4, 8i+4) in the input image (intrinsics scaled by the resize factor), and solve the pose with
`poselib.estimate_absolute_pose` (LO-RANSAC, 10 px threshold, then its bundle adjustment).

Errors: translation = distance between estimated and true camera centres (cm); rotation = angle of
R_est R_gt^T (deg). Summary (DSAC*/ACE definitions): thresholds are strict (t < X cm and r < Y deg), medians are
the upper median (sorted[n // 2]); a frame that is not localized (no pose, or fewer than `min_inliers` inliers)
counts with infinite error in the medians and fails every threshold.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from .contract import INPUT_NAME, onnx_session, read_contract
from .data import Dataset, Frame, read_gray_image
from .errors import AscoreError, ExportError
from .progress import progress as show_progress
from .targets import cell_centres_px

THRESHOLDS = {
    "pct_5cm_5deg": (5.0, 5.0),
    "pct_2cm_2deg": (2.0, 2.0),
    "pct_10cm_5deg": (10.0, 5.0),
    "pct_1cm_1deg": (1.0, 1.0),
}


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(matrix)
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        rotation = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return rotation


def pose_errors(world_from_camera_est: np.ndarray, world_from_camera_gt: np.ndarray) -> tuple[float, float]:
    """(translation error cm, rotation error deg) between two camera-to-world poses."""
    translation_cm = float(np.linalg.norm(world_from_camera_est[:3, 3] - world_from_camera_gt[:3, 3]) * 100.0)
    # Dataset rotations are orthonormal only to ~2e-4 (7-Scenes), which arccos near 1 would turn into ~1 deg:
    # compare the nearest rotations.
    relative = nearest_rotation(world_from_camera_est[:3, :3]) @ nearest_rotation(world_from_camera_gt[:3, :3]).T
    cos_angle = np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)
    return translation_cm, float(np.degrees(np.arccos(cos_angle)))


def upper_median(values: list[float]) -> float | None:
    if not values:
        return None
    return float(sorted(values)[len(values) // 2])


def summarise(per_frame: list[dict]) -> dict:
    """Summary over frames (see the module docstring for the definitions)."""
    translations = [f["translation_cm"] if f["localized"] else math.inf for f in per_frame]
    rotations = [f["rotation_deg"] if f["localized"] else math.inf for f in per_frame]
    n = len(per_frame)
    summary = {
        "frames": n,
        "localized": sum(1 for f in per_frame if f["localized"]),
        "median_translation_cm": upper_median(translations),
        "median_rotation_deg": upper_median(rotations),
    }
    for key, (cm, deg) in THRESHOLDS.items():
        hits = sum(1 for t, r in zip(translations, rotations, strict=True) if t < cm and r < deg)
        summary[key] = 100.0 * hits / n if n else None
    for key in ("median_translation_cm", "median_rotation_deg"):
        if summary[key] is not None and math.isinf(summary[key]):
            summary[key] = None  # JSON has no infinity: more than half the frames were not localized
    timings = [f["inference_ms"] for f in per_frame]
    summary["median_inference_ms"] = float(np.median(timings)) if timings else None
    summary["definitions"] = (
        "DSAC*/ACE: strict thresholds (t < X cm and r < Y deg), upper median (sorted[n//2]); frames that are not "
        "localized count as infinite error; median null when more than half are not localized"
    )
    return summary


def localize_frame(session, contract: dict, frame: Frame, threshold_px: float, min_inliers: int) -> dict:
    height, width = contract["input"]["height"], contract["input"]["width"]
    image_hw = read_gray_image(frame.color_path, expected=frame.intrinsics, size_wh=(width, height))
    image_b1hw = (image_hw.astype(np.float32) / 255.0 * 2.0 - 1.0)[None, None]
    started = time.perf_counter()
    (coords_b3hw,) = session.run(None, {INPUT_NAME: image_b1hw})
    inference_ms = (time.perf_counter() - started) * 1000.0
    if contract.get("scene_offset_applied") != "in_graph":
        coords_b3hw = coords_b3hw + np.asarray(contract["scene_offset"], dtype=np.float32).reshape(1, 3, 1, 1)
    u_hw, v_hw = cell_centres_px(height, width)
    points2d_n2 = np.stack([u_hw.ravel(), v_hw.ravel()], axis=1)
    points3d_n3 = coords_b3hw[0].reshape(3, -1).T.astype(np.float64)
    return solve_frame(frame, points2d_n2, points3d_n3, (height, width), threshold_px, min_inliers, inference_ms)


def solve_frame(
    frame: Frame,
    points2d_n2: np.ndarray,
    points3d_n3: np.ndarray,
    input_hw: tuple[int, int],
    threshold_px: float,
    min_inliers: int,
    inference_ms: float,
) -> dict:
    """PoseLib on one frame's correspondences (input pixels, world metres; non-finite points dropped) and the
    per-frame record of the report: inliers, timings, and the pose error against the frame's ground truth."""
    import poselib

    height, width = input_hw
    finite = np.all(np.isfinite(points3d_n3), axis=1)
    k = frame.intrinsics.resized(width, height)
    camera = {"model": "PINHOLE", "width": width, "height": height, "params": [k.fx, k.fy, k.cx, k.cy]}
    started = time.perf_counter()
    pose, info = None, {}
    if int(finite.sum()) >= 4:
        pose, info = poselib.estimate_absolute_pose(
            points2d_n2[finite], points3d_n3[finite], camera, {"max_reproj_error": threshold_px}, {}
        )
    pnp_ms = (time.perf_counter() - started) * 1000.0
    inliers = int(info.get("num_inliers", 0))
    result = {
        "frame": frame.name,
        "inliers": inliers,
        "correspondences": int(finite.sum()),
        "inference_ms": inference_ms,
        "pnp_ms": pnp_ms,
        "localized": pose is not None and inliers >= min_inliers,
        "translation_cm": None,
        "rotation_deg": None,
    }
    if result["localized"]:
        camera_from_world = np.eye(4)
        camera_from_world[:3, :3] = np.asarray(pose.R)
        camera_from_world[:3, 3] = np.asarray(pose.t)
        world_from_camera_est = np.linalg.inv(camera_from_world)
        result["translation_cm"], result["rotation_deg"] = pose_errors(world_from_camera_est, frame.world_from_camera)
        result["world_from_camera"] = world_from_camera_est.tolist()
    return result


def evaluate(
    model_path: str | Path,
    dataset: Dataset,
    threshold_px: float | None = None,
    min_inliers: int = 10,
    threads: int | None = None,
    progress: bool = True,
) -> dict:
    """Localize every frame of `dataset` with the model; returns {"model", "dataset", "summary", "frames"}.
    threshold_px None: 10 px for dense models; sparse models go to sparse.evaluate_sparse (12 * width / 640 px)."""

    model_path = Path(model_path)
    if not model_path.is_file():
        raise AscoreError(f"{model_path}: model file does not exist")
    contract = read_contract(model_path)
    if contract.get("mode") == "sparse":
        from .sparse import evaluate_sparse

        return evaluate_sparse(model_path, contract, dataset, threshold_px, min_inliers, threads, progress)
    if threshold_px is None:
        threshold_px = 10.0
    if contract.get("mode") != "dense":
        raise ExportError(f"{model_path}: mode {contract.get('mode')!r} is not supported (dense or sparse)")
    session = onnx_session(model_path, threads)
    per_frame = [
        localize_frame(session, contract, frame, threshold_px, min_inliers)
        for frame in show_progress(dataset.frames, "evaluate", enabled=progress)
    ]
    return {
        "model": str(model_path),
        "dataset": dataset.summary(),
        "solver": {"name": "poselib.estimate_absolute_pose", "threshold_px": threshold_px, "min_inliers": min_inliers},
        "summary": summarise(per_frame),
        "frames": per_frame,
    }


def onnx_predictor(model_path: str | Path, threads: int | None = None):
    """(contract, predict) for a dense ONNX model: predict(image_hw uint8 at the input size) -> coords_3hw, world
    metres (the scene offset added when the graph does not)."""
    contract = read_contract(model_path)
    if contract.get("mode") != "dense":
        raise ExportError(f"{model_path}: the bias check needs a dense model, not {contract.get('mode')!r}")
    session = onnx_session(model_path, threads)
    offset = np.asarray(contract.get("scene_offset", [0.0, 0.0, 0.0]), dtype=np.float32).reshape(3, 1, 1)

    def predict(image_hw: np.ndarray) -> np.ndarray:
        image_b1hw = (image_hw.astype(np.float32) / 255.0 * 2.0 - 1.0)[None, None]
        (coords_b3hw,) = session.run(None, {INPUT_NAME: image_b1hw})
        coords_3hw = coords_b3hw[0]
        return coords_3hw if contract.get("scene_offset_applied") == "in_graph" else coords_3hw + offset

    return contract, predict


def evaluate_bias(
    model_path: str | Path,
    dataset: Dataset,
    threshold_px: float = 10.0,
    threads: int | None = None,
    progress: bool = True,
) -> dict:
    """bias.bias_check of a dense ONNX model on `dataset`'s frames (which need depth: normally the mapping
    frames), targets computed as `prepare` does at the model's input size."""

    from .bias import bias_check
    from .targets import prepare_frame

    contract, predict = onnx_predictor(model_path, threads)
    height, width = contract["input"]["height"], contract["input"]["width"]
    if any(frame.depth_path is None for frame in dataset.frames):
        raise AscoreError("--bias-check needs frames with depth (the model's mapping frames)")
    samples = (
        prepare_frame(frame, height, width) for frame in show_progress(dataset.frames, "bias check", enabled=progress)
    )
    return bias_check(predict, samples, threshold_px)


def write_report(report: dict, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
