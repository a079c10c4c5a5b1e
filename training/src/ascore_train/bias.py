"""Mapping-frame bias check: is a dense model's coordinate map shrunk (or grown) against the ground truth?

On frames with depth targets (normally the frames the model was trained on), per frame:
- a similarity fit (Umeyama, least squares) of the targets onto the predictions over the valid cells,
  prediction ~= s R target + t; `scale` s < 1 means the predicted map is shrunk about its centroid (a model that
  regresses toward the mean), s > 1 grown. The targets are the source because they are exact, so noise in the
  predictions does not bias s (noise in the source of a least-squares fit would pull s down);
- `ray_radius_ratio`: median over valid cells of |pred ray off the optical axis| / |target ray off the axis| in
  the frame's true camera (tan of the angle to the axis; cells within 0.05 of the axis skipped), < 1 when
  predicted rays lie closer to the optical axis;
- the PnP pose (PoseLib, the evaluation's solver) and its camera-centre error expressed in the frame's true
  camera axes (x right, y down, z forward), cm: a shrunk map puts the camera too far away along +z.

Overall: the same fit pooled over all frames' cells, the median and range of the per-frame scales, the mean
camera-axis error. A warning is raised when |overall scale - 1| or |median per-frame scale - 1| exceeds
`SCALE_TOLERANCE` (1 %).
"""

from __future__ import annotations

import math

import numpy as np

from .targets import cell_centres_px

SCALE_TOLERANCE = 0.01
MEAN_AXIS_ERROR_TOLERANCE_CM = 1.0


def similarity_fit(source_n3: np.ndarray, target_n3: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: (s, R, t) minimising sum |target - (s R source + t)|^2."""
    source_n3 = np.asarray(source_n3, dtype=np.float64)
    target_n3 = np.asarray(target_n3, dtype=np.float64)
    if len(source_n3) < 3:
        raise ValueError("a similarity fit needs at least 3 points")
    mu_s, mu_t = source_n3.mean(axis=0), target_n3.mean(axis=0)
    src, dst = source_n3 - mu_s, target_n3 - mu_t
    covariance = dst.T @ src / len(src)
    u, d, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = float((src**2).sum() / len(src))
    scale = float(np.trace(np.diag(d) @ sign) / variance) if variance > 0 else math.nan
    return scale, rotation, mu_t - scale * rotation @ mu_s


def _ray_radius_ratio(pred_n3: np.ndarray, target_n3: np.ndarray, world_from_camera: np.ndarray) -> float | None:
    camera_from_world = np.linalg.inv(world_from_camera)

    def radius(points_n3):
        cam = points_n3 @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.hypot(cam[:, 0], cam[:, 1]) / cam[:, 2], cam[:, 2]

    r_pred, z_pred = radius(pred_n3)
    r_true, _ = radius(target_n3)
    usable = (r_true > 0.05) & (z_pred > 0) & np.isfinite(r_pred)
    return float(np.median(r_pred[usable] / r_true[usable])) if usable.any() else None


def frame_bias(
    name: str,
    pred_3hw: np.ndarray,
    target_3hw: np.ndarray,
    valid_hw: np.ndarray,
    k_in: np.ndarray,
    world_from_camera: np.ndarray,
    threshold_px: float = 10.0,
) -> dict:
    """The per-frame record (see the module docstring). `k_in` is the model input's 3x3 intrinsics."""
    import poselib

    from .evaluate import pose_errors

    _, rows, cols = pred_3hw.shape
    height, width = rows * 8, cols * 8  # the model input
    valid = np.asarray(valid_hw, dtype=bool) & np.all(np.isfinite(pred_3hw), axis=0)
    pred_n3 = pred_3hw[:, valid].T.astype(np.float64)
    target_n3 = target_3hw[:, valid].T.astype(np.float64)
    record = {"frame": name, "cells": int(valid.sum()), "scale": None, "median_cell_error_cm": None}
    record |= {"ray_radius_ratio": None, "localized": False, "camera_axis_error_cm": None}
    if len(pred_n3) >= 3:
        record["scale"] = similarity_fit(target_n3, pred_n3)[0]
        record["median_cell_error_cm"] = float(np.median(np.linalg.norm(pred_n3 - target_n3, axis=1)) * 100.0)
        record["ray_radius_ratio"] = _ray_radius_ratio(pred_n3, target_n3, world_from_camera)
    # PnP on every finite cell, as the evaluation does (the model does not know which cells have depth).
    u_hw, v_hw = cell_centres_px(height, width)
    finite = np.all(np.isfinite(pred_3hw), axis=0)
    points2d = np.stack([u_hw[finite], v_hw[finite]], axis=1)
    points3d = pred_3hw[:, finite].T.astype(np.float64)
    if len(points3d) >= 4:
        camera = {"model": "PINHOLE", "width": width, "height": height}
        camera["params"] = [float(k_in[0, 0]), float(k_in[1, 1]), float(k_in[0, 2]), float(k_in[1, 2])]
        pose, info = poselib.estimate_absolute_pose(points2d, points3d, camera, {"max_reproj_error": threshold_px}, {})
        if pose is not None and int(info.get("num_inliers", 0)) >= 10:
            camera_from_world = np.eye(4)
            camera_from_world[:3, :3] = np.asarray(pose.R)
            camera_from_world[:3, 3] = np.asarray(pose.t)
            world_from_camera_est = np.linalg.inv(camera_from_world)
            offset_world = world_from_camera_est[:3, 3] - world_from_camera[:3, 3]
            record["localized"] = True
            record["camera_axis_error_cm"] = (world_from_camera[:3, :3].T @ offset_world * 100.0).tolist()
            record["translation_cm"], record["rotation_deg"] = pose_errors(world_from_camera_est, world_from_camera)
    return record


def summarise_bias(records: list[dict], pooled_pred_n3: np.ndarray, pooled_target_n3: np.ndarray) -> dict:
    """The overall report with its warnings (see the module docstring)."""
    scales = [r["scale"] for r in records if r["scale"] is not None]
    axes = np.array([r["camera_axis_error_cm"] for r in records if r["localized"]]).reshape(-1, 3)
    ratios = [r["ray_radius_ratio"] for r in records if r["ray_radius_ratio"] is not None]
    errors = [r["median_cell_error_cm"] for r in records if r["median_cell_error_cm"] is not None]
    overall = similarity_fit(pooled_target_n3, pooled_pred_n3)[0] if len(pooled_pred_n3) >= 3 else None
    summary = {
        "frames": len(records),
        "localized": int(len(axes)),
        "overall_scale": overall,
        "median_frame_scale": float(np.median(scales)) if scales else None,
        "frame_scale_range": [float(min(scales)), float(max(scales))] if scales else None,
        "median_ray_radius_ratio": float(np.median(ratios)) if ratios else None,
        "median_cell_error_cm": float(np.median(errors)) if errors else None,
        "mean_camera_axis_error_cm": axes.mean(axis=0).tolist() if len(axes) else None,
        "median_translation_cm": float(np.median([r["translation_cm"] for r in records if r["localized"]]))
        if len(axes)
        else None,
        "definitions": "scale: prediction ~= s R target + t (Umeyama) over valid cells, < 1 = shrunk; camera-axis "
        "error: estimated minus true camera centre in the true camera's axes (x right, y down, z forward), cm; "
        "median_translation_cm here is numpy's median",
    }
    warnings = []
    for key in ("overall_scale", "median_frame_scale"):
        value = summary[key]
        if value is not None and abs(value - 1.0) > SCALE_TOLERANCE:
            warnings.append(
                f"{key} {value:.4f} is off by more than {SCALE_TOLERANCE:.0%}: the coordinate map is "
                f"{'shrunk' if value < 1 else 'grown'} against the targets"
            )
    if summary["mean_camera_axis_error_cm"] is not None:
        worst = max(abs(c) for c in summary["mean_camera_axis_error_cm"])
        if worst > MEAN_AXIS_ERROR_TOLERANCE_CM:
            xyz = ", ".join(f"{c:.2f}" for c in summary["mean_camera_axis_error_cm"])
            warnings.append(f"mean camera-axis position error ({xyz}) cm exceeds {MEAN_AXIS_ERROR_TOLERANCE_CM} cm")
    summary["warnings"] = warnings
    return summary


def bias_check(predict, samples, threshold_px: float = 10.0) -> dict:
    """`predict(image_hw uint8) -> coords_3hw` (world metres) over `samples` (targets.FrameSample at the model's
    input size); returns {"summary", "frames"}."""
    records, pooled_pred, pooled_target = [], [], []
    for sample in samples:
        pred_3hw = np.asarray(predict(sample.image_hw), dtype=np.float64)
        if pred_3hw.shape != sample.coords_3hw.shape:
            raise ValueError(f"{sample.name}: prediction shape {pred_3hw.shape} != targets {sample.coords_3hw.shape}")
        k_in, pose = sample.k_in, sample.world_from_camera
        record = frame_bias(sample.name, pred_3hw, sample.coords_3hw, sample.valid_hw, k_in, pose, threshold_px)
        records.append(record)
        valid = sample.valid_hw & np.all(np.isfinite(pred_3hw), axis=0)
        pooled_pred.append(pred_3hw[:, valid].T)
        pooled_target.append(sample.coords_3hw[:, valid].T.astype(np.float64))
    pooled_pred_n3 = np.concatenate(pooled_pred) if pooled_pred else np.zeros((0, 3))
    pooled_target_n3 = np.concatenate(pooled_target) if pooled_target else np.zeros((0, 3))
    return {"summary": summarise_bias(records, pooled_pred_n3, pooled_target_n3), "frames": records}


def format_bias(summary: dict) -> str:
    """One-paragraph human summary for the CLI."""

    def fmt(value, spec=".4f"):
        return "n/a" if value is None else format(value, spec)

    axes = summary["mean_camera_axis_error_cm"]
    axes_text = "n/a" if axes is None else "(" + ", ".join(f"{c:.2f}" for c in axes) + ") cm"
    scale_range = summary["frame_scale_range"]
    range_text = "n/a" if scale_range is None else f"{scale_range[0]:.4f}-{scale_range[1]:.4f}"
    lines = [
        f"bias check on {summary['frames']} frames ({summary['localized']} localized): "
        f"overall scale {fmt(summary['overall_scale'])}, per-frame median {fmt(summary['median_frame_scale'])} "
        f"(range {range_text}), ray radius ratio {fmt(summary['median_ray_radius_ratio'])}, "
        f"median cell error {fmt(summary['median_cell_error_cm'], '.2f')} cm, "
        f"mean camera-axis error (x, y, z) {axes_text}"
    ]
    lines += [f"warning: {w}" for w in summary["warnings"]]
    return "\n".join(lines)
