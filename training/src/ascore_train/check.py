"""`ascore-train check`: whether a capture folder can be mapped, told before any mapping starts. The server runs
it on every capture upload (issue 17) and answers 422 with its message when it fails, so it reads every pose,
intrinsics and image header but decodes no image, and it imports no torch (it starts in well under a second).

The layouts are the trainer's own (`data.open_dataset`: 7-Scenes, flat frames, DSAC*/ACE, COLMAP text,
transforms.json); poses are checked there (finite, rigid). What this adds: intrinsics finite and positive, every
colour image readable with the size its intrinsics say, a depth map per frame (both mapping methods need depth)
of the depth intrinsics' size, and a split into mapping and held-out frames that leaves enough of each."""

from __future__ import annotations

import math

from PIL import Image, UnidentifiedImageError

from .data import Dataset, Intrinsics
from .errors import DatasetError
from .settings import holdout_split


def _check_intrinsics(k: Intrinsics, where: str) -> None:
    values = (k.fx, k.fy, k.cx, k.cy)
    if not all(math.isfinite(v) for v in values) or k.fx <= 0 or k.fy <= 0 or k.width <= 0 or k.height <= 0:
        raise DatasetError(f"{where}: intrinsics must be finite with positive focal lengths and size, found {values}")


def _image_size(path, what: str) -> tuple[int, int]:
    try:
        with Image.open(path) as image:
            return image.size
    except (OSError, UnidentifiedImageError) as error:
        raise DatasetError(f"{path}: not a readable {what} ({error})") from None


def check_capture(dataset: Dataset, method: str, holdout: str, holdout_gap: int) -> dict:
    """The capture's summary (layout, frame counts, image size) or a DatasetError naming the first bad frame."""
    if not dataset.frames:
        raise DatasetError(f"{dataset.root}: no frames")
    sizes = set()
    for frame in dataset.frames:
        _check_intrinsics(frame.intrinsics, frame.name)
        size = _image_size(frame.color_path, "colour image")
        if size != (frame.intrinsics.width, frame.intrinsics.height):
            raise DatasetError(
                f"{frame.color_path}: {size[0]}x{size[1]}, but its intrinsics are for "
                f"{frame.intrinsics.width}x{frame.intrinsics.height}"
            )
        sizes.add(size)
        if frame.depth_path is None:
            raise DatasetError(f"{frame.name}: no depth map; {method} mapping needs RGB-D frames")
        depth_k = frame.depth_intrinsics or frame.intrinsics
        if frame.depth_intrinsics is not None:
            _check_intrinsics(depth_k, f"{frame.name} (depth)")
        depth_size = _image_size(frame.depth_path, "depth map")
        if depth_size != (depth_k.width, depth_k.height):
            raise DatasetError(
                f"{frame.depth_path}: {depth_size[0]}x{depth_size[1]}, expected {depth_k.width}x{depth_k.height}"
            )
    mapping, held = holdout_split(dataset, holdout, holdout_gap)
    return {
        "layout": dataset.layout,
        "method": method,
        "frames": len(dataset.frames),
        "mapping_frames": len(mapping.frames),
        "heldout_frames": len(held.frames) if held else 0,
        "image_sizes": sorted([w, h] for w, h in sizes),
    }
