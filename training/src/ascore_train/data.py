"""Dataset readers and 7-Scenes depth registration.

This module owns everything about files on disk: finding frames in the three supported layouts, reading colour
images, depth maps and poses with clear errors, and registering Kinect depth to the colour camera.

Layouts (detected by `open_dataset`):
- "7scenes": the original Microsoft layout, seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt} with
  TrainSplit.txt / TestSplit.txt ("sequence1" lines) selecting sequences.
- "flat": frame-XXXXXX.{color.jpg|color.png,depth.png,pose.txt} in one folder (or its `frames/` subfolder), as in
  shared/data/7scenes-redkitchen; an optional depth-camera-intrinsics.txt overrides the depth camera's K.
- "dsacstar": the DSAC*/ACE layout, [train|test]/{rgb,depth,poses,calibration}/ with files matched by the part of
  their name before the first dot; calibration holds a focal length (principal point at the image centre) or a
  3x3 matrix; depth there is already registered to the colour image.

Frames carry `world_from_camera` (4x4 camera-to-world, metres, OpenCV axes) for the colour camera. 7-Scenes poses
are used as the colour camera's, as DSAC* and ACE do for their published numbers (the RedKitchen README notes the
poses fit the depth camera slightly better; `poses_are_depth_camera=True` applies that reading instead).
Depth is uint16 millimetres; 0 and 65535 are invalid.

RGB-only captures (no depth; for `ascore-train triangulate`): "colmap" (a COLMAP text model) and "transforms" (a
NeRF-style transforms.json), read by capture.py. `open_dataset(..., rgb_only=True)` ignores depth in any layout.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from .errors import DatasetError

INVALID_DEPTH_VALUES_MM = (0, 65535)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, pixel centres at integer coordinates, for an image of width x height."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    # OpenCV lens distortion (k1, k2, p1, p2, k3) on normalised coordinates; all zero = pinhole. Unchanged by resizing.
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    def resized(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of this image resized to width x height (K scaled by the resize factors)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height, self.distortion)

    def to_dict(self) -> dict:
        values = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        values |= {"width": self.width, "height": self.height}
        if self.has_distortion:
            values["distortion_k1_k2_p1_p2_k3"] = list(self.distortion)
        return values


# 7-Scenes (reference-facts.md): colour f = 525, depth f = 585, both centred, 640x480.
SEVEN_SCENES_COLOR = Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)
SEVEN_SCENES_DEPTH = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)
# Kinect depth-to-colour extrinsic published by LIRIS (used by ACE): colour_from_depth, metres.
SEVEN_SCENES_COLOR_FROM_DEPTH = np.array(
    [
        [0.99996518012567637, 0.0026765126468950343, -0.0079041012313000904, -0.025558943178152542],
        [-0.0027409311281316700, 0.99996302803027592, -0.0081504520778013286, 0.00010109636268061706],
        [0.0078819942130445332, 0.0081718328771890631, 0.99993554558014031, 0.0020318321729487039],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame. `depth_intrinsics` and `color_from_depth` are None when the depth is already registered
    to the colour image (then it has the colour image's size)."""

    name: str
    color_path: Path
    depth_path: Path | None
    world_from_camera: np.ndarray = field(repr=False)
    intrinsics: Intrinsics
    depth_intrinsics: Intrinsics | None = None
    color_from_depth: np.ndarray | None = field(default=None, repr=False)

    @property
    def index(self) -> int | None:
        """The frame number: the last group of digits in the name (frame-000123 -> 123)."""
        digits = re.findall(r"\d+", self.name)
        return int(digits[-1]) if digits else None


@dataclass
class Dataset:
    root: Path
    layout: str
    split: str | None
    frames: list[Frame]

    def summary(self) -> dict:
        """What a manifest, report or contract records of the dataset: its folder's name, never its path (a scene
        file must not say where it was trained; issue 20)."""
        return {"name": self.root.name, "layout": self.layout, "split": self.split, "frames": len(self.frames)}


def portable_summary(summary: dict | None) -> dict | None:
    """`summary` with an absolute `root` (caches written before issue 20) replaced by the folder's name."""
    if not summary or "root" not in summary:
        return summary
    portable = {key: value for key, value in summary.items() if key != "root"}
    portable["name"] = Path(summary["root"]).name
    return portable


def _read_matrix(path: Path, shape: tuple[int, int], what: str, shape_message: str) -> np.ndarray:
    """A whitespace-separated matrix of `shape` from a text file, or a DatasetError naming the file."""
    try:
        matrix = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path}: cannot read {what} ({error})") from None
    if matrix.shape != shape:
        raise DatasetError(f"{path}: {shape_message}, found shape {matrix.shape}")
    return matrix


def read_pose(path: Path) -> np.ndarray:
    """A 4x4 rigid transform from a text file; rejects anything that is not an invertible rigid motion."""
    matrix = _read_matrix(path, (4, 4), "pose", "a pose must be a 4x4 matrix")
    if not np.all(np.isfinite(matrix)):
        raise DatasetError(f"{path}: pose has non-finite values")
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise DatasetError(f"{path}: pose's last row must be 0 0 0 1, found {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    det = float(np.linalg.det(rotation))
    if abs(det) < 1e-6:
        raise DatasetError(f"{path}: pose is not invertible (determinant of its rotation is {det:.3g})")
    # 7-Scenes rotations are orthonormal to ~1e-6; 1e-2 only rejects matrices that are not rotations at all.
    orthogonality_error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if det < 0 or orthogonality_error > 1e-2:
        raise DatasetError(
            f"{path}: pose is not a rigid motion (det {det:.4f}, |R^T R - I| = {orthogonality_error:.3g})"
        )
    return matrix


def read_gray_image(
    path: Path, expected: Intrinsics | None = None, size_wh: tuple[int, int] | None = None
) -> np.ndarray:
    """Grayscale uint8 (ITU-R 601-2 luma, PIL "L"), optionally resized (bilinear, antialiased) to size_wh."""
    try:
        with Image.open(path) as image:
            image.load()
            if expected is not None and image.size != (expected.width, expected.height):
                raise DatasetError(
                    f"{path}: image is {image.size[0]}x{image.size[1]}, its intrinsics are for "
                    f"{expected.width}x{expected.height}"
                )
            gray = image.convert("L")
            if size_wh is not None and gray.size != tuple(size_wh):
                gray = gray.resize(tuple(size_wh), Image.BILINEAR)
            return np.asarray(gray, dtype=np.uint8).copy()
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as error:
        raise DatasetError(f"{path}: cannot read image ({error})") from None


def read_depth_mm(path: Path, width: int, height: int) -> np.ndarray:
    """uint16 depth in millimetres, checked to be width x height; invalid values are left as they are."""
    try:
        with Image.open(path) as image:
            depth = np.asarray(image)
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as error:
        raise DatasetError(f"{path}: cannot read depth image ({error})") from None
    if depth.ndim != 2:
        raise DatasetError(f"{path}: depth must be a single-channel 16-bit image, found shape {depth.shape}")
    if depth.shape != (height, width):
        raise DatasetError(
            f"{path}: depth is {depth.shape[1]}x{depth.shape[0]}, expected {width}x{height} "
            "(the depth camera's image size)"
        )
    if depth.dtype not in (np.uint16, np.int32, np.uint32, np.int64):
        raise DatasetError(f"{path}: depth must be 16-bit millimetres, found {depth.dtype}")
    return depth.astype(np.uint16)


def valid_depth_m(depth_mm: np.ndarray) -> np.ndarray:
    """Millimetres -> metres as float32, with the invalid markers (0, 65535) set to 0."""
    depth_m = depth_mm.astype(np.float32) / 1000.0
    depth_m[np.isin(depth_mm, INVALID_DEPTH_VALUES_MM)] = 0.0
    return depth_m


def register_depth(
    depth_mm: np.ndarray, depth_intrinsics: Intrinsics, color_intrinsics: Intrinsics, color_from_depth: np.ndarray
) -> np.ndarray:
    """Depth of the colour image in metres (0 = no depth), from a depth map of another camera.

    Back-projects each valid depth pixel with the depth camera's K, moves it into the colour camera with
    `color_from_depth`, projects with the colour K to the nearest pixel and keeps the nearest surface (z-buffer).
    """
    depth_m = valid_depth_m(depth_mm)
    v_px, u_px = np.nonzero(depth_m > 0)
    z_m = depth_m[v_px, u_px].astype(np.float64)
    points_depth_n3 = np.stack(
        [
            (u_px - depth_intrinsics.cx) / depth_intrinsics.fx * z_m,
            (v_px - depth_intrinsics.cy) / depth_intrinsics.fy * z_m,
            z_m,
        ],
        axis=1,
    )
    points_color_n3 = points_depth_n3 @ color_from_depth[:3, :3].T + color_from_depth[:3, 3]
    z_color_m = points_color_n3[:, 2]
    in_front = z_color_m > 1e-6
    points_color_n3, z_color_m = points_color_n3[in_front], z_color_m[in_front]
    u_color = np.rint(color_intrinsics.fx * points_color_n3[:, 0] / z_color_m + color_intrinsics.cx).astype(np.int64)
    v_color = np.rint(color_intrinsics.fy * points_color_n3[:, 1] / z_color_m + color_intrinsics.cy).astype(np.int64)
    inside = (u_color >= 0) & (u_color < color_intrinsics.width) & (v_color >= 0) & (v_color < color_intrinsics.height)
    pixel = v_color[inside] * color_intrinsics.width + u_color[inside]
    z_color_m = z_color_m[inside]
    # Z-buffer: sort by pixel, then depth; the first entry of each pixel is its nearest surface.
    order = np.lexsort((z_color_m, pixel))
    pixel, z_color_m = pixel[order], z_color_m[order]
    first = np.ones(len(pixel), dtype=bool)
    first[1:] = pixel[1:] != pixel[:-1]
    registered_m = np.zeros(color_intrinsics.height * color_intrinsics.width, dtype=np.float32)
    registered_m[pixel[first]] = z_color_m[first]
    return registered_m.reshape(color_intrinsics.height, color_intrinsics.width)


def load_color_depth_m(frame: Frame) -> np.ndarray:
    """The frame's depth in metres registered to its colour image (colour image size); raises if it has none."""
    if frame.depth_path is None:
        raise DatasetError(f"frame {frame.name}: no depth map (needed for ground truth)")
    if frame.depth_intrinsics is None:
        depth_mm = read_depth_mm(frame.depth_path, frame.intrinsics.width, frame.intrinsics.height)
        return valid_depth_m(depth_mm)
    depth_mm = read_depth_mm(frame.depth_path, frame.depth_intrinsics.width, frame.depth_intrinsics.height)
    return register_depth(depth_mm, frame.depth_intrinsics, frame.intrinsics, frame.color_from_depth)


# ----------------------------------------------------------------------------------------------- layouts


def _require_dir(path: Path, what: str) -> Path:
    if not path.exists():
        raise DatasetError(f"{path}: {what} does not exist")
    if not path.is_dir():
        raise DatasetError(f"{path}: {what} is not a folder")
    return path


def _frame_key(path: Path) -> str:
    """frame-000001.color.png -> frame-000001 (the part before the first dot)."""
    return path.name.split(".", 1)[0]


def _match(kind_a: str, files_a: list[Path], kind_b: str, files_b: list[Path], where: Path) -> list[tuple[Path, Path]]:
    keys_a = {_frame_key(p): p for p in files_a}
    keys_b = {_frame_key(p): p for p in files_b}
    if keys_a.keys() != keys_b.keys():
        only_a = sorted(keys_a.keys() - keys_b.keys())
        only_b = sorted(keys_b.keys() - keys_a.keys())
        detail = []
        if only_a:
            detail.append(f"{kind_a} without {kind_b}: {', '.join(only_a[:5])}{' ...' if len(only_a) > 5 else ''}")
        if only_b:
            detail.append(f"{kind_b} without {kind_a}: {', '.join(only_b[:5])}{' ...' if len(only_b) > 5 else ''}")
        raise DatasetError(
            f"{where}: {len(files_a)} {kind_a} but {len(files_b)} {kind_b} do not match ({'; '.join(detail)})"
        )
    return [(keys_a[k], keys_b[k]) for k in sorted(keys_a)]


def _color_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("frame-*.color.*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))


def _seven_scenes_frames(folder: Path, prefix: str, color: Intrinsics, depth: Intrinsics, extrinsic, pose_is_depth):
    pairs = _match("colour images", _color_files(folder), "poses", sorted(folder.glob("frame-*.pose.txt")), folder)
    if not pairs:
        raise DatasetError(f"{folder}: no frame-XXXXXX.color.* files")
    frames = []
    depth_from_color = np.linalg.inv(extrinsic)
    for color_path, pose_path in pairs:
        key = _frame_key(color_path)
        depth_path = folder / f"{key}.depth.png"
        world_from_camera = read_pose(pose_path)
        if pose_is_depth:
            world_from_camera = world_from_camera @ depth_from_color
        frames.append(
            Frame(
                name=f"{prefix}{key}",
                color_path=color_path,
                depth_path=depth_path if depth_path.exists() else None,
                world_from_camera=world_from_camera,
                intrinsics=color,
                depth_intrinsics=depth,
                color_from_depth=extrinsic,
            )
        )
    return frames


def _read_split_file(path: Path) -> list[str]:
    if not path.exists():
        raise DatasetError(f"{path}: split file does not exist")
    sequences = []
    for line in path.read_text().split():
        match = re.fullmatch(r"sequence(\d+)", line.strip())
        if not match:
            raise DatasetError(f"{path}: expected lines like 'sequence1', found {line!r}")
        sequences.append(f"seq-{int(match.group(1)):02d}")
    return sequences


def _read_depth_intrinsics_file(path: Path) -> Intrinsics:
    k = _read_matrix(path, (3, 3), "intrinsics", "intrinsics must be a 3x3 matrix")
    return Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], SEVEN_SCENES_DEPTH.width, SEVEN_SCENES_DEPTH.height)


def _read_calibration(path: Path, color_path: Path) -> Intrinsics:
    try:
        values = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path}: cannot read calibration ({error})") from None
    try:
        with Image.open(color_path) as image:
            width, height = image.size
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as error:
        raise DatasetError(f"{color_path}: cannot read image ({error})") from None
    if values.size == 1:  # DSAC*: focal length only, principal point at the image centre
        return Intrinsics(values[0], values[0], width / 2.0, height / 2.0, width, height)
    if values.size == 9:
        k = values.reshape(3, 3)
        return Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], width, height)
    raise DatasetError(f"{path}: calibration must be one focal length or a 3x3 matrix, found {values.size} numbers")


def _dsacstar_frames(folder: Path, prefix: str) -> list[Frame]:
    rgb = _require_dir(folder / "rgb", "rgb folder")
    poses = _require_dir(folder / "poses", "poses folder")
    calibration = _require_dir(folder / "calibration", "calibration folder")
    color_files = sorted(p for p in rgb.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    pairs = _match("images", color_files, "poses", sorted(poses.glob("*.txt")), folder)
    calibration_files = {_frame_key(p): p for p in calibration.glob("*.txt")}
    depth_dir = folder / "depth"
    depth_files = {_frame_key(p): p for p in depth_dir.glob("*.png")} if depth_dir.is_dir() else {}
    if not pairs:
        raise DatasetError(f"{rgb}: no images")
    frames = []
    for color_path, pose_path in pairs:
        key = _frame_key(color_path)
        if key not in calibration_files:
            raise DatasetError(f"{calibration}: no calibration file for {key}")
        frames.append(
            Frame(
                name=f"{prefix}{key}",
                color_path=color_path,
                depth_path=depth_files.get(key),
                world_from_camera=read_pose(pose_path),
                intrinsics=_read_calibration(calibration_files[key], color_path),
            )
        )
    return frames


def detect_layout(root: Path) -> str:
    if any(root.glob("seq-*")):
        return "7scenes"
    if (root / "rgb").is_dir() or (root / "train" / "rgb").is_dir() or (root / "test" / "rgb").is_dir():
        return "dsacstar"
    if _color_files(root) or _color_files(root / "frames"):
        return "flat"
    from .capture import colmap_model_dir  # RGB-only phone captures (capture.py)

    if (root / "transforms.json").is_file() or any(root.glob("transforms_*.json")):
        return "transforms"
    if colmap_model_dir(root) is not None:
        return "colmap"
    raise DatasetError(
        f"{root}: not a dataset folder (expected seq-XX folders, frame-XXXXXX.color.* files, a frames/ folder, "
        "rgb/ poses/ calibration/ folders, a COLMAP text model (cameras.txt, images.txt) or a transforms.json)"
    )


def open_dataset(
    root: str | Path, split: str | None = None, poses_are_depth_camera: bool = False, rgb_only: bool = False
) -> Dataset:
    """Find the frames of a dataset folder in any supported layout. `split` is "train", "test" or None (all).

    `rgb_only` ignores depth maps (every Frame gets depth_path None); frames without depth files load either way.
    """
    root = _require_dir(Path(root), "dataset folder")
    if split not in (None, "train", "test"):
        raise DatasetError(f"unknown split {split!r}; use train, test or none")
    layout = detect_layout(root)
    if layout in ("colmap", "transforms"):
        from .capture import read_colmap, read_transforms

        return read_colmap(root) if layout == "colmap" else read_transforms(root, split)
    if layout == "7scenes":
        if split is None:
            sequences = sorted(p.name for p in root.glob("seq-*") if p.is_dir())
        else:
            sequences = _read_split_file(root / ("TrainSplit.txt" if split == "train" else "TestSplit.txt"))
        frames = []
        for sequence in sequences:
            folder = _require_dir(root / sequence, f"sequence folder (listed in the {split} split)")
            frames += _seven_scenes_frames(
                folder,
                f"{sequence}/",
                SEVEN_SCENES_COLOR,
                SEVEN_SCENES_DEPTH,
                SEVEN_SCENES_COLOR_FROM_DEPTH,
                poses_are_depth_camera,
            )
    elif layout == "flat":
        folder = root / "frames" if _color_files(root / "frames") else root
        depth_k_file = root / "depth-camera-intrinsics.txt"
        depth = _read_depth_intrinsics_file(depth_k_file) if depth_k_file.exists() else SEVEN_SCENES_DEPTH
        frames = _seven_scenes_frames(
            folder, "", SEVEN_SCENES_COLOR, depth, SEVEN_SCENES_COLOR_FROM_DEPTH, poses_are_depth_camera
        )
    else:
        if (root / "rgb").is_dir():
            frames = _dsacstar_frames(root, "")
        else:
            parts = ["train", "test"] if split is None else [split]
            frames = []
            for part in parts:
                frames += _dsacstar_frames(_require_dir(root / part, f"{part} folder"), f"{part}/")
    if rgb_only:
        frames = [replace(f, depth_path=None) for f in frames]
    return Dataset(root=root, layout=layout, split=split, frames=frames)


def select_frames(dataset: Dataset, spec: str | Path | None) -> Dataset:
    """Keep the frames named by `spec`: a file with one frame name per line, or comma-separated tokens, each a
    frame name, a frame number or an inclusive range of frame numbers "A-B" (frame-000100 has number 100)."""
    if spec is None:
        return dataset
    spec_path = Path(spec)
    try:
        is_file = spec_path.is_file()
    except OSError:  # a long list of numbers is not a valid file name (ENAMETOOLONG)
        is_file = False
    if is_file:
        tokens = [
            line.strip() for line in spec_path.read_text().splitlines() if line.strip() and not line.startswith("#")
        ]
    else:
        tokens = [t.strip() for t in str(spec).split(",") if t.strip()]
    names = {f.name for f in dataset.frames}
    chosen: set[str] = set()
    for token in tokens:
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", token)
        if match:
            lo = int(match.group(1))
            hi = int(match.group(2)) if match.group(2) else lo
            chosen |= {f.name for f in dataset.frames if f.index is not None and lo <= f.index <= hi}
        elif token in names:
            chosen.add(token)
        else:
            raise DatasetError(f"frame {token!r} (from --frames) is not in {dataset.root}")
    frames = [f for f in dataset.frames if f.name in chosen]
    if not frames:
        raise DatasetError(f"--frames {spec} selects no frame of {dataset.root}")
    return replace(dataset, frames=frames)
