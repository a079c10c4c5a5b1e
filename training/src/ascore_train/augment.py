"""HSCNet-style augmentation, applied consistently to the image, the coordinate map and its mask.

One random affine warp `target_from_source` (2x3, input pixels) per sample: scale 0.7-1.5, rotation +-30 deg,
shear +-10 deg, translation +-20 % of the image size, about the image centre; brightness +-20 grey levels;
pixels that come from outside the source image are filled with uniform noise.

The coordinate map is not resampled from the cached cell grid (which would shift targets by up to half a cell):
each target cell centre p' is mapped back to its exact source point p = A^-1 p', the depth is read at p
(nearest), and the target is the world point on the ray of p. So a warped target X satisfies
A * project(K_in, camera_from_world * X) = p' exactly; cells whose source lies outside the image or has no depth
are invalid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .targets import cell_centres_px, scene_coordinates_at


@dataclass(frozen=True)
class AugmentConfig:
    brightness_grey: float = 20.0
    scale_range: tuple[float, float] = (0.7, 1.5)
    rotation_deg: float = 30.0
    shear_deg: float = 10.0
    translation_fraction: float = 0.2
    # Share of training samples that are warped at all; the rest are the cached frame as it is (the query
    # distribution). 1.0 = every sample (the reference recipe). See train.TrainingSamples.
    probability: float = 1.0


def random_affine(rng: np.random.Generator, height: int, width: int, config: AugmentConfig) -> np.ndarray:
    """target_from_source, 2x3, about the image centre."""
    scale = rng.uniform(*config.scale_range)
    angle = math.radians(rng.uniform(-config.rotation_deg, config.rotation_deg))
    shear = math.radians(rng.uniform(-config.shear_deg, config.shear_deg))
    tx = rng.uniform(-config.translation_fraction, config.translation_fraction) * width
    ty = rng.uniform(-config.translation_fraction, config.translation_fraction) * height
    rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    shear_matrix = np.array([[1.0, math.tan(shear)], [0.0, 1.0]])
    linear = rotation @ shear_matrix * scale
    centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    offset = centre + np.array([tx, ty]) - linear @ centre
    return np.concatenate([linear, offset[:, None]], axis=1)


def invert_affine(target_from_source: np.ndarray) -> np.ndarray:
    linear_inv = np.linalg.inv(target_from_source[:, :2])
    return np.concatenate([linear_inv, (-linear_inv @ target_from_source[:, 2])[:, None]], axis=1)


def warp_image(
    image_hw: np.ndarray, target_from_source: np.ndarray, rng: np.random.Generator, fill_noise: bool = True
) -> np.ndarray:
    """Bilinear warp of a grayscale image (float32 grey levels out); outside pixels are noise (or 0)."""
    height, width = image_hw.shape
    source_from_target = invert_affine(target_from_source)
    v_t, u_t = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    u_s = source_from_target[0, 0] * u_t + source_from_target[0, 1] * v_t + source_from_target[0, 2]
    v_s = source_from_target[1, 0] * u_t + source_from_target[1, 1] * v_t + source_from_target[1, 2]
    inside = (u_s >= 0) & (u_s <= width - 1) & (v_s >= 0) & (v_s <= height - 1)
    u0 = np.clip(np.floor(u_s).astype(np.int64), 0, width - 2)
    v0 = np.clip(np.floor(v_s).astype(np.int64), 0, height - 2)
    wu = np.clip(u_s - u0, 0.0, 1.0)
    wv = np.clip(v_s - v0, 0.0, 1.0)
    image = image_hw.astype(np.float32)
    warped = (
        image[v0, u0] * (1 - wu) * (1 - wv)
        + image[v0, u0 + 1] * wu * (1 - wv)
        + image[v0 + 1, u0] * (1 - wu) * wv
        + image[v0 + 1, u0 + 1] * wu * wv
    ).astype(np.float32)
    fill = rng.uniform(0.0, 255.0, size=warped.shape).astype(np.float32) if fill_noise else np.zeros_like(warped)
    return np.where(inside, warped, fill)


def warp_targets(
    depth_mm_hw: np.ndarray, k_in: np.ndarray, world_from_camera: np.ndarray, target_from_source: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """coords_3hw, valid_hw of the warped image's cells (see the module docstring)."""
    height, width = depth_mm_hw.shape
    u_t, v_t = cell_centres_px(height, width)
    source_from_target = invert_affine(target_from_source)
    u_s = source_from_target[0, 0] * u_t + source_from_target[0, 1] * v_t + source_from_target[0, 2]
    v_s = source_from_target[1, 0] * u_t + source_from_target[1, 1] * v_t + source_from_target[1, 2]
    points_hw3, valid_hw = scene_coordinates_at(u_s, v_s, depth_mm_hw, k_in, world_from_camera)
    return np.ascontiguousarray(points_hw3.transpose(2, 0, 1), dtype=np.float32), valid_hw


def augment_sample(
    image_hw: np.ndarray,
    depth_mm_hw: np.ndarray,
    k_in: np.ndarray,
    world_from_camera: np.ndarray,
    rng: np.random.Generator,
    config: AugmentConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(image_hw float32 grey levels 0..255, coords_3hw, valid_hw, target_from_source) of one random warp."""
    height, width = image_hw.shape
    target_from_source = random_affine(rng, height, width, config)
    brightness = rng.uniform(-config.brightness_grey, config.brightness_grey)
    image = np.clip(image_hw.astype(np.float32) + brightness, 0.0, 255.0)
    warped_hw = warp_image(image, target_from_source, rng)
    coords_3hw, valid_hw = warp_targets(depth_mm_hw, k_in, world_from_camera, target_from_source)
    return warped_hw, coords_3hw, valid_hw, target_from_source
