"""The Harris detector: corners where they are, the selection order, and ONNX parity."""

import numpy as np
import pytest
import torch

from ascore_train.data import read_gray_image
from ascore_train.detector import (
    DetectorConfig,
    HarrisDetector,
    detect_keypoints,
    normalise_image,
    select_keypoints,
)
from ascore_train.export import legacy_onnx_export

from .conftest import shared_root


def _square_image() -> np.ndarray:
    image = np.full((60, 80), 40, dtype=np.uint8)
    image[20:40, 25:55] = 200  # corners at pixels (25, 20), (54, 20), (25, 39), (54, 39)
    return image


def test_detector_config_round_trip():
    config = DetectorConfig(threshold=0.5, nms_radius_px=2, max_keypoints=100, border_px=3)
    values = config.to_dict()
    assert values["kind"] == "harris" and values["harris_k"] == 0.04
    assert DetectorConfig.from_dict(values) == config
    assert DetectorConfig().max_keypoints == 512 and DetectorConfig().nms_radius_px == 3
    with pytest.raises(ValueError):
        DetectorConfig(max_keypoints=0)


def test_detector_finds_the_corners_of_a_square():
    keypoints = detect_keypoints(_square_image(), DetectorConfig(threshold=1e-3))
    assert len(keypoints) == 4
    corners = np.array([[25, 20], [54, 20], [25, 39], [54, 39]], dtype=np.float32)
    for corner in corners:
        assert np.min(np.abs(keypoints - corner).max(axis=1)) <= 1.0, (corner, keypoints)


def test_detector_scores_are_zero_off_keypoints_and_at_the_border():
    image = _square_image()
    image[0:6, 0:6] = 255  # a corner at (5, 5) inside the 4 px border band and one at (0..5) on the edge
    detector = HarrisDetector(DetectorConfig(threshold=1e-3, border_px=8))
    with torch.no_grad():
        scores = detector(normalise_image(image))[0, 0].numpy()
    assert scores.shape == image.shape
    assert np.all(scores[:8] == 0) and np.all(scores[:, :8] == 0)
    assert np.all(scores[-8:] == 0) and np.all(scores[:, -8:] == 0)
    assert (scores > 0).sum() == 4


def test_select_keypoints_orders_by_score_then_row_major():
    scores = np.zeros((4, 5), dtype=np.float32)
    scores[0, 3] = 1.0
    scores[2, 1] = 2.0
    scores[1, 4] = 1.0  # tie with (3, 0): row-major index 9 > 3
    scores[3, 0] = 0.5
    scores[3, 4] = -1.0  # negative: never a keypoint
    keypoints = select_keypoints(scores)
    assert keypoints.dtype == np.float32
    np.testing.assert_array_equal(keypoints, [[1, 2], [3, 0], [4, 1], [0, 3]])
    np.testing.assert_array_equal(select_keypoints(torch.from_numpy(scores)[None, None], 2), [[1, 2], [3, 0]])
    assert select_keypoints(np.zeros((3, 3))).shape == (0, 2)


def test_detector_exports_to_onnx_and_matches_on_a_real_frame(tmp_path):
    onnxruntime = pytest.importorskip("onnxruntime")
    frame = shared_root() / "data" / "7scenes-redkitchen" / "frames" / "frame-000000.color.jpg"
    if not frame.exists():
        pytest.skip(f"{frame} not found")
    image = read_gray_image(frame, size_wh=(160, 120))
    detector = HarrisDetector(DetectorConfig()).eval()
    path = tmp_path / "harris.onnx"
    input_b1hw = normalise_image(image)
    legacy_onnx_export(detector, (input_b1hw,), path, ["image"], ["scores"])
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    onnx_scores = session.run(None, {"image": input_b1hw.numpy()})[0]
    with torch.no_grad():
        torch_scores = detector(input_b1hw).numpy()
    assert onnx_scores.shape == (1, 1, 120, 160)
    np.testing.assert_allclose(onnx_scores, torch_scores, rtol=1e-4, atol=1e-7)
    torch_keypoints = select_keypoints(torch_scores, 512)
    assert 50 <= len(torch_keypoints) <= 512
    np.testing.assert_array_equal(select_keypoints(onnx_scores, 512), torch_keypoints)
