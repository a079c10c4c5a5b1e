"""Small builders for synthetic scenes and temporary datasets used by several tests."""

from pathlib import Path

import numpy as np
from PIL import Image

from ascore_train.data import Intrinsics


def rotation_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    r_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    r_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return r_z @ r_y @ r_x


def rigid(rotation: np.ndarray, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = translation
    return matrix


def plane_depth_m(k: Intrinsics, normal_cam, distance_m: float) -> np.ndarray:
    """Depth image (metres) of the plane normal . X = distance seen by a camera with intrinsics k."""
    normal_cam = np.asarray(normal_cam, dtype=np.float64)
    v, u = np.meshgrid(np.arange(k.height), np.arange(k.width), indexing="ij")
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, dtype=np.float64)], axis=-1)
    return distance_m / (rays @ normal_cam)


def write_frame(folder: Path, name: str, gray_hw: np.ndarray, depth_mm_hw: np.ndarray, pose: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(gray_hw, dtype=np.uint8)).convert("RGB").save(folder / f"{name}.color.png")
    Image.fromarray(np.asarray(depth_mm_hw, dtype=np.uint16)).save(folder / f"{name}.depth.png")
    np.savetxt(folder / f"{name}.pose.txt", pose)
