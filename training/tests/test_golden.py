"""The committed golden tensors (tests/golden/) are what ONNX Runtime gives on the committed demo model today."""

import json

import numpy as np
from PIL import Image

from ascore_train.golden import golden

from .conftest import REPO_ROOT

GOLDEN = REPO_ROOT / "tests" / "golden" / "frame-000460.golden.json"
MODEL = REPO_ROOT / "models" / "redkitchen.onnx"


def test_committed_golden_matches_the_committed_model(redkitchen):
    committed = json.loads(GOLDEN.read_text())
    image_hw, fresh = golden(MODEL, redkitchen / "frames" / committed["image"])
    assert fresh["model_sha256"] == committed["model_sha256"], (
        "models/redkitchen.onnx changed: regenerate with `ascore-train golden --model models/redkitchen.onnx "
        "--image ../shared/data/7scenes-redkitchen/frames/frame-000460.color.jpg --out tests/golden`"
    )
    committed_input = np.asarray(Image.open(GOLDEN.parent / committed["input_png"]))
    assert np.array_equal(committed_input, image_hw)
    difference = np.abs(np.asarray(fresh["scene_coordinates"]) - np.asarray(committed["scene_coordinates"])).max()
    assert difference < 1e-5


SPARSE_GOLDEN = REPO_ROOT / "tests" / "golden" / "sparse"
SPARSE_MODEL = REPO_ROOT / "models" / "redkitchen-sparse.onnx"


def test_committed_sparse_golden_matches_the_committed_sparse_model(redkitchen):
    paths = sorted(SPARSE_GOLDEN.glob("*.golden.json"))
    assert len(paths) >= 3
    for path in paths:
        committed = json.loads(path.read_text())
        image_hw, fresh = golden(SPARSE_MODEL, redkitchen / "frames" / committed["image"])
        assert fresh["model_sha256"] == committed["model_sha256"], (
            "models/redkitchen-sparse.onnx changed: regenerate with `ascore-train golden --model "
            "models/redkitchen-sparse.onnx --image <frame> --out tests/golden/sparse` for each committed frame"
        )
        assert np.array_equal(np.asarray(Image.open(SPARSE_GOLDEN / committed["input_png"])), image_hw)
        # The trainer's torch detector and the exported graph under ONNX Runtime find the same keypoints.
        assert fresh["keypoints_torch"] == fresh["keypoints_onnxruntime"] == committed["keypoints_torch"]
        difference = np.abs(np.asarray(fresh["scene_coordinates_n3"]) - np.asarray(committed["scene_coordinates_n3"]))
        assert difference.max() < 1e-5
