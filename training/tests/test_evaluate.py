"""The reference evaluation: metric definitions, and the whole pipeline with an oracle model on a real frame."""

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from ascore_train.cli import main
from ascore_train.contract import CONTRACT_KEY
from ascore_train.data import open_dataset, select_frames
from ascore_train.evaluate import evaluate, pose_errors, summarise
from ascore_train.targets import prepare_frame

from .helpers import rigid, rotation_xyz

HEIGHT, WIDTH = 240, 320


def test_pose_errors():
    gt = rigid(rotation_xyz(0.1, 0.2, 0.3), [1.0, 2.0, 3.0])
    est = gt.copy()
    est[:3, 3] += [0.03, 0.04, 0.0]
    est[:3, :3] = rotation_xyz(0.0, 0.0, np.radians(2.0)) @ gt[:3, :3]
    translation_cm, rotation_deg = pose_errors(est, gt)
    assert translation_cm == pytest.approx(5.0) and rotation_deg == pytest.approx(2.0)


def test_summary_uses_strict_thresholds_and_the_upper_median():
    frames = [
        {"localized": True, "translation_cm": 1.0, "rotation_deg": 0.5, "inference_ms": 1.0},
        {"localized": True, "translation_cm": 5.0, "rotation_deg": 1.0, "inference_ms": 1.0},  # t == 5: not < 5
        {"localized": True, "translation_cm": 3.0, "rotation_deg": 4.9, "inference_ms": 1.0},
        {"localized": False, "translation_cm": None, "rotation_deg": None, "inference_ms": 1.0},
    ]
    summary = summarise(frames)
    assert summary["frames"] == 4 and summary["localized"] == 3
    assert summary["median_translation_cm"] == 5.0  # sorted [1, 3, 5, inf][2]: upper median, numpy would say 4
    assert summary["median_rotation_deg"] == 4.9
    assert summary["pct_5cm_5deg"] == 50.0
    assert summary["pct_10cm_5deg"] == 75.0
    assert summary["pct_2cm_2deg"] == 25.0
    assert "upper median" in summary["definitions"]


def _oracle_model(path, coords_3hw):
    """An ONNX model that outputs fixed coordinates (the image only enters multiplied by zero)."""
    constant = numpy_helper.from_array(coords_3hw[None].astype(np.float32), "coords")
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["mean"], keepdims=1),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
        helper.make_node("Add", ["coords", "nothing"], ["scene_coordinates"]),
    ]
    graph = helper.make_graph(
        nodes,
        "oracle",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 1, HEIGHT, WIDTH])],
        [helper.make_tensor_value_info("scene_coordinates", TensorProto.FLOAT, [1, 3, HEIGHT // 8, WIDTH // 8])],
        initializer=[constant, numpy_helper.from_array(np.zeros(1, np.float32), "zero")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    contract = {
        "format": "ascore-scene-v1",
        "mode": "dense",
        "input": {"name": "image", "height": HEIGHT, "width": WIDTH, "channels": 1, "normalisation": "x/255*2-1"},
        "stride": 8,
        "cell_centre": "8j+4,8i+4",
        "output": {"name": "scene_coordinates", "units": "m", "frame": "world"},
        "scene_offset": [0.0, 0.0, 0.0],
        "scene_offset_applied": "in_graph",
    }
    entry = model.metadata_props.add()
    entry.key, entry.value = CONTRACT_KEY, json.dumps(contract)
    onnx.save(model, str(path))


def test_oracle_model_localizes_with_small_error(redkitchen, tmp_path, capsys):
    dataset = select_frames(open_dataset(redkitchen), "frame-000420")
    sample = prepare_frame(dataset.frames[0], HEIGHT, WIDTH)
    coords_3hw = sample.coords_3hw.copy()
    rng = np.random.default_rng(0)
    # Cells without depth get wild outliers that RANSAC must reject.
    coords_3hw[:, ~sample.valid_hw] = rng.uniform(-5, 5, size=(3, int((~sample.valid_hw).sum())))
    _oracle_model(tmp_path / "oracle.onnx", coords_3hw)
    report = evaluate(tmp_path / "oracle.onnx", dataset, progress=False)
    (frame,) = report["frames"]
    assert frame["localized"] and frame["inliers"] >= 0.9 * sample.valid_hw.sum()
    assert frame["translation_cm"] < 1.0 and frame["rotation_deg"] < 0.5
    assert report["summary"]["pct_2cm_2deg"] == 100.0
    # The same through the CLI, written as JSON.
    out = tmp_path / "eval.json"
    argv = ["evaluate", "--model", str(tmp_path / "oracle.onnx"), "--dataset", str(redkitchen)]
    assert main([*argv, "--frames", "frame-000420", "--json", str(out)]) == 0
    written = json.loads(out.read_text())
    for key in ("frames", "localized", "median_translation_cm", "median_rotation_deg", "pct_5cm_5deg"):
        assert key in written["summary"]
    assert written["summary"]["median_translation_cm"] == pytest.approx(frame["translation_cm"], abs=1e-6)
    capsys.readouterr()


def test_evaluate_rejects_a_model_without_contract(redkitchen, tmp_path, capsys):
    graph = helper.make_graph(
        [helper.make_node("Identity", ["image"], ["out"])],
        "bare",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1])],
    )
    onnx.save(
        helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8), str(tmp_path / "bare.onnx")
    )
    argv = ["evaluate", "--model", str(tmp_path / "bare.onnx"), "--dataset", str(redkitchen), "--json", "x.json"]
    assert main(argv) == 2
    assert "no ascore.contract metadata" in capsys.readouterr().err
