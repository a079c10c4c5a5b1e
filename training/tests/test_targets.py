"""Ground truth against analytic planes: cell convention, registration geometry, invalid-depth masking, cache."""

import numpy as np

from ascore_train.data import (
    SEVEN_SCENES_COLOR,
    SEVEN_SCENES_COLOR_FROM_DEPTH,
    SEVEN_SCENES_DEPTH,
    open_dataset,
)
from ascore_train.targets import (
    cell_centres_px,
    cell_targets,
    load_cache,
    prepare_cache,
    prepare_frame,
    resample_depth_nearest_mm,
)

from .helpers import plane_depth_m, rigid, rotation_xyz, write_frame

WORLD_FROM_CAMERA = rigid(rotation_xyz(0.3, -0.5, 0.2), [1.5, -0.4, 2.0])
NORMAL_CAM = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
DISTANCE_M = 2.0


def _plane_in_world():
    normal_world = WORLD_FROM_CAMERA[:3, :3] @ NORMAL_CAM
    return normal_world, DISTANCE_M + normal_world @ WORLD_FROM_CAMERA[:3, 3]


def _project(k_in, world_from_camera, points_n3):
    camera_from_world = np.linalg.inv(world_from_camera)
    cam = points_n3 @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    return (k_in[0, 0] * cam[:, 0] / cam[:, 2] + k_in[0, 2], k_in[1, 1] * cam[:, 1] / cam[:, 2] + k_in[1, 2])


def test_cell_centres_follow_8j_plus_4():
    u_hw, v_hw = cell_centres_px(16, 24)
    assert u_hw.shape == (2, 3)
    assert u_hw[0].tolist() == [4, 12, 20] and v_hw[:, 0].tolist() == [4, 12]


def test_plane_targets_lie_on_the_plane_and_reproject_to_cell_centres():
    depth_m = plane_depth_m(SEVEN_SCENES_COLOR, NORMAL_CAM, DISTANCE_M)
    height, width = 240, 320
    depth_mm_hw = resample_depth_nearest_mm(depth_m, SEVEN_SCENES_COLOR, height, width)
    k_in = SEVEN_SCENES_COLOR.resized(width, height).matrix()
    assert np.allclose(k_in, [[262.5, 0, 160], [0, 262.5, 120], [0, 0, 1]])
    coords_3hw, valid_hw = cell_targets(depth_mm_hw, k_in, WORLD_FROM_CAMERA)
    assert coords_3hw.shape == (3, 30, 40) and valid_hw.all()
    points_n3 = coords_3hw.reshape(3, -1).T.astype(np.float64)
    normal_world, distance_world = _plane_in_world()
    assert np.abs(points_n3 @ normal_world - distance_world).max() < 1e-3  # depth is stored in whole millimetres
    u, v = _project(k_in, WORLD_FROM_CAMERA, points_n3)
    u_hw, v_hw = cell_centres_px(height, width)
    assert np.abs(u - u_hw.ravel()).max() < 1e-3 and np.abs(v - v_hw.ravel()).max() < 1e-3


def test_registered_plane_through_the_whole_pipeline(tmp_path):
    # The plane is defined in the colour camera; the depth PNG is what the depth camera (f = 585) would see.
    depth_from_color = np.linalg.inv(SEVEN_SCENES_COLOR_FROM_DEPTH)
    normal_depth = depth_from_color[:3, :3] @ NORMAL_CAM
    distance_depth = DISTANCE_M - NORMAL_CAM @ SEVEN_SCENES_COLOR_FROM_DEPTH[:3, 3]
    depth_mm = np.rint(plane_depth_m(SEVEN_SCENES_DEPTH, normal_depth, distance_depth) * 1000)
    depth_mm[100:140, 300:340] = 65535  # original invalid marker
    depth_mm[300:340, 300:340] = 0  # invalid in some copies
    gray = np.full((480, 640), 128)
    write_frame(tmp_path / "frames", "frame-000000", gray, depth_mm, WORLD_FROM_CAMERA)
    (frame,) = open_dataset(tmp_path).frames
    sample = prepare_frame(frame, 240, 320)
    points_n3 = sample.coords_3hw[:, sample.valid_hw].T.astype(np.float64)
    normal_world, distance_world = _plane_in_world()
    assert np.abs(points_n3 @ normal_world - distance_world).max() < 3e-3
    # The colour camera sees wider (f 525 < 585): its border has no depth; its centre does.
    assert 0.6 < sample.valid_hw.mean() < 0.98
    assert sample.valid_hw[15, 20]
    # Each invalid block (centred on depth pixel (320, 120) and (320, 320)) leaves its colour cells invalid.
    depth_k = SEVEN_SCENES_DEPTH.matrix()
    for u_depth, v_depth in ((320, 120), (320, 320)):
        z_m = plane_depth_m(SEVEN_SCENES_DEPTH, normal_depth, distance_depth)[v_depth, u_depth]
        point_depth = z_m * np.linalg.solve(depth_k, [u_depth, v_depth, 1.0])
        point_color = SEVEN_SCENES_COLOR_FROM_DEPTH[:3, :3] @ point_depth + SEVEN_SCENES_COLOR_FROM_DEPTH[:3, 3]
        u_in = (525 * point_color[0] / point_color[2] + 320) / 2
        v_in = (525 * point_color[1] / point_color[2] + 240) / 2
        row, col = round((v_in - 4) / 8), round((u_in - 4) / 8)
        assert not sample.valid_hw[row, col]
        assert sample.valid_hw[row, col + 4] and sample.valid_hw[row - 4, col]  # outside the block: valid


def test_cache_round_trip(tmp_path):
    depth_mm = np.rint(plane_depth_m(SEVEN_SCENES_DEPTH, [0, 0, 1], 1.5) * 1000)
    for index in range(2):
        write_frame(
            tmp_path / "data", f"frame-{index:06d}", np.full((480, 640), 90 + index), depth_mm, WORLD_FROM_CAMERA
        )
    dataset = open_dataset(tmp_path / "data")
    folder = prepare_cache(dataset, tmp_path / "cache", 48, 64, progress=False)
    assert folder.name == "48x64"
    manifest, samples = load_cache(folder)
    assert manifest["frames"] == ["frame-000000", "frame-000001"]
    assert [int(s.image_hw[0, 0]) for s in samples] == [90, 91]
    direct = prepare_frame(dataset.frames[1], 48, 64)
    assert np.array_equal(samples[1].coords_3hw, direct.coords_3hw)
    assert np.array_equal(samples[1].valid_hw, direct.valid_hw)
