"""Augmentation consistency: warped coordinates reproject onto the warped pixels, and the warped image shows at
each cell the texture of the world point that the warped coordinate map claims is there."""

import numpy as np

from ascore_train.augment import AugmentConfig, augment_sample, invert_affine, random_affine, warp_image, warp_targets
from ascore_train.data import SEVEN_SCENES_COLOR
from ascore_train.targets import cell_centres_px, cell_targets, resample_depth_nearest_mm

from .helpers import plane_depth_m, rigid, rotation_xyz

HEIGHT, WIDTH = 120, 160
WORLD_FROM_CAMERA = rigid(rotation_xyz(-0.2, 0.4, 0.1), [0.3, 1.0, -0.5])


def _scene():
    depth_m = plane_depth_m(SEVEN_SCENES_COLOR, [0.1, 0.3, 1.0], 1.8)
    depth_mm_hw = resample_depth_nearest_mm(depth_m, SEVEN_SCENES_COLOR, HEIGHT, WIDTH)
    k_in = SEVEN_SCENES_COLOR.resized(WIDTH, HEIGHT).matrix()
    return depth_mm_hw, k_in


def _texture(points_n3):
    """Grey level painted on the world: smooth so bilinear sampling reproduces it to a fraction of a level."""
    return 128 + 60 * np.sin(points_n3[:, 0] * 9.0) * np.cos(points_n3[:, 1] * 7.0)


def test_identity_warp_reproduces_cached_targets():
    depth_mm_hw, k_in = _scene()
    identity = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    warped, valid = warp_targets(depth_mm_hw, k_in, WORLD_FROM_CAMERA, identity)
    cached, cached_valid = cell_targets(depth_mm_hw, k_in, WORLD_FROM_CAMERA)
    assert np.array_equal(valid, cached_valid) and np.allclose(warped, cached)


def test_warped_coordinates_reproject_onto_warped_pixels():
    depth_mm_hw, k_in = _scene()
    rng = np.random.default_rng(3)
    camera_from_world = np.linalg.inv(WORLD_FROM_CAMERA)
    u_t, v_t = cell_centres_px(HEIGHT, WIDTH)
    fractions = []
    for _ in range(20):
        target_from_source = random_affine(rng, HEIGHT, WIDTH, AugmentConfig())
        coords_3hw, valid_hw = warp_targets(depth_mm_hw, k_in, WORLD_FROM_CAMERA, target_from_source)
        points = coords_3hw[:, valid_hw].T.astype(np.float64)
        cam = points @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
        source_uv = np.stack(
            [k_in[0, 0] * cam[:, 0] / cam[:, 2] + k_in[0, 2], k_in[1, 1] * cam[:, 1] / cam[:, 2] + k_in[1, 2]]
        )
        target_uv = target_from_source[:, :2] @ source_uv + target_from_source[:, 2:]
        error_px = np.hypot(target_uv[0] - u_t[valid_hw], target_uv[1] - v_t[valid_hw])
        assert error_px.max() < 0.05  # coordinates are float32 in metres
        fractions.append(valid_hw.mean())
    # Some warps push part of the image out of view: those cells must be invalid, the others valid.
    assert min(fractions) < 0.9 and max(fractions) > 0.5


def test_warped_image_and_coordinates_show_the_same_world_point():
    depth_mm_hw, k_in = _scene()
    u, v = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
    z = depth_mm_hw / 1000.0
    cam = np.stack([(u - k_in[0, 2]) / k_in[0, 0] * z, (v - k_in[1, 2]) / k_in[1, 1] * z, z], axis=-1).reshape(-1, 3)
    world = cam @ WORLD_FROM_CAMERA[:3, :3].T + WORLD_FROM_CAMERA[:3, 3]
    image_hw = np.clip(_texture(world), 0, 255).reshape(HEIGHT, WIDTH).astype(np.uint8)
    rng = np.random.default_rng(5)
    config = AugmentConfig(brightness_grey=0.0)
    u_t, v_t = cell_centres_px(HEIGHT, WIDTH)
    for _ in range(10):
        warped_hw, coords_3hw, valid_hw, _ = augment_sample(image_hw, depth_mm_hw, k_in, WORLD_FROM_CAMERA, rng, config)
        seen = warped_hw[v_t[valid_hw].astype(int), u_t[valid_hw].astype(int)]
        expected = _texture(coords_3hw[:, valid_hw].T.astype(np.float64))
        assert np.median(np.abs(seen - expected)) < 2.0
        # A wrong warp direction would paint other texture there: compare with the unwarped cell targets.
        unwarped, unwarped_valid = cell_targets(depth_mm_hw, k_in, WORLD_FROM_CAMERA)
        both = valid_hw & unwarped_valid
        wrong = _texture(unwarped[:, both].T.astype(np.float64))
        assert np.median(np.abs(warped_hw[v_t[both].astype(int), u_t[both].astype(int)] - wrong)) > 5.0


def test_out_of_image_pixels_are_noise_and_brightness_shifts():
    image_hw = np.full((HEIGHT, WIDTH), 100, dtype=np.uint8)
    shift_out = np.array([[1.0, 0, WIDTH * 0.5], [0, 1.0, 0]])  # target = source + W/2: left half from outside
    warped = warp_image(image_hw, shift_out, np.random.default_rng(0))
    assert np.all(warped[:, WIDTH // 2 + 1 :] == 100)
    assert warped[:, : WIDTH // 2 - 1].std() > 50
    assert np.allclose(invert_affine(invert_affine(shift_out)), shift_out)
    depth_mm_hw, k_in = _scene()
    brightened, *_ = augment_sample(
        image_hw,
        depth_mm_hw,
        k_in,
        WORLD_FROM_CAMERA,
        np.random.default_rng(1),
        AugmentConfig(scale_range=(1.0, 1.0), rotation_deg=0, shear_deg=0, translation_fraction=0),
    )
    assert abs(float(np.median(brightened)) - 100) > 0.01 and abs(float(np.median(brightened)) - 100) <= 20
