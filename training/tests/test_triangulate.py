"""Sparse ground truth by triangulation: a textured synthetic room seen from known poses, and the error cases."""

import json
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from ascore_train.cli import main
from ascore_train.data import Intrinsics, open_dataset, select_frames
from ascore_train.detector import DetectorConfig
from ascore_train.errors import DatasetError
from ascore_train.triangulate import (
    MatchConfig,
    PoseMismatchError,
    TriangulationError,
    distort_pixels,
    load_sparse_cache,
    prepare_sparse_cache,
    undistort_pixels,
)

from .conftest import shared_root
from .helpers import rigid

K_RENDER = Intrinsics(260.0, 260.0, 159.5, 119.5, 320, 240)
# The room: planes n . X = d (world = OpenCV axes of a camera at the origin looking down +z).
PLANES = [
    (np.array([0.0, 0.0, 1.0]), 2.0),  # back wall
    (np.array([1.0, 0.0, 0.0]), -1.0),  # left wall
    (np.array([1.0, 0.0, 0.0]), 1.0),  # right wall
    (np.array([0.0, 1.0, 0.0]), 0.8),  # floor
    (np.array([0.0, 1.0, 0.0]), -0.8),  # ceiling
]
BLOCK_M = 0.15


def _look_at(centre, target) -> np.ndarray:
    """world_from_camera of a camera at `centre` looking at `target`, image rows along world +y (down)."""
    forward = np.asarray(target, float) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross([0.0, 1.0, 0.0], forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return rigid(np.stack([right, down, forward], axis=1), centre)


def _poses(count: int = 8, radius_m: float = 0.3) -> list[np.ndarray]:
    poses = []
    for index in range(count):
        angle = 2 * np.pi * index / count
        centre = np.array([radius_m * np.cos(angle), 0.6 * radius_m * np.sin(angle), 0.1 * np.sin(2 * angle)])
        poses.append(_look_at(centre, [0.1 * np.cos(3 * angle), 0.05, 2.0]))
    return poses


def _hash_texture(cells: np.ndarray) -> np.ndarray:
    """A grey level in [30, 225] per integer block index triple (deterministic)."""
    mixed = (cells[..., 0] * 73856093) ^ (cells[..., 1] * 19349663) ^ (cells[..., 2] * 83492791)
    return 30.0 + (np.abs(mixed) % 1009) / 1008.0 * 195.0


def _hit(world_from_camera: np.ndarray, u: np.ndarray, v: np.ndarray):
    """World points and camera depths where the pixel rays (u, v) of the render camera meet the room."""
    rays_cam = np.stack([(u - K_RENDER.cx) / K_RENDER.fx, (v - K_RENDER.cy) / K_RENDER.fy, np.ones_like(u)], -1)
    rays = rays_cam @ world_from_camera[:3, :3].T
    centre = world_from_camera[:3, 3]
    best = np.full(u.shape, np.inf)
    for normal, distance in PLANES:
        denominator = rays @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (distance - centre @ normal) / denominator
        best = np.where((t > 1e-6) & (t < best), t, best)
    return centre + rays * best[..., None], best  # t is the camera depth because rays_cam has z = 1


def render(world_from_camera: np.ndarray, supersample: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """uint8 grey image and uint16 depth (mm) of the room at K_RENDER."""
    s = supersample
    v, u = np.meshgrid(np.arange(K_RENDER.height * s), np.arange(K_RENDER.width * s), indexing="ij")
    points, _ = _hit(world_from_camera, (u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5)
    cells = np.floor((points + BLOCK_M / 2) / BLOCK_M).astype(np.int64)
    grey = _hash_texture(cells).reshape(K_RENDER.height, s, K_RENDER.width, s).mean(axis=(1, 3))
    v, u = np.meshgrid(np.arange(K_RENDER.height), np.arange(K_RENDER.width), indexing="ij")
    _, depth = _hit(world_from_camera, u.astype(float), v.astype(float))
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8), np.rint(depth * 1000).astype(np.uint16)


def write_room(root, poses, images=None) -> None:
    """The room in the DSAC* layout (registered depth, a 3x3 calibration per frame)."""
    for folder in ("rgb", "depth", "poses", "calibration"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    for index, pose in enumerate(poses):
        grey, depth = render(pose)
        if images is not None:
            grey = images[index]
        name = f"frame-{index:06d}"
        Image.fromarray(grey).convert("RGB").save(root / "rgb" / f"{name}.color.png")
        Image.fromarray(depth).save(root / "depth" / f"{name}.depth.png")
        np.savetxt(root / "poses" / f"{name}.pose.txt", pose)
        np.savetxt(root / "calibration" / f"{name}.calibration.txt", K_RENDER.matrix())


def _distance_to_room(points_n3: np.ndarray) -> np.ndarray:
    return np.min(np.stack([np.abs(points_n3 @ n - d) for n, d in PLANES]), axis=0)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = tmp_path_factory.mktemp("room")
    write_room(root, _poses())
    return root


def test_room_points_lie_on_the_walls(room, tmp_path):
    dataset = open_dataset(room)
    assert len(dataset.frames) == 8 and dataset.frames[0].depth_path is not None
    report = prepare_sparse_cache(dataset, tmp_path / "cache", 120, 160, progress=False)
    folder = tmp_path / "cache" / "sparse-120x160"
    assert report["folder"] == str(folder)
    assert report["frames"] == 8 and report["tracks"] >= 30
    assert report["mean_track_length"] >= 2.5
    assert report["median_reprojection_error_px"] < 0.5
    assert report["share_with_point"] > 0.15
    check = report["depth_check"]
    assert check["points_checked"] > 100 and check["median_error_cm"] < 2.0
    manifest, samples = load_sparse_cache(folder)
    assert manifest["report"]["tracks"] == report["tracks"]
    assert manifest["detector"] == DetectorConfig().to_dict() and manifest["resolution"] == [120, 160]
    assert [s.name for s in samples] == [f.name for f in dataset.frames]
    points = []
    for sample, frame in zip(samples, dataset.frames, strict=True):
        assert sample.image_hw.shape == (120, 160) and sample.image_hw.dtype == np.uint8
        assert sample.keypoints_xy_px.dtype == np.float32 and sample.points_world_m.dtype == np.float32
        assert sample.keypoints_xy_px.shape[0] == sample.points_world_m.shape[0] > 0
        np.testing.assert_allclose(sample.k_in, K_RENDER.resized(160, 120).matrix())
        np.testing.assert_allclose(sample.world_from_camera, frame.world_from_camera)
        has_point = np.isfinite(sample.points_world_m[:, 0])
        assert np.isnan(sample.points_world_m[~has_point]).all()
        points.append(sample.points_world_m[has_point])
    distance = _distance_to_room(np.concatenate(points).astype(np.float64))
    assert np.median(distance) < 0.01 and np.percentile(distance, 90) < 0.05


def test_rgb_only_dataset_triangulates_without_a_depth_check(room, tmp_path):
    dataset = open_dataset(room, rgb_only=True)
    assert all(f.depth_path is None for f in dataset.frames)
    report = prepare_sparse_cache(dataset, tmp_path / "cache", 120, 160, progress=False)
    assert "depth_check" not in report and report["tracks"] >= 30


def test_rerun_replaces_the_cache(room, tmp_path):
    dataset = open_dataset(room, rgb_only=True)
    prepare_sparse_cache(dataset, tmp_path, 120, 160, progress=False)
    prepare_sparse_cache(replace(dataset, frames=dataset.frames[:6]), tmp_path, 120, 160, progress=False)
    manifest, samples = load_sparse_cache(tmp_path / "sparse-120x160")
    assert len(samples) == 6 and len(manifest["frames"]) == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse-120x160"]


def test_one_frame_is_too_few(room, tmp_path):
    dataset = open_dataset(room)
    with pytest.raises(TriangulationError, match="only 1 frame"):
        prepare_sparse_cache(replace(dataset, frames=dataset.frames[:1]), tmp_path / "cache", 120, 160)
    assert not (tmp_path / "cache").exists()


def test_identical_poses_give_no_pairs(room, tmp_path):
    dataset = open_dataset(room)
    frames = [replace(f, world_from_camera=dataset.frames[0].world_from_camera) for f in dataset.frames]
    with pytest.raises(TriangulationError, match="only 0 tracks from 8 frames: no two frames are at least 5 cm"):
        prepare_sparse_cache(replace(dataset, frames=frames), tmp_path / "cache", 120, 160, progress=False)
    assert not (tmp_path / "cache").exists()


def test_textureless_frames_give_too_few_tracks(tmp_path):
    flat = [np.full((240, 320), 128, dtype=np.uint8)] * 4
    write_room(tmp_path / "data", _poses(4), images=flat)
    with pytest.raises(TriangulationError, match=r"only 0 tracks from 4 frames \(need 20"):
        prepare_sparse_cache(open_dataset(tmp_path / "data"), tmp_path / "cache", 120, 160, progress=False)
    assert not (tmp_path / "cache").exists()


def _rotated(pose: np.ndarray, degrees: float, seed: int) -> np.ndarray:
    """The pose turned by `degrees` about a random axis through the camera centre."""
    axis = np.random.default_rng(seed).normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    angle = np.radians(degrees)
    turned = pose.copy()
    turned[:3, :3] = pose[:3, :3] @ (np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k)
    return turned


def test_wrong_poses_are_detected(room, tmp_path):
    dataset = open_dataset(room)
    frames = [replace(f, world_from_camera=_rotated(f.world_from_camera, 10, i)) for i, f in enumerate(dataset.frames)]
    with pytest.raises(PoseMismatchError, match=r"poses of 8 of 8 frames disagree with their images.*frame-000000 \("):
        prepare_sparse_cache(replace(dataset, frames=frames), tmp_path / "cache", 120, 160, progress=False)
    assert not (tmp_path / "cache").exists()


def test_one_wrong_pose_is_named(room, tmp_path):
    dataset = open_dataset(room)
    frames = [
        replace(f, world_from_camera=_rotated(f.world_from_camera, 10, 1)) if i == 2 else f
        for i, f in enumerate(dataset.frames)
    ]
    with pytest.raises(PoseMismatchError, match=r"poses of 1 of 8 frames .*: frame-000002 \(\d+%\)\."):
        prepare_sparse_cache(replace(dataset, frames=frames), tmp_path / "cache", 120, 160, progress=False)
    assert not (tmp_path / "cache").exists()


def test_shuffled_poses_of_real_frames_are_detected(tmp_path):
    # The room's cameras all look at one wall from within 30 cm: there a shuffle is close to a mirror image of the
    # true geometry and keeps 12-30 % of the matches; real frames show it plainly.
    root = shared_root() / "data" / "7scenes-redkitchen"
    if not (root / "frames").is_dir():
        pytest.skip(f"{root} not found")
    dataset = select_frames(open_dataset(root), "0-19,200-219")
    order = np.random.default_rng(0).permutation(len(dataset.frames))
    frames = [
        replace(f, world_from_camera=dataset.frames[k].world_from_camera)
        for f, k in zip(dataset.frames, order, strict=True)
    ]
    with pytest.raises(PoseMismatchError, match=r"poses of \d+ of 40 frames disagree with their images"):
        prepare_sparse_cache(replace(dataset, frames=frames), tmp_path / "cache", 120, 160, progress=False)
    assert not (tmp_path / "cache").exists()


def test_frames_without_intrinsics_are_refused(room, tmp_path):
    dataset = open_dataset(room)
    frames = [replace(f, intrinsics=None) for f in dataset.frames]
    with pytest.raises(DatasetError, match="no camera intrinsics"):
        prepare_sparse_cache(replace(dataset, frames=frames), tmp_path / "cache", 120, 160, progress=False)
    assert not (tmp_path / "cache").exists()


def test_undistortion_inverts_distortion():
    k = Intrinsics(500.0, 505.0, 320.0, 240.0, 640, 480, (-0.2, 0.05, 0.001, -0.002, 0.0))
    pinhole = np.stack(np.meshgrid(np.linspace(20, 620, 7), np.linspace(20, 460, 5)), -1).reshape(-1, 2)
    np.testing.assert_allclose(undistort_pixels(distort_pixels(pinhole, k), k), pinhole, atol=1e-3)
    plain = Intrinsics(500.0, 505.0, 320.0, 240.0, 640, 480)
    np.testing.assert_array_equal(undistort_pixels(pinhole, plain), pinhole)


def test_cli_triangulate_prints_the_report(room, tmp_path, capsys):
    code = main(["triangulate", "--dataset", str(room), "--cache", str(tmp_path / "c"), "--split", "all"])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["tracks"] >= 30 and "depth_check" in report
    assert (tmp_path / "c" / "sparse-120x160" / "manifest.json").exists()
    code = main(["triangulate", "--dataset", str(room), "--cache", str(tmp_path / "d"), "--frames", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "only 1 frame" in err and "Traceback" not in err
    code = main(["triangulate", "--dataset", str(room), "--cache", str(tmp_path / "d"), "--max-keypoints", "0"])
    assert code == 2 and "max_keypoints" in capsys.readouterr().err


def test_match_config_round_trip():
    config = MatchConfig(neighbours=3, guided=False)
    assert MatchConfig.from_dict(config.to_dict()) == config
