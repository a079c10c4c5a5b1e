"""Sparse ground truth from posed RGB frames: Harris keypoints matched between neighbouring frames, tracks
triangulated with the poses held fixed, written as the sparse cache (`ascore-train triangulate`).

Depth is never used to make the points; when the frames have depth it only checks them (the report's `depth_check`).

Pipeline, all positions in pixels of the model input image (H x W, intrinsics K_in = K.resized(W, H)):
1. Per frame: grayscale at H x W (the dense cache's resize), keypoints from the detector (`detector.py`), and an
   NCC descriptor per keypoint: a patch_size x patch_size patch, bilinearly sampled from the image read at
   patch_scale x the model resolution around the keypoint, minus its mean, divided by its norm. For the geometry
   (steps 3-5) each keypoint gets a sub-pixel position: with harris_subpixel (the default) the vertex of a
   parabola through the Harris response in x and in y (on RedKitchen it cut the median epipolar distance of
   matches from 0.35 to 0.25 px); with refine_scale > 0 instead a cornerSubPix-style refinement on the image read
   at refine_scale x the model resolution (exact on synthetic corners, but worse than the parabola on real frames).
2. Neighbours from the known poses: for each frame the `neighbours` nearest frames by camera centre whose baseline
   is at least min_baseline_m and whose viewing directions differ by at most max_view_angle_deg.
3. Matches per pair: appearance matches are mutual nearest neighbours by NCC with NCC >= min_ncc and the
   ratio test (distance sqrt(2 - 2 NCC) of the best below `ratio` times the second best, both directions). A match
   is kept when the keypoints lie within max_epipolar_px of each other's epipolar lines (both directions) under
   the known poses and its two-view midpoint lies in front of both cameras. With `guided` the nearest-neighbour
   search itself runs only over keypoints within the epipolar band (more matches, but on RedKitchen less accurate
   than the default unguided search); the unguided appearance matches are still counted for the pose check.
4. Tracks: union-find over the kept matches, best NCC first; a union that would give a track two keypoints of
   one frame is refused (such a track would mix two points), so no track holds two keypoints of one frame.
5. Points: multi-view DLT on normalised coordinates, then Levenberg-Marquardt on the pixel reprojection error with
   the poses fixed; the worst observation of a track is dropped while it is above max_reprojection_px (a track
   keeps at least 2). A point is kept if it is in front of every camera that sees it, its largest triangulation
   angle is at least min_angle_deg, every reprojection error is below max_reprojection_px and its position is
   well determined: the 1-sigma length of its worst axis, sqrt of the largest eigenvalue of
   pixel_sigma_px^2 (J^T J)^-1 for independent pixel noise of pixel_sigma_px, is at most max_point_sigma_m
   (metres) and, if max_relative_sigma > 0, at most that share of its median depth in the cameras that see it
   (0 turns either limit off). At 120x160 on RedKitchen (f = 131 px, 10-25 cm of camera travel per 40-frame block)
   depth is the weak direction: without these limits the median error against depth was 7.2 cm for 49 % of the
   keypoints; with 3 cm 3.8 cm for 21 %; with 2 % of the depth instead 4.9 cm for 22 % (far points kept).
Each keypoint of a kept track gets a point, every other keypoint NaN. With point_on_keypoint_ray (the default) that
point is on the keypoint's own pixel ray at the depth of the track's point in that camera (the surface point seen at
the keypoint pixel, as the dense targets; the Harris maximum sits up to ~1 px from the sub-pixel corner the track
triangulates); otherwise it is the track's point itself.

Lens distortion (Intrinsics.distortion, OpenCV k1 k2 p1 p2 k3): keypoints are undistorted (iteratively) before
steps 3-5; the stored keypoints are the detector's (distorted image) positions.

Pose check: for every frame the share of the appearance matches (unguided) over all its pairs that are consistent
with the poses (epipolar band and in front of both cameras). Frames with at least min_pair_matches appearance
matches and a share below min_epipolar_share have poses that disagree with their images. On the RedKitchen mapping
frames the lowest share of a frame is 0.125 (median 0.73); with the poses shuffled between frames the median is
0.005 and the largest 0.235. If such frames are more than max_bad_pose_share of the frames the run stops naming
them; otherwise they are left out of the tracks (no points) and listed in the report.

Cache: `<cache>/sparse-<H>x<W>/` with manifest.json (frames, resolution, detector config, matching options,
report, per-frame counts) and one `<frame>.npz` per frame (image_hw uint8, keypoints_xy_px float32 (N, 2),
points_world_m float32 (N, 3) with NaN rows, k_in float64 3x3, world_from_camera float64 4x4). It is computed in
memory, written to a temporary folder beside the target and renamed into place: an error leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from .data import Dataset, Frame, Intrinsics, load_color_depth_m, read_gray_image
from .detector import DetectorConfig, HarrisDetector, normalise_image, select_keypoints
from .errors import CheckpointError, DatasetError
from .progress import progress as show_progress
from .targets import resample_depth_nearest_mm

SPARSE_CACHE_VERSION = 1


class TriangulationError(DatasetError):
    """The frames do not give enough matched, triangulated keypoints."""


class PoseMismatchError(DatasetError):
    """The poses disagree with the images (matches do not follow the epipolar geometry of the poses)."""


@dataclass(frozen=True)
class MatchConfig:
    neighbours: int = 8
    wide_neighbours: int = 4
    wide_spacing_m: float = 0.1
    min_baseline_m: float = 0.05
    max_baseline_m: float = 1.0
    max_view_angle_deg: float = 30.0
    patch_scale: int = 2
    patch_size: int = 15
    refine_scale: int = 0
    harris_subpixel: bool = True
    refine_window: int = 5
    max_refine_shift_px: float = 2.0
    min_ncc: float = 0.7
    ratio: float = 0.9
    guided: bool = False
    max_epipolar_px: float = 1.5
    max_reprojection_px: float = 1.5
    min_angle_deg: float = 2.0
    pixel_sigma_px: float = 0.5
    max_point_sigma_m: float = 0.03
    max_relative_sigma: float = 0.0
    point_on_keypoint_ray: bool = True
    min_tracks: int = 20
    min_pair_matches: int = 12
    min_epipolar_share: float = 0.1
    max_bad_pose_share: float = 0.05

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> MatchConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})


@dataclass
class SparseSample:
    """One frame of the sparse cache."""

    name: str
    image_hw: np.ndarray  # uint8 grayscale at the model input size
    keypoints_xy_px: np.ndarray  # float32 (N, 2) detector keypoints [x, y]
    points_world_m: np.ndarray  # float32 (N, 3), NaN rows where the keypoint got no point
    k_in: np.ndarray  # float64 3x3 at the model input size
    world_from_camera: np.ndarray  # float64 4x4


@dataclass
class _View:
    frame: Frame
    image_hw: np.ndarray
    keypoints: np.ndarray  # (N, 2) float32, detector positions
    undistorted: np.ndarray  # (N, 2) float64, the keypoints as pinhole pixel positions (K_in)
    observed: np.ndarray  # (N, 2) float64, sub-pixel refined pinhole positions (K_in) used for the geometry
    descriptors: np.ndarray  # (N, P*P) float32, unit norm; zero rows = no descriptor
    k_in: np.ndarray
    rotation_cw: np.ndarray  # camera_from_world rotation
    translation_cw: np.ndarray
    centre: np.ndarray
    direction: np.ndarray  # optical axis in the world


# ------------------------------------------------------------------------------------------------ geometry


def undistort_pixels(xy: np.ndarray, intrinsics: Intrinsics, iterations: int = 20) -> np.ndarray:
    """Pixels of the distorted image -> pixels of the ideal pinhole image with the same K (OpenCV model)."""
    xy = np.asarray(xy, dtype=np.float64)
    if not intrinsics.has_distortion:
        return xy.copy()
    k1, k2, p1, p2, k3 = intrinsics.distortion
    xd = (xy[:, 0] - intrinsics.cx) / intrinsics.fx
    yd = (xy[:, 1] - intrinsics.cy) / intrinsics.fy
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):  # fixed point, as cv2.undistortPoints
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return np.stack([x * intrinsics.fx + intrinsics.cx, y * intrinsics.fy + intrinsics.cy], axis=1)


def distort_pixels(xy: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Ideal pinhole pixels -> pixels of the distorted image (OpenCV model); the inverse of undistort_pixels."""
    xy = np.asarray(xy, dtype=np.float64)
    k1, k2, p1, p2, k3 = intrinsics.distortion
    x = (xy[:, 0] - intrinsics.cx) / intrinsics.fx
    y = (xy[:, 1] - intrinsics.cy) / intrinsics.fy
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd * intrinsics.fx + intrinsics.cx, yd * intrinsics.fy + intrinsics.cy], axis=1)


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def fundamental_matrix(a: _View, b: _View) -> np.ndarray:
    """F with x_b^T F x_a = 0 for pinhole pixels of the two views."""
    rotation = b.rotation_cw @ a.rotation_cw.T  # b_from_a
    translation = b.translation_cw - rotation @ a.translation_cw
    essential = _skew(translation) @ rotation
    return np.linalg.inv(b.k_in).T @ essential @ np.linalg.inv(a.k_in)


def epipolar_distances_px(f: np.ndarray, xy_a: np.ndarray, xy_b: np.ndarray) -> np.ndarray:
    """(Na, Nb) matrix: the larger of the two point-to-epipolar-line distances (pixels) for every pair."""
    ha = np.concatenate([xy_a, np.ones((len(xy_a), 1))], axis=1)
    hb = np.concatenate([xy_b, np.ones((len(xy_b), 1))], axis=1)
    lines_b = ha @ f.T  # lines in b of the points of a, (Na, 3)
    lines_a = hb @ f  # lines in a of the points of b, (Nb, 3)
    algebraic = ha @ f.T @ hb.T  # (Na, Nb) = x_b^T F x_a
    norm_b = np.hypot(lines_b[:, 0], lines_b[:, 1])[:, None]
    norm_a = np.hypot(lines_a[:, 0], lines_a[:, 1])[None, :]
    return np.maximum(np.abs(algebraic) / np.maximum(norm_b, 1e-12), np.abs(algebraic) / np.maximum(norm_a, 1e-12))


# ------------------------------------------------------------------------------------------------ per frame


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    height, width = image.shape
    x = np.clip(x, 0, width - 1)
    y = np.clip(y, 0, height - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), width - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), height - 2)
    fx, fy = x - x0, y - y0
    top = image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx
    bottom = image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def patch_descriptors(image: np.ndarray, xy_model: np.ndarray, scale: int, size: int) -> np.ndarray:
    """Unit-norm, zero-mean patches (N, size*size) from `image` (the frame at `scale` x the model resolution)
    around model pixels xy_model; rows of zeros where the patch leaves the image or is flat."""
    image = image.astype(np.float32)
    # PIL resizes map pixel centres as (x + 0.5) * s - 0.5 between the two images.
    cx = (xy_model[:, 0] + 0.5) * scale - 0.5
    cy = (xy_model[:, 1] + 0.5) * scale - 0.5
    offsets = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    oy, ox = np.meshgrid(offsets, offsets, indexing="ij")
    px = cx[:, None] + ox.reshape(1, -1)
    py = cy[:, None] + oy.reshape(1, -1)
    patches = _bilinear(image, px, py).astype(np.float32)
    patches -= patches.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(patches, axis=1, keepdims=True)
    height, width = image.shape
    inside = (px.min(axis=1) >= 0) & (py.min(axis=1) >= 0) & (px.max(axis=1) <= width - 1)
    inside &= py.max(axis=1) <= height - 1
    good = inside & (norm[:, 0] > 1e-3 * size * size)
    patches = np.where(good[:, None], patches / np.maximum(norm, 1e-12), 0.0)
    return patches.astype(np.float32)


def harris_subpixel(response_hw: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Keypoints moved to the vertex of a parabola through the Harris response at the keypoint and its two
    neighbours, separately in x and y (offsets clipped to +-0.5 px)."""
    if len(keypoints) == 0:
        return np.zeros((0, 2))
    height, width = response_hw.shape
    x = np.clip(keypoints[:, 0].astype(np.int64), 1, width - 2)
    y = np.clip(keypoints[:, 1].astype(np.int64), 1, height - 2)
    centre = response_hw[y, x]

    def offset(minus, plus):
        curvature = minus - 2 * centre + plus
        with np.errstate(divide="ignore", invalid="ignore"):
            delta = np.where(curvature < 0, 0.5 * (minus - plus) / curvature, 0.0)
        return np.clip(np.nan_to_num(delta), -0.5, 0.5)

    dx = offset(response_hw[y, x - 1], response_hw[y, x + 1])
    dy = offset(response_hw[y - 1, x], response_hw[y + 1, x])
    return keypoints.astype(np.float64) + np.stack([dx, dy], axis=1)


def refine_corners(
    image: np.ndarray, xy_model: np.ndarray, scale: int, model_per_original: float, window: int, max_shift_px: float
) -> np.ndarray:
    """Sub-pixel corner positions (as cv2.cornerSubPix: the point q with sum_p w g g^T (p - q) = 0 over a Gaussian
    window) on `image`, the frame read at `scale` x the model resolution, around the integer model keypoints.
    Returns K_in pixel positions (the model intrinsics' convention u = s * u_original, s = model_per_original);
    keypoints whose refinement fails or moves more than max_shift_px (model pixels) keep their detector position,
    expressed in the same convention."""
    if len(xy_model) == 0:
        return np.zeros((0, 2))
    image = image.astype(np.float64)
    # Model pixel x holds the content of pixel (x + 0.5) * scale - 0.5 of the refine image (PIL resize centres).
    start = (xy_model + 0.5) * scale - 0.5
    q = start.copy()
    offsets = np.arange(-window - 1, window + 2, dtype=np.float64)
    oy, ox = np.meshgrid(offsets, offsets, indexing="ij")
    inner = (slice(1, -1), slice(1, -1))
    wy, wx = oy[inner], ox[inner]
    weights = np.exp(-(wx**2 + wy**2) / (2.0 * (window / 2.0) ** 2)).reshape(1, -1)
    ok = np.ones(len(q), dtype=bool)
    for _ in range(10):
        patch = _bilinear(image, q[:, 0, None, None] + ox[None], q[:, 1, None, None] + oy[None])
        gx = ((patch[:, 1:-1, 2:] - patch[:, 1:-1, :-2]) / 2.0).reshape(len(q), -1)
        gy = ((patch[:, 2:, 1:-1] - patch[:, :-2, 1:-1]) / 2.0).reshape(len(q), -1)
        a11 = (weights * gx * gx).sum(1)
        a12 = (weights * gx * gy).sum(1)
        a22 = (weights * gy * gy).sum(1)
        px, py = wx.reshape(1, -1), wy.reshape(1, -1)
        b1 = (weights * (gx * gx * px + gx * gy * py)).sum(1)
        b2 = (weights * (gx * gy * px + gy * gy * py)).sum(1)
        det = a11 * a22 - a12 * a12
        good = det > 1e-9 * np.maximum((a11 + a22) ** 2, 1e-30)
        safe = np.where(good, det, 1.0)
        step = np.stack([(a22 * b1 - a12 * b2) / safe, (a11 * b2 - a12 * b1) / safe], axis=1)
        step[~good] = 0.0
        ok &= good
        q += step
        if np.abs(step).max(initial=0.0) < 1e-3:
            break
    moved = np.abs(q - start).max(axis=1) > max_shift_px * scale
    q = np.where((ok & ~moved & np.all(np.isfinite(q), axis=1))[:, None], q, start)
    # Refine-image pixel -> original pixel -> K_in units.
    original = (q + 0.5) / (scale * model_per_original) - 0.5
    return original * model_per_original


def _prepare_view(frame: Frame, height: int, width: int, detector: HarrisDetector, match: MatchConfig) -> _View:
    if frame.intrinsics is None:
        raise DatasetError(f"frame {frame.name}: no camera intrinsics; the capture must give fx, fy, cx, cy")
    image_hw = read_gray_image(frame.color_path, expected=frame.intrinsics, size_wh=(width, height))
    with torch.no_grad():
        scores = detector(normalise_image(image_hw))[0, 0]
    keypoints = select_keypoints(scores, detector.config.max_keypoints)
    intrinsics_in = frame.intrinsics.resized(width, height)
    undistorted = undistort_pixels(keypoints, intrinsics_in)
    if match.refine_scale > 0:
        refine_image = read_gray_image(
            frame.color_path, size_wh=(width * match.refine_scale, height * match.refine_scale)
        )
        refined = refine_corners(
            refine_image,
            keypoints.astype(np.float64),
            match.refine_scale,
            width / frame.intrinsics.width,
            match.refine_window,
            match.max_refine_shift_px,
        )
        observed = undistort_pixels(refined, intrinsics_in)
    elif match.harris_subpixel:
        with torch.no_grad():
            response = detector.response(normalise_image(image_hw))[0, 0].numpy().astype(np.float64)
        observed = undistort_pixels(harris_subpixel(response, keypoints), intrinsics_in)
    else:
        observed = undistorted
    patch_image = read_gray_image(frame.color_path, size_wh=(width * match.patch_scale, height * match.patch_scale))
    descriptors = patch_descriptors(patch_image, keypoints.astype(np.float64), match.patch_scale, match.patch_size)
    pose = np.asarray(frame.world_from_camera, dtype=np.float64)
    camera_from_world = np.linalg.inv(pose)
    return _View(
        frame=frame,
        image_hw=image_hw,
        keypoints=keypoints,
        undistorted=undistorted,
        observed=observed,
        descriptors=descriptors,
        k_in=intrinsics_in.matrix(),
        rotation_cw=camera_from_world[:3, :3],
        translation_cw=camera_from_world[:3, 3],
        centre=pose[:3, 3].copy(),
        direction=pose[:3, 2] / np.linalg.norm(pose[:3, 2]),
    )


# ------------------------------------------------------------------------------------------------ matching


def neighbour_pairs(views: list[_View], match: MatchConfig) -> list[tuple[int, int]]:
    """Unordered frame pairs (i < j). Eligible partners of a frame are between min_baseline_m and max_baseline_m
    away with a viewing direction within max_view_angle_deg. Each frame takes its `neighbours` nearest eligible
    partners, then up to `wide_neighbours` farther ones, nearest first, each at least wide_spacing_m from every
    partner already taken (wide baselines for the triangulation angle, e.g. another pass over the same place)."""
    centres = np.stack([v.centre for v in views])
    directions = np.stack([v.direction for v in views])
    distance = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    cos_angle = np.clip(directions @ directions.T, -1.0, 1.0)
    eligible = (distance >= match.min_baseline_m) & (cos_angle >= np.cos(np.radians(match.max_view_angle_deg)))
    eligible &= distance <= match.max_baseline_m
    pairs = set()
    for i in range(len(views)):
        candidates = np.flatnonzero(eligible[i])
        candidates = candidates[np.argsort(distance[i, candidates], kind="stable")]
        chosen = [int(j) for j in candidates[: match.neighbours]]
        wide: list[int] = []
        for j in candidates[match.neighbours :]:  # farther ones, spread out: wide_spacing_m from every chosen one
            if len(wide) == match.wide_neighbours:
                break
            if all(distance[j, c] >= match.wide_spacing_m for c in chosen + wide):
                wide.append(int(j))
        chosen += wide
        pairs |= {(min(i, j), max(i, j)) for j in chosen}
    return sorted(pairs)


def _mutual_ratio_matches(similarity: np.ndarray, match: MatchConfig) -> np.ndarray:
    """(M, 2) index pairs: mutual best by similarity, NCC >= min_ncc, ratio test in both directions.
    Entries of -inf are excluded candidates."""
    if similarity.shape[0] < 1 or similarity.shape[1] < 1:
        return np.zeros((0, 2), dtype=np.int64)
    best_ab = np.argmax(similarity, axis=1)
    best_ba = np.argmax(similarity, axis=0)
    rows = np.arange(similarity.shape[0])
    mutual = best_ba[best_ab] == rows
    best = similarity[rows, best_ab]
    keep = mutual & (best >= match.min_ncc)

    def second_best(sim: np.ndarray, best_index: np.ndarray) -> np.ndarray:
        if sim.shape[1] < 2:
            return np.full(sim.shape[0], -np.inf)
        masked = sim.copy()
        masked[np.arange(sim.shape[0]), best_index] = -np.inf
        return masked.max(axis=1)

    def distance(ncc: np.ndarray) -> np.ndarray:
        return np.sqrt(np.maximum(2.0 - 2.0 * ncc, 0.0))

    second_ab = second_best(similarity, best_ab)
    second_ba = second_best(similarity.T, best_ba)[best_ab]
    ok_ab = distance(best) < match.ratio * distance(second_ab)
    ok_ba = distance(best) < match.ratio * distance(second_ba)
    keep &= ok_ab & ok_ba
    return np.stack([rows[keep], best_ab[keep]], axis=1)


def in_front_of_both(a: _View, b: _View, pairs: np.ndarray) -> np.ndarray:
    """Whether the midpoint triangulation of each match lies in front of both cameras (the epipolar check alone
    cannot tell a baseline from its reverse)."""
    if len(pairs) == 0:
        return np.zeros(0, dtype=bool)

    def rays(view: _View, xy: np.ndarray) -> np.ndarray:
        k = view.k_in
        camera = np.stack([(xy[:, 0] - k[0, 2]) / k[0, 0], (xy[:, 1] - k[1, 2]) / k[1, 1], np.ones(len(xy))], axis=1)
        return camera @ view.rotation_cw  # world directions with camera z = 1: R^T x for each row

    da, db = rays(a, a.observed[pairs[:, 0]]), rays(b, b.observed[pairs[:, 1]])
    w = a.centre - b.centre
    aa, bb, ab = (da * da).sum(1), (db * db).sum(1), (da * db).sum(1)
    wa, wb = (w * da).sum(1), (w * db).sum(1)
    denominator = aa * bb - ab * ab
    with np.errstate(divide="ignore", invalid="ignore"):
        depth_a = (ab * wb - bb * wa) / denominator
        depth_b = (aa * wb - ab * wa) / denominator
    return (denominator > 1e-12) & (depth_a > 0) & (depth_b > 0)


def match_pair(a: _View, b: _View, match: MatchConfig) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(kept matches (M, 2), their NCC, appearance matches, of them consistent with the geometry: within
    max_epipolar_px of the epipolar lines and triangulating in front of both cameras)."""
    similarity = a.descriptors @ b.descriptors.T
    no_descriptor = (np.abs(a.descriptors).sum(axis=1) == 0)[:, None] | (np.abs(b.descriptors).sum(axis=1) == 0)[None]
    similarity = np.where(no_descriptor, -np.inf, similarity)
    epipolar = epipolar_distances_px(fundamental_matrix(a, b), a.observed, b.observed)
    in_band = epipolar <= match.max_epipolar_px
    appearance = _mutual_ratio_matches(similarity, match)
    consistent = in_band[appearance[:, 0], appearance[:, 1]] if len(appearance) else np.zeros(0, dtype=bool)
    consistent &= in_front_of_both(a, b, appearance)
    if match.guided:
        kept = _mutual_ratio_matches(np.where(in_band, similarity, -np.inf), match)
        kept = kept[in_front_of_both(a, b, kept)]
    else:
        kept = appearance[consistent]
    ncc = similarity[kept[:, 0], kept[:, 1]] if len(kept) else np.zeros(0)
    return kept, ncc, len(appearance), int(consistent.sum())


# ------------------------------------------------------------------------------------------------ tracks


def build_tracks(matches: list[tuple[int, int, np.ndarray, np.ndarray]], offsets: np.ndarray) -> list[np.ndarray]:
    """Tracks (arrays of global keypoint ids, >= 2 each) by union-find over the matches, best NCC first. A union
    that would put two keypoints of one frame into a track is refused (that match contradicts the track), so no
    track holds two keypoints of one frame."""
    total = int(offsets[-1])
    parent = np.arange(total)
    frames_of_root: dict[int, set[int]] = {}
    frame_of = np.searchsorted(offsets, np.arange(total), side="right") - 1

    def find(i: int) -> int:
        root = i
        while parent[root] != root:
            root = parent[root]
        while parent[i] != root:
            parent[i], i = root, parent[i]
        return root

    edges = []
    for i, j, pairs, ncc in matches:
        for (ka, kb), score in zip(pairs, ncc, strict=True):
            edges.append((-float(score), int(offsets[i] + ka), int(offsets[j] + kb)))
    edges.sort()
    for _, a, b in edges:
        ra, rb = find(a), find(b)
        if ra == rb:
            continue
        fa = frames_of_root.get(ra, {int(frame_of[ra])})
        fb = frames_of_root.get(rb, {int(frame_of[rb])})
        if fa & fb:
            continue
        if len(fa) < len(fb):
            ra, rb, fa, fb = rb, ra, fb, fa
        parent[rb] = ra
        fa |= fb
        frames_of_root[ra] = fa
        frames_of_root.pop(rb, None)
    roots = np.array([find(k) for k in range(total)])
    order = np.argsort(roots, kind="stable")
    boundaries = np.flatnonzero(np.diff(roots[order])) + 1
    tracks = []
    for group in np.split(order, boundaries):
        if len(group) >= 2 and len(np.unique(frame_of[group])) == len(group):
            tracks.append(group)
    return tracks


# ------------------------------------------------------------------------------------------------ points


@dataclass
class _Observations:
    track: np.ndarray  # (M,) track index
    frame: np.ndarray  # (M,) view index
    keypoint: np.ndarray  # (M,) keypoint index within the view
    xy: np.ndarray  # (M, 2) pinhole pixels


def _project(views, obs: _Observations, points: np.ndarray):
    """Camera coordinates (M, 3) and pixels (M, 2) of each observation's track point."""
    rotations = np.stack([views[f].rotation_cw for f in range(len(views))])
    translations = np.stack([views[f].translation_cw for f in range(len(views))])
    ks = np.stack([views[f].k_in for f in range(len(views))])
    r, t, k = rotations[obs.frame], translations[obs.frame], ks[obs.frame]
    camera = np.einsum("mij,mj->mi", r, points[obs.track]) + t
    z = camera[:, 2]
    safe_z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    u = k[:, 0, 0] * camera[:, 0] / safe_z + k[:, 0, 2]
    v = k[:, 1, 1] * camera[:, 1] / safe_z + k[:, 1, 2]
    return camera, np.stack([u, v], axis=1), r, k


def triangulate_dlt(views, obs: _Observations, n_tracks: int) -> np.ndarray:
    """Multi-view DLT per track on normalised coordinates; (T, 3), NaN where degenerate."""
    ks = np.stack([v.k_in for v in views])
    k = ks[obs.frame]
    xn = (obs.xy[:, 0] - k[:, 0, 2]) / k[:, 0, 0]
    yn = (obs.xy[:, 1] - k[:, 1, 2]) / k[:, 1, 1]
    projections = np.stack([np.concatenate([v.rotation_cw, v.translation_cw[:, None]], axis=1) for v in views])
    p = projections[obs.frame]  # (M, 3, 4)
    row_x = xn[:, None] * p[:, 2] - p[:, 0]
    row_y = yn[:, None] * p[:, 2] - p[:, 1]
    ata = np.zeros((n_tracks, 4, 4))
    np.add.at(ata, obs.track, row_x[:, :, None] * row_x[:, None, :] + row_y[:, :, None] * row_y[:, None, :])
    _, vectors = np.linalg.eigh(ata)
    solution = vectors[:, :, 0]
    w = solution[:, 3]
    points = solution[:, :3] / np.where(np.abs(w) < 1e-12, np.nan, w)[:, None]
    return points


def _normal_equations(views, obs: _Observations, points: np.ndarray, camera=None, residual=None):
    """Per track J^T J (T, 3, 3) and J^T r (T, 3) of the pixel reprojection residuals."""
    n_tracks = len(points)
    projected_camera, uv, r, k = _project(views, obs, points)
    if camera is None:
        camera, residual = projected_camera, uv - obs.xy
    z = camera[:, 2]
    z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    # d(u, v)/dX = diag(fx, fy) (R[0:2] / z - camera[0:2] R[2] / z^2)
    j_u = k[:, 0, 0, None] * (r[:, 0] / z[:, None] - camera[:, 0, None] * r[:, 2] / (z * z)[:, None])
    j_v = k[:, 1, 1, None] * (r[:, 1] / z[:, None] - camera[:, 1, None] * r[:, 2] / (z * z)[:, None])
    jtj = np.zeros((n_tracks, 3, 3))
    jtr = np.zeros((n_tracks, 3))
    np.add.at(jtj, obs.track, j_u[:, :, None] * j_u[:, None, :] + j_v[:, :, None] * j_v[:, None, :])
    np.add.at(jtr, obs.track, j_u * residual[:, 0, None] + j_v * residual[:, 1, None])
    return jtj, jtr


def point_sigma_m(views, obs: _Observations, points: np.ndarray, pixel_sigma_px: float) -> np.ndarray:
    """1-sigma length (metres) of each point's largest error axis for independent pixel noise of pixel_sigma_px."""
    jtj, _ = _normal_equations(views, obs, np.where(np.isfinite(points), points, 0.0))
    eigenvalues = np.linalg.eigvalsh(jtj)[:, 0]
    return pixel_sigma_px / np.sqrt(np.maximum(eigenvalues, 1e-18))


def refine_points(views, obs: _Observations, points: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Levenberg-Marquardt per point on the pixel reprojection error, poses fixed (vectorised over tracks)."""
    points = points.copy()
    n_tracks = len(points)
    damping = np.full(n_tracks, 1e-3)

    def cost_of(pts):
        camera, uv, _, _ = _project(views, obs, pts)
        residual = uv - obs.xy
        cost = np.zeros(n_tracks)
        np.add.at(cost, obs.track, (residual**2).sum(axis=1))
        cost[~np.isfinite(cost)] = np.inf
        return cost, camera, residual

    cost, camera, residual = cost_of(points)
    for _ in range(iterations):
        jtj, jtr = _normal_equations(views, obs, points, camera, residual)
        diagonal = np.einsum("tii->ti", jtj)
        system = jtj + (damping[:, None] * (diagonal + 1e-9))[:, :, None] * np.eye(3)[None]
        finite = np.all(np.isfinite(system), axis=(1, 2)) & np.all(np.isfinite(jtr), axis=1)
        step = np.zeros_like(points)
        if finite.any():
            try:
                step[finite] = -np.linalg.solve(system[finite], jtr[finite][:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:
                step[finite] = -(np.linalg.pinv(system[finite]) @ jtr[finite][:, :, None])[:, :, 0]
        candidate = points + step
        new_cost, new_camera, new_residual = cost_of(candidate)
        better = new_cost < cost
        points[better] = candidate[better]
        cost[better] = new_cost[better]
        damping = np.where(better, damping * 0.3, damping * 10.0)
        observation_better = better[obs.track]
        camera = np.where(observation_better[:, None], new_camera, camera)
        residual = np.where(observation_better[:, None], new_residual, residual)
    return points


def _max_triangulation_angle_deg(views, obs: _Observations, points: np.ndarray) -> np.ndarray:
    centres = np.stack([v.centre for v in views])
    rays = points[obs.track] - centres[obs.frame]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    n_tracks = len(points)
    # Largest angle of any pair = max over observations of the angle to the track's most opposite ray; pad per track.
    order = np.argsort(obs.track, kind="stable")
    counts = np.bincount(obs.track, minlength=n_tracks)
    length = max(int(counts.max(initial=0)), 1)
    padded = np.full((n_tracks, length, 3), np.nan)
    slot = np.arange(len(order)) - np.repeat(np.cumsum(counts) - counts, counts)
    padded[obs.track[order], slot] = rays[order]
    cosines = np.einsum("tai,tbi->tab", padded, padded)
    cosines = np.where(np.isnan(cosines), 1.0, cosines)
    return np.degrees(np.arccos(np.clip(cosines.min(axis=(1, 2)), -1.0, 1.0)))


def triangulate_tracks(views, tracks: list[np.ndarray], offsets: np.ndarray, match: MatchConfig):
    """Points (T, 3), a keep mask per track and the final observations (with the dropped outliers removed)."""
    frame_of_global = np.searchsorted(offsets, np.arange(offsets[-1]), side="right") - 1
    ids = np.concatenate(tracks) if tracks else np.zeros(0, dtype=np.int64)
    track = np.repeat(np.arange(len(tracks)), [len(t) for t in tracks])
    frame = frame_of_global[ids]
    keypoint = ids - offsets[frame]
    xy = np.concatenate([v.observed for v in views])[ids]
    obs = _Observations(track, frame, keypoint, xy)
    n_tracks = len(tracks)
    active = np.ones(len(track), dtype=bool)
    points = np.full((n_tracks, 3), np.nan)
    for _ in range(8):
        current = _Observations(obs.track[active], obs.frame[active], obs.keypoint[active], obs.xy[active])
        points = refine_points(views, current, triangulate_dlt(views, current, n_tracks))
        _, uv, _, _ = _project(views, current, points)
        error = np.linalg.norm(uv - current.xy, axis=1)
        error[~np.isfinite(error)] = np.inf
        # Worst observation per track; drop it if too large and the track keeps >= 2 views.
        counts = np.bincount(current.track, minlength=n_tracks)
        worst = np.full(n_tracks, -1.0)
        np.maximum.at(worst, current.track, error)
        is_worst = error >= worst[current.track]
        drop = is_worst & (error > match.max_reprojection_px) & (counts[current.track] > 2)
        # One observation per track at most (ties: the first).
        first = np.zeros(len(drop), dtype=bool)
        seen = set()
        for index in np.flatnonzero(drop):
            if current.track[index] not in seen:
                seen.add(current.track[index])
                first[index] = True
        if not first.any():
            break
        active_index = np.flatnonzero(active)
        active[active_index[first]] = False
    final = _Observations(obs.track[active], obs.frame[active], obs.keypoint[active], obs.xy[active])
    camera, uv, _, _ = _project(views, final, points)
    error = np.linalg.norm(uv - final.xy, axis=1)
    error[~np.isfinite(error)] = np.inf
    keep = np.all(np.isfinite(points), axis=1)
    bad = np.zeros(n_tracks, dtype=bool)
    np.logical_or.at(bad, final.track, (camera[:, 2] <= 0) | (error > match.max_reprojection_px))
    keep &= ~bad
    angles = _max_triangulation_angle_deg(views, final, np.where(np.isfinite(points), points, 0.0))
    keep &= angles >= match.min_angle_deg
    sigma = point_sigma_m(views, final, points, match.pixel_sigma_px)
    if match.max_point_sigma_m > 0:
        with np.errstate(invalid="ignore"):
            keep &= sigma <= match.max_point_sigma_m
    if match.max_relative_sigma > 0 and len(final.track):
        # Relative to the point's median depth in the cameras that see it (captures may be in any unit).
        depth_of_track = np.full(n_tracks, np.nan)
        order = np.argsort(final.track, kind="stable")
        tracks_sorted, z_sorted = final.track[order], camera[order, 2]
        starts = np.flatnonzero(np.r_[True, tracks_sorted[1:] != tracks_sorted[:-1]])
        for start, stop in zip(starts, np.r_[starts[1:], len(order)], strict=True):
            depth_of_track[tracks_sorted[start]] = np.median(z_sorted[start:stop])
        with np.errstate(invalid="ignore"):
            keep &= sigma <= match.max_relative_sigma * depth_of_track
    return points, keep, final, error


# ------------------------------------------------------------------------------------------------ cache


def sparse_cache_dir_for(cache_root: Path, height: int, width: int) -> Path:
    return Path(cache_root) / f"sparse-{height}x{width}"


def _cache_file(folder: Path, name: str) -> Path:
    return folder / (name.replace("/", "__") + ".npz")


def _pose_problems(views, pair_stats, match: MatchConfig) -> dict[int, float]:
    """Frames whose pairs together have at least min_pair_matches appearance matches but of which less than
    min_epipolar_share are consistent with the poses: index -> that share."""
    appearance = np.zeros(len(views))
    consistent = np.zeros(len(views))
    for i, j, count, good in pair_stats:
        appearance[[i, j]] += count
        consistent[[i, j]] += good
    share = consistent / np.maximum(appearance, 1)
    return {
        f: float(share[f])
        for f in range(len(views))
        if appearance[f] >= match.min_pair_matches and share[f] < match.min_epipolar_share
    }


def _depth_check(views, points_per_view) -> dict | None:
    errors = []
    for view, points in zip(views, points_per_view, strict=True):
        if view.frame.depth_path is None:
            continue
        has_point = np.all(np.isfinite(points), axis=1)
        if not has_point.any():
            continue
        height, width = view.image_hw.shape
        depth_mm_hw = resample_depth_nearest_mm(load_color_depth_m(view.frame), view.frame.intrinsics, height, width)
        pose = np.asarray(view.frame.world_from_camera, dtype=np.float64)
        # Depth of the nearest pixel to the keypoint, along the keypoint's (undistorted) ray.
        ui = np.clip(np.rint(view.keypoints[:, 0]).astype(np.int64), 0, width - 1)
        vi = np.clip(np.rint(view.keypoints[:, 1]).astype(np.int64), 0, height - 1)
        z = depth_mm_hw[vi, ui] / 1000.0
        valid = z > 0
        u, v = view.undistorted[:, 0], view.undistorted[:, 1]
        camera = np.stack([(u - view.k_in[0, 2]) / view.k_in[0, 0] * z, (v - view.k_in[1, 2]) / view.k_in[1, 1] * z, z])
        truth = camera.T @ pose[:3, :3].T + pose[:3, 3]
        checked = has_point & valid
        errors.append(np.linalg.norm(points[checked] - truth[checked], axis=1))
    if not errors:
        return None
    errors_m = np.concatenate(errors)
    if len(errors_m) == 0:
        return {"points_checked": 0}
    return {
        "points_checked": int(len(errors_m)),
        "median_error_cm": round(float(np.median(errors_m)) * 100, 3),
        "p90_error_cm": round(float(np.percentile(errors_m, 90)) * 100, 3),
        "mean_error_cm": round(float(np.mean(errors_m)) * 100, 3),
        "share_within_5cm": round(float(np.mean(errors_m < 0.05)), 4),
    }


def _points_per_keypoint(views, final: _Observations, points: np.ndarray, keep: np.ndarray, on_ray: bool):
    """Per view (N, 3) world points of its keypoints, NaN without a point. With `on_ray` a keypoint gets the point
    of its own (detector, undistorted) pixel ray at the depth of its track's point in that camera, as the dense
    targets are the surface point at each pixel; otherwise the track's triangulated point itself."""
    points_per_view = [np.full((len(v.keypoints), 3), np.nan) for v in views]
    kept_obs = keep[final.track]
    for f, k, t in zip(final.frame[kept_obs], final.keypoint[kept_obs], final.track[kept_obs], strict=True):
        point = points[t]
        if on_ray:
            view = views[f]
            z = view.rotation_cw[2] @ point + view.translation_cw[2]
            u, v = view.undistorted[k]
            camera = np.array([(u - view.k_in[0, 2]) / view.k_in[0, 0], (v - view.k_in[1, 2]) / view.k_in[1, 1], 1.0])
            point = view.rotation_cw.T @ (camera * z - view.translation_cw)
        points_per_view[f][k] = point
    return points_per_view


def prepare_sparse_cache(
    dataset: Dataset,
    cache_root: str | Path,
    height: int,
    width: int,
    detector_config: DetectorConfig | None = None,
    match_config: MatchConfig | None = None,
    progress: bool = True,
) -> dict:
    """Triangulate the dataset's frames and write `<cache_root>/sparse-<H>x<W>/`; returns the report (also in
    manifest.json) with the written folder under "folder". Raises TriangulationError, PoseMismatchError or
    DatasetError (and writes nothing) when the frames cannot give a usable set of points."""
    started = time.time()
    detector_config = detector_config or DetectorConfig()
    match = match_config or MatchConfig()
    frames = dataset.frames
    if height % 8 or width % 8:
        raise DatasetError(f"model input {width}x{height} must be a multiple of 8 in both directions")
    if len(frames) < 2:
        raise TriangulationError(
            f"only {len(frames)} frame(s) of {dataset.root}: triangulation needs at least 2 posed frames that see "
            "the same surfaces from positions at least 5 cm apart; select more frames with --frames"
        )
    for frame in frames:
        if frame.intrinsics is None:
            raise DatasetError(
                f"frame {frame.name} of {dataset.root}: no camera intrinsics; give the capture's fx, fy, cx, cy "
                "(COLMAP cameras.txt or transforms.json fl_x/fl_y/cx/cy)"
            )
    detector = HarrisDetector(detector_config).eval()
    views = [
        _prepare_view(frame, height, width, detector, match)
        for frame in show_progress(frames, "keypoints", enabled=progress)
    ]
    offsets = np.concatenate([[0], np.cumsum([len(v.keypoints) for v in views])]).astype(np.int64)
    pairs = neighbour_pairs(views, match)
    if not pairs:
        raise TriangulationError(
            f"only 0 tracks from {len(frames)} frames: no two frames are at least {match.min_baseline_m * 100:.0f} cm "
            f"apart with viewing directions within {match.max_view_angle_deg:.0f} degrees (identical or unrelated "
            "poses?); select frames that see the same surfaces from different positions"
        )
    matches, pair_stats = [], []
    for i, j in show_progress(pairs, "matching", "pair", enabled=progress):
        kept, ncc, appearance, consistent = match_pair(views[i], views[j], match)
        pair_stats.append((i, j, appearance, consistent))
        if len(kept):
            matches.append((i, j, kept, ncc))
    problems = _pose_problems(views, pair_stats, match)
    total_appearance = sum(s[2] for s in pair_stats)
    total_consistent = sum(s[3] for s in pair_stats)
    if len(problems) > match.max_bad_pose_share * len(frames):
        listed = [f"{views[f].frame.name} ({share:.0%})" for f, share in problems.items()]
        listed_text = ", ".join(listed[:10]) + (f" and {len(listed) - 10} more" if len(listed) > 10 else "")
        raise PoseMismatchError(
            f"the poses of {len(problems)} of {len(frames)} frames disagree with their images: at most the share in "
            f"brackets of their appearance matches follows the epipolar geometry of the poses (expected >= "
            f"{match.min_epipolar_share:.0%}): {listed_text}. Check that each image has its own pose "
            "(camera-to-world, OpenCV axes) and the right intrinsics, or leave these frames out with --frames"
        )
    # A few such frames (at most max_bad_pose_share) are left out of the tracks and listed in the report.
    matches = [m for m in matches if m[0] not in problems and m[1] not in problems]
    tracks = build_tracks(matches, offsets)
    points, keep, final, errors = triangulate_tracks(views, tracks, offsets, match)
    n_kept = int(keep.sum())
    if n_kept < match.min_tracks:
        share = total_consistent / max(total_appearance, 1)
        raise TriangulationError(
            f"only {n_kept} tracks from {len(frames)} frames (need {match.min_tracks}; {len(pairs)} frame pairs, "
            f"{total_appearance} appearance matches of which {share:.0%} follow the epipolar geometry, "
            f"{len(tracks)} tracks before the angle/reprojection checks): the frames need overlapping, textured "
            f"views from positions at least {match.min_baseline_m * 100:.0f} cm apart (triangulation angle >= "
            f"{match.min_angle_deg} degrees); select more or other frames with --frames"
        )
    points_per_view = _points_per_keypoint(views, final, points, keep, match.point_on_keypoint_ray)
    kept_obs = keep[final.track]
    kept_errors = errors[kept_obs]
    track_lengths = np.bincount(final.track[kept_obs], minlength=len(tracks))[keep]
    n_keypoints = int(offsets[-1])
    report = {
        "frames": len(frames),
        "keypoints": n_keypoints,
        "keypoints_per_frame_mean": round(n_keypoints / len(frames), 1),
        "pairs": len(pairs),
        "appearance_matches": int(total_appearance),
        "epipolar_share": round(total_consistent / max(total_appearance, 1), 4),
        "frames_left_out_for_pose": {views[f].frame.name: round(share, 3) for f, share in problems.items()},
        "tracks": n_kept,
        "tracks_before_checks": len(tracks),
        "mean_track_length": round(float(track_lengths.mean()), 3),
        "median_reprojection_error_px": round(float(np.median(kept_errors)), 4),
        "mean_reprojection_error_px": round(float(np.mean(kept_errors)), 4),
        "keypoints_with_point": int(kept_obs.sum()),
        "share_with_point": round(float(kept_obs.sum()) / max(n_keypoints, 1), 4),
    }
    depth_check = _depth_check(views, points_per_view)
    if depth_check is not None:
        report["depth_check"] = depth_check
    report["seconds"] = round(time.time() - started, 2)
    manifest = {
        "version": SPARSE_CACHE_VERSION,
        "kind": "sparse",
        "height": height,
        "width": width,
        "resolution": [height, width],
        "dataset": dataset.summary(),
        "frames": [f.name for f in frames],
        "detector": detector_config.to_dict(),
        "matching": match.to_dict(),
        "report": report,
        "per_frame": [
            {"name": v.frame.name, "keypoints": len(v.keypoints), "points": int(np.isfinite(p[:, 0]).sum())}
            # k_in is the pinhole part; a distorted capture's lens (keypoints are in the distorted image) is here.
            | ({"intrinsics": v.frame.intrinsics.to_dict()} if v.frame.intrinsics.has_distortion else {})
            for v, p in zip(views, points_per_view, strict=True)
        ],
    }
    folder = sparse_cache_dir_for(Path(cache_root), height, width)
    _write_atomically(folder, views, points_per_view, manifest)
    return {**report, "folder": str(folder)}


def _write_atomically(folder: Path, views, points_per_view, manifest: dict) -> None:
    root = folder.parent
    created_root = not root.exists()
    tmp = root / f".{folder.name}.tmp-{os.getpid()}"
    old = root / f".{folder.name}.old-{os.getpid()}"
    try:
        tmp.mkdir(parents=True, exist_ok=False)
        for view, points in zip(views, points_per_view, strict=True):
            np.savez_compressed(
                _cache_file(tmp, view.frame.name),
                image_hw=view.image_hw,
                keypoints_xy_px=view.keypoints.astype(np.float32),
                points_world_m=points.astype(np.float32),
                k_in=view.k_in.astype(np.float64),
                world_from_camera=np.asarray(view.frame.world_from_camera, dtype=np.float64),
            )
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        if folder.exists():
            folder.rename(old)
        tmp.rename(folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not folder.exists():
            old.rename(folder)
        if created_root:
            shutil.rmtree(root, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)


def load_sparse_cache(folder: str | Path) -> tuple[dict, list[SparseSample]]:
    """The manifest and all samples of one sparse cache folder (<cache>/sparse-<H>x<W>)."""
    folder = Path(folder)
    manifest_path = folder / "manifest.json"
    if not manifest_path.exists():
        raise CheckpointError(f"{folder}: no manifest.json; run `ascore-train triangulate` first")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{manifest_path}: unreadable ({error}); rerun `ascore-train triangulate`") from None
    if manifest.get("kind") != "sparse" or manifest.get("version") != SPARSE_CACHE_VERSION:
        raise CheckpointError(
            f"{folder}: not a sparse cache of version {SPARSE_CACHE_VERSION} (kind {manifest.get('kind')!r}, "
            f"version {manifest.get('version')!r}); rerun `ascore-train triangulate`"
        )
    samples = []
    for name in manifest["frames"]:
        path = _cache_file(folder, name)
        try:
            with np.load(path) as npz:
                samples.append(
                    SparseSample(
                        name=name,
                        image_hw=npz["image_hw"],
                        keypoints_xy_px=npz["keypoints_xy_px"],
                        points_world_m=npz["points_world_m"],
                        k_in=npz["k_in"],
                        world_from_camera=npz["world_from_camera"],
                    )
                )
        except (OSError, KeyError, ValueError) as error:
            raise CheckpointError(
                f"{path}: unreadable sparse cache file ({error}); rerun `ascore-train triangulate`"
            ) from None
    return manifest, samples
