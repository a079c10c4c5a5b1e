"""Sparse mode: bilinear sampling convention, the network, the one-file ONNX export and its parity, localization."""

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from ascore_train.contract import CONTRACT_KEY, read_contract
from ascore_train.data import open_dataset, read_gray_image, select_frames
from ascore_train.detector import DetectorConfig, HarrisDetector, detect_keypoints, normalise_image
from ascore_train.errors import ExportError
from ascore_train.model import SuperPointTrunk, count_parameters, get_preset
from ascore_train.sparse import (
    SPARSE_PRESETS,
    SparseLocalizer,
    SparseNet,
    check_sparse_parity,
    default_threshold_px,
    export_sparse_onnx,
    localize_frame_sparse,
    parity_differences,
    sample_bilinear,
    sample_bilinear_np,
)
from ascore_train.targets import prepare_frame, scene_coordinates_at

from .conftest import shared_root

HEIGHT, WIDTH = 48, 64


@pytest.fixture(scope="module")
def redkitchen_or_skip() -> Path:
    root = shared_root() / "data" / "7scenes-redkitchen"
    if not (root / "frames").is_dir():
        pytest.skip(f"{root}: shared RedKitchen frames not found")
    return root


def _linear_map(h: int, w: int, dim: int, dtype=torch.float64):
    rng = np.random.default_rng(1)
    a, b, c0 = rng.normal(size=dim), rng.normal(size=dim), rng.normal()
    j, i = np.meshgrid(np.arange(w), np.arange(h))
    f_dhw = a[:, None, None] * (8 * j + 4) + b[:, None, None] * (8 * i + 4) + c0
    return torch.tensor(f_dhw[None], dtype=dtype), a, b, c0


def test_sampling_of_a_linear_map_is_exact_inside():
    h, w, dim = 5, 7, 6
    features, a, b, c0 = _linear_map(h, w, dim)
    rng = np.random.default_rng(2)
    # Interior: between the first and last cell centres, (4, 4) .. (8(w-1)+4, 8(h-1)+4), including both ends.
    u = np.concatenate([rng.uniform(4, 8 * (w - 1) + 4, 50), [4.0, 8 * (w - 1) + 4, 12.0, 13.5]])
    v = np.concatenate([rng.uniform(4, 8 * (h - 1) + 4, 50), [4.0, 8 * (h - 1) + 4, 4.0, 20.0]])
    keypoints = torch.tensor(np.stack([u, v], axis=1)[None])
    sampled = sample_bilinear(features, keypoints)[0].numpy()
    expected = u[:, None] * a + v[:, None] * b + c0
    assert sampled.shape == (len(u), dim)
    np.testing.assert_allclose(sampled, expected, atol=1e-9)
    np.testing.assert_allclose(sample_bilinear_np(features[0].numpy(), np.stack([u, v], 1)), expected, atol=1e-4)


def test_sampling_clamps_at_the_borders():
    h, w, dim = 5, 7, 3
    features, a, b, c0 = _linear_map(h, w, dim)
    # Outside the span of cell centres the position is clamped to it, per axis.
    u = np.array([0.0, 2.5, -10.0, 63.0, 55.0, 30.0])
    v = np.array([0.0, 20.0, 39.0, 3.0, 100.0, -1.0])
    u_clamped = np.clip(u, 4, 8 * (w - 1) + 4)
    v_clamped = np.clip(v, 4, 8 * (h - 1) + 4)
    keypoints = torch.tensor(np.stack([u, v], axis=1)[None])
    sampled = sample_bilinear(features, keypoints)[0].numpy()
    np.testing.assert_allclose(sampled, u_clamped[:, None] * a + v_clamped[:, None] * b + c0, atol=1e-9)
    # The corner pixels give exactly the corner cells.
    corners = torch.tensor([[[0.0, 0.0], [WIDTH - 1.0, HEIGHT - 1.0]]], dtype=torch.float64)
    out = sample_bilinear(features, corners)[0]
    assert torch.equal(out[0], features[0, :, 0, 0]) and torch.equal(out[1], features[0, :, h - 1, w - 1])


def test_sampling_at_cell_centres_and_midpoints_of_an_arbitrary_map():
    features = torch.randn(2, 5, 4, 6)
    keypoints = torch.tensor([[[8 * 2 + 4, 8 * 1 + 4], [8 * 0 + 4, 8 * 3 + 4]], [[8 * 5 + 4, 4], [8.0, 4.0]]])
    out = sample_bilinear(features, keypoints)
    assert torch.equal(out[0, 0], features[0, :, 1, 2]) and torch.equal(out[0, 1], features[0, :, 3, 0])
    assert torch.equal(out[1, 0], features[1, :, 0, 5])
    assert torch.allclose(out[1, 1], (features[1, :, 0, 0] + features[1, :, 0, 1]) / 2)  # halfway between cells
    rng = np.random.default_rng(3)
    random_kp = rng.uniform(-5, 60, size=(40, 2)).astype(np.float32)
    torch_out = sample_bilinear(features[:1], torch.from_numpy(random_kp)[None])[0].numpy()
    np.testing.assert_allclose(sample_bilinear_np(features[0].numpy(), random_kp), torch_out, atol=1e-6)


def test_presets():
    sparse, small = SPARSE_PRESETS["sparse"], SPARSE_PRESETS["cpu-small-sparse"]
    lite, cpu_small = get_preset("lite"), get_preset("cpu-small")
    assert sparse.trunk_widths == lite.trunk_widths and sparse.feature_dim == 256
    assert small.trunk_widths == cpu_small.trunk_widths and small.feature_dim == cpu_small.feature_dim == 128
    for preset in (sparse, small):
        assert preset.attention_layers == 4 and preset.head_widths == (512, 1024) and preset.heads == 4
    model = SparseNet("sparse")
    assert [(m.in_features, m.out_features) for m in model.head.layers] == [(256, 512), (512, 1024), (1024, 3)]
    assert isinstance(model.trunk, SuperPointTrunk) and len(model.layers) == 4
    assert count_parameters(model) == 4_277_571
    assert count_parameters(SparseNet("cpu-small-sparse")) == 1_501_091
    with pytest.raises(ValueError, match="unknown sparse preset"):
        SparseNet("lite")


def test_features_are_unit_norm_per_cell_and_shapes():
    model = SparseNet("cpu-small-sparse").eval()
    image = torch.rand(2, 1, HEIGHT, WIDTH) * 2 - 1
    with torch.no_grad():
        features = model.features(image)
        assert features.shape == (2, 128, HEIGHT // 8, WIDTH // 8) and features.dtype == torch.float32
        np.testing.assert_allclose(torch.linalg.vector_norm(features, dim=1).numpy(), 1.0, atol=1e-5)
        keypoints = torch.rand(2, 17, 2) * torch.tensor([WIDTH - 1, HEIGHT - 1])
        coords = model(image, keypoints)
        assert coords.shape == (2, 17, 3)
        assert model.coordinates(torch.zeros(9, 128)).shape == (9, 3)
    # The scene offset is added after the head.
    model.scene_centre_xyz_m.copy_(torch.tensor([1.0, -2.0, 3.5]))
    with torch.no_grad():
        model.head.layers[-1].weight.zero_()
        model.head.layers[-1].bias.zero_()
        assert torch.equal(model.coordinates(torch.randn(4, 128)), torch.tensor([[1.0, -2.0, 3.5]]).expand(4, 3))


def test_gradients_reach_the_trunk_through_the_sampling():
    model = SparseNet("cpu-small-sparse").train()
    image = torch.rand(1, 1, HEIGHT, WIDTH) * 2 - 1
    coords = model(image, torch.tensor([[[10.3, 7.9], [40.0, 30.5]]]))
    coords.sum().backward()
    assert model.trunk.conv1a.weight.grad is not None and model.trunk.conv1a.weight.grad.abs().sum() > 0


def test_last_head_layer_stays_fp32_under_autocast():
    model = SparseNet("cpu-small-sparse")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.zeros(1, 1, HEIGHT, WIDTH), torch.tensor([[[10.0, 10.0]]]))
    assert out.dtype == torch.float32


# --- export -----------------------------------------------------------------------------------------------------

EXPORT_H, EXPORT_W = 120, 160
DETECTOR = DetectorConfig(threshold=1e-4, nms_radius_px=3, max_keypoints=256, border_px=4)


@pytest.fixture(scope="module")
def exported(redkitchen_or_skip, tmp_path_factory):
    torch.manual_seed(0)
    model = SparseNet("cpu-small-sparse").eval()
    model.scene_centre_xyz_m.copy_(torch.tensor([0.5, -1.25, 2.0]))
    path = tmp_path_factory.mktemp("sparse-export") / "sparse.onnx"
    contract = export_sparse_onnx(model, DETECTOR, path, EXPORT_H, EXPORT_W, training={"frames": 3})
    frame = select_frames(open_dataset(redkitchen_or_skip), "frame-000060").frames[0]
    image_hw = read_gray_image(frame.color_path, size_wh=(EXPORT_W, EXPORT_H))
    return model, path, contract, image_hw, frame


def test_sparse_contract_is_embedded(exported):
    model, path, contract, _, _ = exported
    assert read_contract(path) == contract
    assert [p.key for p in onnx.load(str(path)).metadata_props].count(CONTRACT_KEY) == 1
    assert contract["format"] == "ascore-scene-v1" and contract["mode"] == "sparse"
    assert contract["input"]["name"] == "image" and contract["input"]["normalisation"] == "x/255*2-1"
    assert (contract["input"]["height"], contract["input"]["width"]) == (EXPORT_H, EXPORT_W)
    assert contract["stride"] == 8 and contract["cell_centre"] == "8j+4,8i+4"
    assert contract["scene_offset"] == [0.5, -1.25, 2.0] and contract["scene_offset_applied"] == "in_graph"
    assert contract["detector"] == {
        "kind": "harris",
        "threshold": 1e-4,
        "nms_radius_px": 3,
        "max_keypoints": 256,
        "border_px": 4,
        "harris_k": 0.04,
        "output": "keypoint_scores",
        "selection": "score>0, score desc, ties row-major asc, first max_keypoints",
    }
    assert contract["features"] == {
        "name": "features",
        "shape": [1, 128, 15, 20],
        "normalisation": "l2_per_cell",
        "sampling": "bilinear, gx=(u-4)/8, gy=(v-4)/8, clamped",
    }
    assert contract["head"] == {"input": "descriptors", "shape": [256, 128]}
    assert contract["output"] == {"name": "scene_coordinates", "shape": [256, 3], "units": "m", "frame": "world"}
    assert contract["architecture"]["preset"] == "cpu-small-sparse"
    assert contract["architecture"]["parameters"] == count_parameters(model)
    assert contract["training"] == {"frames": 3} and contract["accuracy"] is None


def test_sparse_graph_io_and_ops(exported):
    _, path, _, _, _ = exported
    graph = onnx.load(str(path))
    assert any(o.domain in ("", "ai.onnx") and o.version == 17 for o in graph.opset_import)

    def io(values):
        return [(v.name, [d.dim_value for d in v.type.tensor_type.shape.dim]) for v in values]

    assert io(graph.graph.input) == [("image", [1, 1, EXPORT_H, EXPORT_W]), ("descriptors", [256, 128])]
    assert io(graph.graph.output) == [
        ("keypoint_scores", [1, 1, EXPORT_H, EXPORT_W]),
        ("features", [1, 128, 15, 20]),
        ("scene_coordinates", [256, 3]),
    ]
    ops = {node.op_type for node in graph.graph.node}
    assert {"MatMul", "Softmax", "Conv", "MaxPool", "Equal"} <= ops
    # Sampling is the server's job: no gather or grid sampling in the graph.
    assert not ops & {"GridSample", "Gather", "GatherElements", "GatherND", "Attention", "Einsum"}


def test_sparse_parity_on_a_real_frame(exported):
    model, path, _, image_hw, _ = exported
    image_b1hw = normalise_image(image_hw)
    differences = check_sparse_parity(model, DETECTOR, path, image_b1hw, tolerance=1e-5)
    print(f"sparse ONNX Runtime vs PyTorch: {differences}")
    # Random descriptors too (the head half is independent of the image).
    random = parity_differences(model, DETECTOR, path, image_b1hw, torch.randn(256, 128))
    assert random["scene_coordinates"] <= 1e-5
    # The check can fail: a perturbed model no longer matches the file.
    with torch.no_grad():
        model.head.layers[-1].bias.add_(1e-3)
    try:
        with pytest.raises(ExportError, match="differs from PyTorch on scene_coordinates"):
            check_sparse_parity(model, DETECTOR, path, image_b1hw, tolerance=1e-5)
    finally:
        with torch.no_grad():
            model.head.layers[-1].bias.sub_(1e-3)
    assert {m.impl for m in model.modules() if hasattr(m, "impl")} == {"sdpa"}


def test_onnx_halves_give_the_torch_keypoints_and_coordinates(exported):
    model, path, contract, image_hw, _ = exported
    localizer = SparseLocalizer(path, contract, threads=1)
    out = localizer.run(image_hw)
    expected_keypoints = detect_keypoints(image_hw, DETECTOR)
    assert len(expected_keypoints) > 20
    np.testing.assert_array_equal(out["keypoints"], expected_keypoints)
    with torch.no_grad():
        expected = model(normalise_image(image_hw), torch.from_numpy(expected_keypoints)[None])[0].numpy()
    np.testing.assert_allclose(out["coordinates"], expected, atol=1e-5)
    # The torch detector at the contract's settings is the one in the file.
    with torch.no_grad():
        assert HarrisDetector(DETECTOR)(normalise_image(image_hw)).shape == (1, 1, EXPORT_H, EXPORT_W)


def test_bad_sparse_export_size(tmp_path):
    with pytest.raises(ExportError, match="multiples of 8"):
        export_sparse_onnx(SparseNet("cpu-small-sparse"), DETECTOR, tmp_path / "x.onnx", 60, 80)


# --- localization -----------------------------------------------------------------------------------------------


class _OracleLocalizer:
    """Stands in for SparseLocalizer: the true world points at the detector's keypoints, some made outliers."""

    def __init__(self, sample, width, height):
        self.width, self.height, self.sample = width, height, sample

    def run(self, image_hw):
        keypoints = detect_keypoints(image_hw, DETECTOR)
        points, valid = scene_coordinates_at(
            keypoints[:, 0].astype(np.float64),
            keypoints[:, 1].astype(np.float64),
            self.sample.depth_mm_hw,
            self.sample.k_in,
            self.sample.world_from_camera,
        )
        rng = np.random.default_rng(0)
        points[~valid] = rng.uniform(-5, 5, size=(int((~valid).sum()), 3))
        points[::5] += rng.uniform(-1, 1, size=points[::5].shape)  # 20 % outliers
        return {"keypoints": keypoints, "coordinates": points.astype(np.float32), "inference_ms": 0.0}


def test_sparse_localization_with_oracle_points(redkitchen_or_skip):
    frame = select_frames(open_dataset(redkitchen_or_skip), "frame-000420").frames[0]
    sample = prepare_frame(frame, EXPORT_H, EXPORT_W)
    result = localize_frame_sparse(
        _OracleLocalizer(sample, EXPORT_W, EXPORT_H), frame, default_threshold_px(EXPORT_W), min_inliers=10
    )
    assert result["localized"] and result["keypoints"] > 20
    assert result["translation_cm"] < 2.0 and result["rotation_deg"] < 1.0
    assert default_threshold_px(160) == pytest.approx(3.0) and default_threshold_px(640) == 12.0
