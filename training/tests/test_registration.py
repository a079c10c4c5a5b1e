"""Depth registration on real RedKitchen frames: one frame's registered depth, moved into a nearby frame with the
poses, agrees with that frame's own registered depth; and the registration is what makes it agree."""

import numpy as np
import pytest

from ascore_train.data import (
    SEVEN_SCENES_COLOR,
    SEVEN_SCENES_DEPTH,
    load_color_depth_m,
    open_dataset,
    read_depth_mm,
    register_depth,
    valid_depth_m,
)

# Frame pairs 20-40 frames apart (8-25 cm of camera motion) in three blocks of the recording. Measured medians
# (mm): registered 7.7 / 8.4 / 6.3; the depth camera's own frame (raw depth, f = 585) 7.3 / 8.1 / 6.6; raw depth
# misread as the colour image (f = 525, no extrinsic) 10.3 / 22.2 / 16.6.
PAIRS = [("frame-000000", "frame-000040"), ("frame-000410", "frame-000430"), ("frame-000820", "frame-000840")]


def _agreement_m(depth_a_m, depth_b_m, world_from_a, world_from_b, k):
    """Median |z predicted from A - z measured in B| over B pixels that see A's points, and how many there are."""
    v, u = np.nonzero(depth_a_m > 0)
    z = depth_a_m[v, u].astype(np.float64)
    points_a = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=1)
    b_from_a = np.linalg.inv(world_from_b) @ world_from_a
    points_b = points_a @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    in_front = points_b[:, 2] > 0.1
    points_b = points_b[in_front]
    ub = np.rint(k.fx * points_b[:, 0] / points_b[:, 2] + k.cx).astype(int)
    vb = np.rint(k.fy * points_b[:, 1] / points_b[:, 2] + k.cy).astype(int)
    inside = (ub >= 0) & (ub < k.width) & (vb >= 0) & (vb < k.height)
    measured = depth_b_m[vb[inside], ub[inside]]
    predicted = points_b[inside, 2]
    has_depth = measured > 0
    return float(np.median(np.abs(predicted[has_depth] - measured[has_depth]))), int(has_depth.sum())


@pytest.fixture(scope="module")
def frames(redkitchen):
    return {f.name: f for f in open_dataset(redkitchen).frames}


@pytest.mark.parametrize(("name_a", "name_b"), PAIRS)
def test_registered_depth_agrees_across_frames(frames, name_a, name_b):
    a, b = frames[name_a], frames[name_b]
    registered_a, registered_b = load_color_depth_m(a), load_color_depth_m(b)
    median_m, count = _agreement_m(registered_a, registered_b, a.world_from_camera, b.world_from_camera, a.intrinsics)
    print(f"{name_a}->{name_b}: registered median agreement {median_m * 1000:.1f} mm over {count} pixels")
    assert count > 100_000
    assert median_m < 0.015

    # Registration must keep the geometry as consistent as the depth camera's own frame (raw depth, f = 585) ...
    raw_a = valid_depth_m(read_depth_mm(a.depth_path, 640, 480))
    raw_b = valid_depth_m(read_depth_mm(b.depth_path, 640, 480))
    native_m, _ = _agreement_m(raw_a, raw_b, a.world_from_camera, b.world_from_camera, SEVEN_SCENES_DEPTH)
    print(f"{name_a}->{name_b}: depth camera's own frame median {native_m * 1000:.1f} mm")
    assert median_m < native_m + 0.002
    # ... and a wrong registration (raw depth taken as the colour image) is clearly worse, so this test can fail.
    wrong_m, _ = _agreement_m(raw_a, raw_b, a.world_from_camera, b.world_from_camera, SEVEN_SCENES_COLOR)
    print(f"{name_a}->{name_b}: unregistered (f = 525) median {wrong_m * 1000:.1f} mm")
    assert wrong_m > 1.2 * median_m


def test_invalid_depth_is_masked(frames):
    # frame-000033's depth PNG holds both markers (0 and 65535); neither may come out as a depth.
    frame = frames["frame-000033"]
    raw = read_depth_mm(frame.depth_path, 640, 480)
    assert (raw == 0).any() and (raw == 65535).any()
    registered = load_color_depth_m(frame)
    assert registered.max() < 10.0 and registered.min() == 0.0
    assert 0.5 < (registered > 0).mean() < 1.0
    # Pixels of the 65535 marker get no depth of their own: registering only the valid pixels gives the same map.
    cleaned = raw.copy()
    cleaned[raw == 65535] = 0
    assert np.array_equal(
        load_color_depth_m(frame),
        register_depth(cleaned, frame.depth_intrinsics, frame.intrinsics, frame.color_from_depth),
    )
