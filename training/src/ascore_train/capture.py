"""Readers for RGB-only phone captures with known poses: a COLMAP text model and a NeRF-style transforms.json.

Both give a `Dataset` of frames without depth (depth_path None), poses as `world_from_camera` (4x4, OpenCV camera
axes x right, y down, z forward) and per-frame `Intrinsics` (lens distortion kept in `Intrinsics.distortion`;
`ascore-train triangulate` undistorts the keypoints). Poses are read in the capture's units; the rest of the project
(baselines in triangulate's MatchConfig, losses, accuracy thresholds) assumes metres, so a COLMAP model, whose scale
is arbitrary, must be scaled to metres first.

Layout "colmap": `cameras.txt` and `images.txt` in the folder, in `sparse/0/` or in `sparse/`, images in `images/`
(or beside the model files). cameras.txt: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...` with the models SIMPLE_PINHOLE
(f cx cy), PINHOLE (fx fy cx cy), SIMPLE_RADIAL (f cx cy k), RADIAL (f cx cy k1 k2) and OPENCV (fx fy cx cy k1 k2
p1 p2); images.txt: `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` (camera_from_world, Hamilton quaternion) then
one line of 2D points (possibly empty) per image.

Layout "transforms": `transforms.json` (or `transforms_<split>.json`) with intrinsics fl_x, fl_y, cx, cy, w, h (or
camera_angle_x [and camera_angle_y], principal point at the image centre) and optional k1 k2 p1 p2 [k3], at the top
level or per frame, and `frames: [{file_path, transform_matrix}]`. transform_matrix is camera-to-world in the
OpenGL / NeRF camera axes (x right, y up, z backward); it is converted to OpenCV axes by flipping y and z:
world_from_camera = transform_matrix @ diag(1, -1, -1, 1).

Pixel convention: COLMAP and nerfstudio put the image corner at (0, 0), so the first pixel's centre is (0.5, 0.5);
this project uses pixel centres at integer coordinates, so cx and cy are shifted by -0.5 on reading (a
camera_angle_x capture thus gets cx = (w - 1) / 2, the exact image centre).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from .data import Dataset, Frame, Intrinsics
from .errors import DatasetError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
COLMAP_MODELS = {
    # name: parameter names
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------------------------- COLMAP


def colmap_model_dir(root: Path) -> Path | None:
    """The folder holding cameras.txt and images.txt (root, root/sparse/0 or root/sparse), or None."""
    for folder in (root, root / "sparse" / "0", root / "sparse"):
        if (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
            return folder
    return None


def quaternion_to_rotation(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} has no direction")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _data_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise DatasetError(f"{path}: cannot read ({error})") from None
    return [(number, line.strip()) for number, line in enumerate(text.splitlines(), 1) if not line.startswith("#")]


def read_colmap_cameras(path: Path) -> dict[int, Intrinsics]:
    cameras = {}
    for number, line in _data_lines(path):
        if not line:
            continue
        tokens = line.split()
        where = f"{path}:{number}"
        if len(tokens) < 4:
            raise DatasetError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., found {line!r}")
        model = tokens[1].upper()
        if model not in COLMAP_MODELS:
            raise DatasetError(
                f"{where}: camera model {tokens[1]} is not supported (use {', '.join(COLMAP_MODELS)}; or undistort "
                "the images first, e.g. `colmap image_undistorter`, which writes a PINHOLE model)"
            )
        names = COLMAP_MODELS[model]
        try:
            camera_id, width, height = int(tokens[0]), int(tokens[2]), int(tokens[3])
            values = [float(t) for t in tokens[4:]]
        except ValueError:
            raise DatasetError(f"{where}: camera id, width and height must be integers, params numbers") from None
        if len(values) != len(names):
            raise DatasetError(f"{where}: {model} needs {len(names)} parameters ({' '.join(names)}), got {len(values)}")
        p = dict(zip(names, values, strict=True))
        fx, fy = p.get("fx", p.get("f")), p.get("fy", p.get("f"))
        distortion = (p.get("k1", 0.0), p.get("k2", 0.0), p.get("p1", 0.0), p.get("p2", 0.0), 0.0)
        cameras[camera_id] = _intrinsics(fx, fy, p["cx"] - 0.5, p["cy"] - 0.5, width, height, distortion, where)
    if not cameras:
        raise DatasetError(f"{path}: no cameras; the capture needs its intrinsics (CAMERA_ID MODEL WIDTH HEIGHT ...)")
    return cameras


def _intrinsics(fx, fy, cx, cy, width, height, distortion, where: str) -> Intrinsics:
    values = [fx, fy, cx, cy, *distortion]
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
        raise DatasetError(f"{where}: intrinsics must be finite numbers, found fx={fx} fy={fy} cx={cx} cy={cy}")
    if fx <= 0 or fy <= 0 or width <= 0 or height <= 0:
        raise DatasetError(
            f"{where}: focal lengths and image size must be positive (fx={fx}, fy={fy}, {width}x{height})"
        )
    return Intrinsics(
        float(fx), float(fy), float(cx), float(cy), int(width), int(height), tuple(map(float, distortion))
    )


def _is_points_line(line: str) -> bool:
    return len(line.split()) % 3 == 0  # X Y POINT3D_ID triples (or empty); an image line has 10 tokens


def read_colmap(root: Path) -> Dataset:
    model = colmap_model_dir(root)
    if model is None:
        raise DatasetError(f"{root}: no COLMAP text model (cameras.txt and images.txt here, in sparse/0 or sparse)")
    cameras = read_colmap_cameras(model / "cameras.txt")
    image_dirs = [d for d in (root / "images", model / "images", root) if d.is_dir()]
    lines = _data_lines(model / "images.txt")
    frames, index = [], 0
    while index < len(lines):
        number, line = lines[index]
        index += 1
        if not line:
            continue
        where = f"{model / 'images.txt'}:{number}"
        tokens = line.split(maxsplit=9)
        if len(tokens) < 10:
            raise DatasetError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found {line!r}")
        if index < len(lines) and _is_points_line(lines[index][1]):
            index += 1  # the image's 2D points
        try:
            qw, qx, qy, qz, tx, ty, tz = (float(t) for t in tokens[1:8])
            camera_id = int(tokens[8])
            rotation = quaternion_to_rotation(qw, qx, qy, qz)
        except ValueError as error:
            raise DatasetError(f"{where}: bad image line ({error})") from None
        if camera_id not in cameras:
            raise DatasetError(f"{where}: camera {camera_id} is not in cameras.txt; the image has no intrinsics")
        name = tokens[9].strip()
        path = next((d / name for d in image_dirs if (d / name).is_file()), None)
        if path is None:
            raise DatasetError(f"{where}: image {name} not found in {', '.join(str(d) for d in image_dirs)}")
        camera_from_world = np.eye(4)
        camera_from_world[:3, :3] = rotation
        camera_from_world[:3, 3] = [tx, ty, tz]
        frames.append(
            Frame(
                name=str(Path(name).with_suffix("").as_posix()),
                color_path=path,
                depth_path=None,
                world_from_camera=np.linalg.inv(camera_from_world),
                intrinsics=cameras[camera_id],
            )
        )
    if not frames:
        raise DatasetError(f"{model / 'images.txt'}: no images")
    frames.sort(key=_natural_key)
    return Dataset(root=root, layout="colmap", split=None, frames=frames)


def _natural_key(frame: Frame):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", frame.name)]


# ----------------------------------------------------------------------------------------------- transforms.json


def transforms_file(root: Path, split: str | None) -> Path | None:
    candidates = [root / "transforms.json"]
    if split is not None:
        candidates.insert(0, root / f"transforms_{split}.json")
    return next((c for c in candidates if c.is_file()), None)


def _image_size(path: Path) -> tuple[int, int]:
    try:
        with Image.open(path) as image:
            return image.size
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as error:
        raise DatasetError(f"{path}: cannot read image ({error})") from None


def _transforms_intrinsics(values: dict, image_path: Path, where: str) -> Intrinsics:
    if "w" in values and "h" in values:
        width, height = int(values["w"]), int(values["h"])
    else:
        width, height = _image_size(image_path)
    fx, fy = values.get("fl_x"), values.get("fl_y")
    if fx is None and "camera_angle_x" in values:
        fx = 0.5 * width / math.tan(0.5 * float(values["camera_angle_x"]))
    if fy is None and "camera_angle_y" in values:
        fy = 0.5 * height / math.tan(0.5 * float(values["camera_angle_y"]))
    if fx is None and fy is None:
        raise DatasetError(
            f"{where}: no camera intrinsics (give fl_x/fl_y/cx/cy/w/h or camera_angle_x); a capture without "
            "intrinsics cannot be triangulated"
        )
    fx = float(fx if fx is not None else fy)
    fy = float(fy if fy is not None else fx)
    cx = float(values.get("cx", width / 2.0)) - 0.5
    cy = float(values.get("cy", height / 2.0)) - 0.5
    distortion = tuple(float(values.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3"))
    return _intrinsics(fx, fy, cx, cy, width, height, distortion, where)


def _frame_image(root: Path, file_path: str, where: str) -> Path:
    path = (root / file_path).resolve() if not Path(file_path).is_absolute() else Path(file_path)
    if path.is_file():
        return path
    for suffix in IMAGE_SUFFIXES:  # NeRF synthetic scenes leave out the extension
        candidate = path.with_name(path.name + suffix)
        if candidate.is_file():
            return candidate
    raise DatasetError(f"{where}: image {file_path} not found under {root}")


def read_transforms(root: Path, split: str | None = None) -> Dataset:
    path = transforms_file(root, split)
    if path is None:
        raise DatasetError(f"{root}: no transforms.json")
    try:
        content = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path}: not a readable JSON file ({error})") from None
    if not isinstance(content, dict) or not isinstance(content.get("frames"), list) or not content["frames"]:
        raise DatasetError(f"{path}: expected an object with a non-empty 'frames' list")
    shared = {k: v for k, v in content.items() if k != "frames"}
    frames = []
    for number, entry in enumerate(content["frames"]):
        where = f"{path} frame {number}"
        if not isinstance(entry, dict) or "file_path" not in entry or "transform_matrix" not in entry:
            raise DatasetError(f"{where}: each frame needs file_path and transform_matrix")
        image_path = _frame_image(path.parent, str(entry["file_path"]), where)
        try:
            matrix = np.asarray(entry["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise DatasetError(f"{where}: transform_matrix must be a 4x4 matrix of numbers") from None
        if matrix.shape == (3, 4):
            matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
        if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
            raise DatasetError(f"{where}: transform_matrix must be a finite 4x4 matrix, found shape {matrix.shape}")
        rotation = matrix[:3, :3]
        if abs(np.linalg.det(rotation) - 1.0) > 1e-2 or np.abs(rotation.T @ rotation - np.eye(3)).max() > 1e-2:
            raise DatasetError(f"{where}: transform_matrix is not a rigid motion (scaled or mirrored rotation)")
        intrinsics = _transforms_intrinsics({**shared, **entry}, image_path, where)
        name = Path(str(entry["file_path"])).with_suffix("").as_posix().lstrip("./") or f"frame-{number:06d}"
        frames.append(
            Frame(
                name=name,
                color_path=image_path,
                depth_path=None,
                world_from_camera=matrix @ OPENGL_TO_OPENCV,
                intrinsics=intrinsics,
            )
        )
    return Dataset(root=root, layout="transforms", split=split, frames=frames)
