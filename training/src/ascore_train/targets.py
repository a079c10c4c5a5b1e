"""Ground-truth scene coordinates per output cell, and their on-disk cache.

This module owns the cell convention and the cache. Cell (i, j) of a model with input H x W is input pixel
(u, v) = (8j + 4, 8i + 4). The input is the colour image resized to W x H, with intrinsics `K_in` = colour K scaled
by the resize factors; input pixel u corresponds to colour pixel u / sx. A cell's target is the point at the
registered depth along the ray of its pixel centre, moved to the world by `world_from_camera`; cells without depth
are invalid.

The cache (`ascore-train prepare`) stores, per frame and per input resolution, `<cache>/<H>x<W>/<frame>.npz` with
the grayscale input image, the registered depth resampled to the input resolution (uint16 mm, nearest, so the
augmentation can recompute exact targets for warped cells), the cell targets and mask, K_in and the pose.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data import Dataset, Frame, Intrinsics, load_color_depth_m, read_gray_image
from .errors import CheckpointError
from .progress import progress as show_progress

STRIDE = 8
CACHE_VERSION = 1


def cell_centres_px(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """u_hw, v_hw: input-pixel coordinates of the cell centres (8j + 4, 8i + 4), float64."""
    if height % STRIDE or width % STRIDE:
        raise ValueError(f"input size {width}x{height} is not a multiple of {STRIDE}")
    v_hw, u_hw = np.meshgrid(
        np.arange(height // STRIDE) * STRIDE + STRIDE // 2,
        np.arange(width // STRIDE) * STRIDE + STRIDE // 2,
        indexing="ij",
    )
    return u_hw.astype(np.float64), v_hw.astype(np.float64)


def resample_depth_nearest_mm(depth_m: np.ndarray, color: Intrinsics, height: int, width: int) -> np.ndarray:
    """Registered depth (metres, colour image size) -> uint16 millimetres at the input size, nearest sample of
    colour pixel (u / sx, v / sy) for input pixel (u, v); 0 = no depth."""
    sx, sy = width / color.width, height / color.height
    u_src = np.clip(np.rint(np.arange(width) / sx).astype(np.int64), 0, color.width - 1)
    v_src = np.clip(np.rint(np.arange(height) / sy).astype(np.int64), 0, color.height - 1)
    sampled_m = depth_m[v_src[:, None], u_src[None, :]]
    return np.clip(np.rint(sampled_m * 1000.0), 0, 65534).astype(np.uint16)


def scene_coordinates_at(
    u_px: np.ndarray,
    v_px: np.ndarray,
    depth_mm_hw: np.ndarray,
    k_in: np.ndarray,
    world_from_camera: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """World points seen at input pixels (u_px, v_px) (any shape, sub-pixel), depth from the nearest pixel of
    `depth_mm_hw` (input resolution), back-projected along the exact ray of (u, v). Returns (xyz_...3, valid_...)."""
    height, width = depth_mm_hw.shape
    ui = np.rint(u_px).astype(np.int64)
    vi = np.rint(v_px).astype(np.int64)
    inside = (u_px >= -0.5) & (u_px < width - 0.5) & (v_px >= -0.5) & (v_px < height - 0.5)
    z_m = np.zeros(u_px.shape, dtype=np.float64)
    z_m[inside] = depth_mm_hw[np.clip(vi[inside], 0, height - 1), np.clip(ui[inside], 0, width - 1)] / 1000.0
    valid = inside & (z_m > 0)
    x_cam = (u_px - k_in[0, 2]) / k_in[0, 0] * z_m
    y_cam = (v_px - k_in[1, 2]) / k_in[1, 1] * z_m
    points_cam = np.stack([x_cam, y_cam, z_m], axis=-1)
    points_world = points_cam @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    points_world[~valid] = 0.0
    return points_world, valid


def cell_targets(
    depth_mm_hw: np.ndarray, k_in: np.ndarray, world_from_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """coords_3hw (float32, metres, world) and valid_hw for the cells of an input of depth_mm_hw's size."""
    height, width = depth_mm_hw.shape
    u_hw, v_hw = cell_centres_px(height, width)
    points_hw3, valid_hw = scene_coordinates_at(u_hw, v_hw, depth_mm_hw, k_in, world_from_camera)
    return np.ascontiguousarray(points_hw3.transpose(2, 0, 1), dtype=np.float32), valid_hw


@dataclass
class FrameSample:
    """One frame prepared for an input of height x width."""

    name: str
    image_hw: np.ndarray  # uint8 grayscale at the input size
    depth_mm_hw: np.ndarray  # uint16 registered depth at the input size, 0 = none
    coords_3hw: np.ndarray  # float32 metres, world frame, per cell
    valid_hw: np.ndarray  # bool per cell
    k_in: np.ndarray  # 3x3 intrinsics of the input image
    world_from_camera: np.ndarray  # 4x4


def prepare_frame(frame: Frame, height: int, width: int) -> FrameSample:
    image_hw = read_gray_image(frame.color_path, expected=frame.intrinsics, size_wh=(width, height))
    depth_m = load_color_depth_m(frame)
    depth_mm_hw = resample_depth_nearest_mm(depth_m, frame.intrinsics, height, width)
    k_in = frame.intrinsics.resized(width, height).matrix()
    coords_3hw, valid_hw = cell_targets(depth_mm_hw, k_in, frame.world_from_camera)
    return FrameSample(frame.name, image_hw, depth_mm_hw, coords_3hw, valid_hw, k_in, frame.world_from_camera)


def cache_dir_for(cache_root: Path, height: int, width: int) -> Path:
    return Path(cache_root) / f"{height}x{width}"


def _cache_file(folder: Path, name: str) -> Path:
    return folder / (name.replace("/", "__") + ".npz")


def save_sample(path: Path, sample: FrameSample) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(
        tmp,
        name=np.array(sample.name),
        image_hw=sample.image_hw,
        depth_mm_hw=sample.depth_mm_hw,
        coords_3hw=sample.coords_3hw,
        valid_hw=sample.valid_hw,
        k_in=sample.k_in,
        world_from_camera=sample.world_from_camera,
    )
    tmp.replace(path)  # atomic: an interrupted prepare never leaves a truncated file under the real name


def load_sample(path: Path) -> FrameSample:
    try:
        with np.load(path) as npz:
            return FrameSample(
                name=str(npz["name"]),
                image_hw=npz["image_hw"],
                depth_mm_hw=npz["depth_mm_hw"],
                coords_3hw=npz["coords_3hw"],
                valid_hw=npz["valid_hw"],
                k_in=npz["k_in"],
                world_from_camera=npz["world_from_camera"],
            )
    except (OSError, KeyError, ValueError) as error:
        raise CheckpointError(
            f"{path}: unreadable cache file ({error}); rerun `ascore-train prepare --force`"
        ) from None


def prepare_cache(
    dataset: Dataset, cache_root: Path, height: int, width: int, force: bool = False, progress: bool = True
) -> Path:
    """Compute and store the targets of every frame; frames already cached are skipped unless `force`."""
    folder = cache_dir_for(cache_root, height, width)
    folder.mkdir(parents=True, exist_ok=True)
    started = time.time()
    valid_cells = total_cells = 0
    for frame in show_progress(dataset.frames, f"prepare {height}x{width}", enabled=progress):
        path = _cache_file(folder, frame.name)
        if path.exists() and not force:
            sample = load_sample(path)
        else:
            sample = prepare_frame(frame, height, width)
            save_sample(path, sample)
        valid_cells += int(sample.valid_hw.sum())
        total_cells += sample.valid_hw.size
    manifest = {
        "version": CACHE_VERSION,
        "height": height,
        "width": width,
        "dataset": dataset.summary(),
        "frames": [f.name for f in dataset.frames],
        "valid_cell_fraction": valid_cells / max(total_cells, 1),
        "seconds": round(time.time() - started, 2),
    }
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return folder


def load_cache(folder: Path) -> tuple[dict, list[FrameSample]]:
    """The manifest and all samples of one cache folder (<cache>/<H>x<W>)."""
    folder = Path(folder)
    manifest_path = folder / "manifest.json"
    if not manifest_path.exists():
        raise CheckpointError(f"{folder}: no manifest.json; run `ascore-train prepare` first")
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("version") != CACHE_VERSION:
        raise CheckpointError(f"{folder}: cache version {manifest.get('version')} != {CACHE_VERSION}; rerun prepare")
    samples = [load_sample(_cache_file(folder, name)) for name in manifest["frames"]]
    return manifest, samples
