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
