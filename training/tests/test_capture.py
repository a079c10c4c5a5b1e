"""RGB-only captures: COLMAP text models and transforms.json read back with their poses and intrinsics."""

import json
import math

import numpy as np
import pytest
from PIL import Image

from ascore_train.capture import OPENGL_TO_OPENCV, quaternion_to_rotation
from ascore_train.data import Intrinsics, detect_layout, open_dataset
from ascore_train.errors import DatasetError
from ascore_train.triangulate import prepare_sparse_cache, undistort_pixels

from .helpers import rigid, rotation_xyz
from .test_triangulate import BLOCK_M, K_RENDER, _distance_to_room, _hash_texture, _hit, _poses, render


def _rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    w = math.sqrt(max(0.0, 1 + np.trace(rotation))) / 2
    x = math.copysign(
        math.sqrt(max(0.0, 1 + rotation[0, 0] - rotation[1, 1] - rotation[2, 2])) / 2, rotation[2, 1] - rotation[1, 2]
    )
    y = math.copysign(
        math.sqrt(max(0.0, 1 - rotation[0, 0] + rotation[1, 1] - rotation[2, 2])) / 2, rotation[0, 2] - rotation[2, 0]
    )
    z = math.copysign(
        math.sqrt(max(0.0, 1 - rotation[0, 0] - rotation[1, 1] + rotation[2, 2])) / 2, rotation[1, 0] - rotation[0, 1]
    )
    return np.array([w, x, y, z])


def _write_colmap(root, poses, images, cameras_text: str, camera_ids=None, model_dir=None):
    model_dir = model_dir or root
    model_dir.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (model_dir / "cameras.txt").write_text("# Camera list with one line of data per camera:\n" + cameras_text)
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
    ]
    for index, (pose, image) in enumerate(zip(poses, images, strict=True)):
        name = f"frame_{index:03d}.png"
        Image.fromarray(image).convert("RGB").save(root / "images" / name)
        camera_from_world = np.linalg.inv(pose)
        q = _rotation_to_quaternion(camera_from_world[:3, :3])
        t = camera_from_world[:3, 3]
        camera_id = camera_ids[index] if camera_ids else 1
        lines.append(f"{index + 1} {' '.join(f'{v:.12f}' for v in [*q, *t])} {camera_id} {name}")
        lines.append("" if index % 2 == 0 else "10.5 20.5 -1 30.0 40.0 7")  # 2D points, sometimes none
    (model_dir / "images.txt").write_text("\n".join(lines) + "\n")


def _poses_small():
    return [
        rigid(rotation_xyz(0.1, -0.2, 0.05), [0.5, -0.2, 1.0]),
        rigid(rotation_xyz(-0.3, 0.4, 0.2), [-1.0, 0.3, 2.0]),
        rigid(rotation_xyz(0.0, 1.2, -0.1), [0.0, 0.0, -0.5]),
    ]


def test_quaternion_matches_the_rotation():
    rotation = rotation_xyz(0.3, -0.7, 1.1)
    np.testing.assert_allclose(quaternion_to_rotation(*_rotation_to_quaternion(rotation)), rotation, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_rotation(1, 0, 0, 0), np.eye(3))
    # 90 degrees about z: x -> y
    np.testing.assert_allclose(
        quaternion_to_rotation(math.sqrt(0.5), 0, 0, math.sqrt(0.5)) @ [1, 0, 0], [0, 1, 0], atol=1e-12
    )


def test_colmap_model_reads_back(tmp_path):
    poses = _poses_small()
    images = [np.zeros((48, 64), dtype=np.uint8)] * 3
    cameras = "1 PINHOLE 64 48 50.0 51.0 32.0 24.0\n2 OPENCV 64 48 60 61 31 23 -0.1 0.01 0.001 -0.002\n"
    cameras += "3 SIMPLE_RADIAL 64 48 55 32 24 0.05\n"
    _write_colmap(tmp_path, poses, images, cameras, camera_ids=[1, 2, 3], model_dir=tmp_path / "sparse" / "0")
    assert detect_layout(tmp_path) == "colmap"
    dataset = open_dataset(tmp_path)
    assert dataset.layout == "colmap" and [f.name for f in dataset.frames] == ["frame_000", "frame_001", "frame_002"]
    for frame, pose in zip(dataset.frames, poses, strict=True):
        np.testing.assert_allclose(frame.world_from_camera, pose, atol=1e-9)
        assert frame.depth_path is None and frame.color_path.exists()
    # COLMAP's principal point is relative to the image corner: minus 0.5 for integer pixel centres.
    assert dataset.frames[0].intrinsics == Intrinsics(50.0, 51.0, 31.5, 23.5, 64, 48)
    assert dataset.frames[1].intrinsics == Intrinsics(60.0, 61.0, 30.5, 22.5, 64, 48, (-0.1, 0.01, 0.001, -0.002, 0.0))
    assert dataset.frames[2].intrinsics == Intrinsics(55.0, 55.0, 31.5, 23.5, 64, 48, (0.05, 0.0, 0.0, 0.0, 0.0))
    assert dataset.frames[1].intrinsics.resized(32, 24).distortion == dataset.frames[1].intrinsics.distortion


@pytest.mark.parametrize(
    ("cameras", "camera_ids", "message"),
    [
        ("", None, "no cameras; the capture needs its intrinsics"),
        ("1 PINHOLE 64 48 50 50 32 24\n", [1, 1, 7], "camera 7 is not in cameras.txt; the image has no intrinsics"),
        ("1 FISHEYE 64 48 50 32 24 0.1\n", None, "camera model FISHEYE is not supported"),
        ("1 PINHOLE 64 48 50 50 32\n", None, "PINHOLE needs 4 parameters"),
        ("1 PINHOLE 64 48 -50 50 32 24\n", None, "focal lengths and image size must be positive"),
    ],
)
def test_colmap_errors(tmp_path, cameras, camera_ids, message):
    _write_colmap(tmp_path, _poses_small(), [np.zeros((48, 64), dtype=np.uint8)] * 3, cameras, camera_ids)
    with pytest.raises(DatasetError, match=message):
        open_dataset(tmp_path)


def test_colmap_missing_image(tmp_path):
    _write_colmap(tmp_path, _poses_small(), [np.zeros((48, 64), dtype=np.uint8)] * 3, "1 PINHOLE 64 48 50 50 32 24\n")
    (tmp_path / "images" / "frame_001.png").unlink()
    with pytest.raises(DatasetError, match="images.txt:5: image frame_001.png not found"):
        open_dataset(tmp_path)


def _write_transforms(root, poses_opencv, images, intrinsics: dict, per_frame=None):
    (root / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for index, (pose, image) in enumerate(zip(poses_opencv, images, strict=True)):
        Image.fromarray(image).convert("RGB").save(root / "images" / f"{index:04d}.png")
        entry = {
            "file_path": f"./images/{index:04d}" + (".png" if index % 2 else ""),
            "transform_matrix": (pose @ OPENGL_TO_OPENCV).tolist(),
        }
        entry |= (per_frame or {}).get(index, {})
        frames.append(entry)
    (root / "transforms.json").write_text(json.dumps({**intrinsics, "frames": frames}))


def test_transforms_json_reads_back_with_opencv_axes(tmp_path):
    centre = np.array([1.0, 2.0, 3.0])
    # An OpenGL camera at `centre` looking at the world origin with world +z up: -z_gl points at the origin.
    back = centre / np.linalg.norm(centre)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    gl = rigid(np.stack([right, up, back], axis=1), centre)
    opencv = gl @ OPENGL_TO_OPENCV
    images = [np.zeros((48, 64), dtype=np.uint8)] * 2
    intrinsics = {"fl_x": 50.0, "fl_y": 52.0, "cx": 32.0, "cy": 24.0, "w": 64, "h": 48, "k1": -0.05, "p2": 0.001}
    _write_transforms(tmp_path, [opencv, opencv], images, intrinsics, per_frame={1: {"fl_x": 70.0}})
    assert detect_layout(tmp_path) == "transforms"
    dataset = open_dataset(tmp_path)
    assert dataset.layout == "transforms" and [f.name for f in dataset.frames] == ["images/0000", "images/0001"]
    frame = dataset.frames[0]
    np.testing.assert_allclose(frame.world_from_camera, opencv)
    # OpenCV axes: z forward (towards the origin), y down (world -z component), x right as in OpenGL.
    np.testing.assert_allclose(frame.world_from_camera[:3, 2], -centre / np.linalg.norm(centre))
    assert frame.world_from_camera[2, 1] < 0
    np.testing.assert_allclose(frame.world_from_camera[:3, 0], gl[:3, 0])
    assert frame.intrinsics == Intrinsics(50.0, 52.0, 31.5, 23.5, 64, 48, (-0.05, 0.0, 0.0, 0.001, 0.0))
    assert dataset.frames[1].intrinsics.fx == 70.0 and dataset.frames[1].intrinsics.fy == 52.0
    assert frame.depth_path is None


def test_transforms_camera_angle_and_image_size(tmp_path):
    images = [np.zeros((48, 64), dtype=np.uint8)]
    _write_transforms(tmp_path, [np.eye(4)], images, {"camera_angle_x": 2 * math.atan(32 / 40.0)})
    (intrinsics,) = [f.intrinsics for f in open_dataset(tmp_path).frames]
    assert intrinsics.width == 64 and intrinsics.height == 48
    assert intrinsics.fx == pytest.approx(40.0) and intrinsics.fy == pytest.approx(40.0)
    assert (intrinsics.cx, intrinsics.cy) == (31.5, 23.5)  # the exact centre of a 64x48 image


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (
            {"frames": [{"file_path": "images/0000.png", "transform_matrix": np.eye(4).tolist()}]},
            "no camera intrinsics",
        ),
        ({"fl_x": 50, "frames": []}, "non-empty 'frames' list"),
        ({"fl_x": 50, "frames": [{"file_path": "images/0000.png"}]}, "file_path and transform_matrix"),
        (
            {"fl_x": 50, "frames": [{"file_path": "images/nope.png", "transform_matrix": np.eye(4).tolist()}]},
            "not found",
        ),
        (
            {"fl_x": 50, "frames": [{"file_path": "images/0000.png", "transform_matrix": (2 * np.eye(4)).tolist()}]},
            "not a rigid motion",
        ),
    ],
)
def test_transforms_errors(tmp_path, content, message):
    (tmp_path / "images").mkdir()
    Image.new("RGB", (64, 48)).save(tmp_path / "images" / "0000.png")
    (tmp_path / "transforms.json").write_text(json.dumps(content))
    with pytest.raises(DatasetError, match=message):
        open_dataset(tmp_path)


def test_capture_without_intrinsics_fails_on_the_command_line(tmp_path, capsys):
    from ascore_train.cli import main

    (tmp_path / "images").mkdir()
    Image.new("RGB", (64, 48)).save(tmp_path / "images" / "0000.png")
    frames = [{"file_path": "images/0000.png", "transform_matrix": np.eye(4).tolist()}]
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": frames}))
    code = main(["triangulate", "--dataset", str(tmp_path), "--cache", str(tmp_path / "cache")])
    err = capsys.readouterr().err
    assert code == 2 and "no camera intrinsics" in err and "Traceback" not in err
    assert not (tmp_path / "cache").exists()


def _render_distorted(pose: np.ndarray, intrinsics: Intrinsics, supersample: int = 3) -> np.ndarray:
    """The room through a lens with intrinsics.distortion (K = K_RENDER)."""
    s = supersample
    v, u = np.meshgrid(np.arange(intrinsics.height * s), np.arange(intrinsics.width * s), indexing="ij")
    distorted = np.stack([(u.ravel() + 0.5) / s - 0.5, (v.ravel() + 0.5) / s - 0.5], axis=1)
    pinhole = undistort_pixels(distorted, intrinsics)
    points, _ = _hit(pose, pinhole[:, 0], pinhole[:, 1])
    grey = _hash_texture(np.floor((points + BLOCK_M / 2) / BLOCK_M).astype(np.int64))
    grey = grey.reshape(intrinsics.height, s, intrinsics.width, s).mean(axis=(1, 3))
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)


def test_transforms_capture_triangulates(tmp_path):
    poses = _poses()
    _write_transforms(
        tmp_path / "capture",
        poses,
        [render(p)[0] for p in poses],
        {
            "fl_x": K_RENDER.fx,
            "fl_y": K_RENDER.fy,
            "cx": K_RENDER.cx + 0.5,
            "cy": K_RENDER.cy + 0.5,
            "w": 320,
            "h": 240,
        },
    )
    dataset = open_dataset(tmp_path / "capture")
    assert dataset.frames[0].intrinsics == K_RENDER
    report = prepare_sparse_cache(dataset, tmp_path / "cache", 120, 160, progress=False)
    assert report["tracks"] >= 30 and "depth_check" not in report


def test_distorted_colmap_capture_triangulates(tmp_path):
    distortion = (-0.15, 0.03, 0.0, 0.0, 0.0)
    lens = Intrinsics(K_RENDER.fx, K_RENDER.fy, K_RENDER.cx, K_RENDER.cy, 320, 240, distortion)
    poses = _poses()
    cameras = (
        f"1 OPENCV 320 240 {lens.fx} {lens.fy} {lens.cx + 0.5} {lens.cy + 0.5} {distortion[0]} {distortion[1]} 0 0\n"
    )
    _write_colmap(tmp_path / "capture", poses, [_render_distorted(p, lens) for p in poses], cameras)
    dataset = open_dataset(tmp_path / "capture")
    assert dataset.frames[0].intrinsics == lens
    report = prepare_sparse_cache(dataset, tmp_path / "cache", 120, 160, progress=False)
    assert report["tracks"] >= 30 and report["median_reprojection_error_px"] < 0.5
    from ascore_train.triangulate import load_sparse_cache

    manifest, samples = load_sparse_cache(tmp_path / "cache" / "sparse-120x160")
    assert manifest["per_frame"][0]["intrinsics"]["distortion_k1_k2_p1_p2_k3"] == list(distortion)
    points = np.concatenate([s.points_world_m[np.isfinite(s.points_world_m[:, 0])] for s in samples])
    distance = _distance_to_room(points.astype(np.float64))
    assert np.median(distance) < 0.02
