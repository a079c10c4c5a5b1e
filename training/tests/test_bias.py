"""The mapping-frame bias check: the similarity fit, and a shrunk oracle model that must show its known scale."""

import json

import numpy as np
import pytest

from ascore_train.bias import similarity_fit
from ascore_train.cli import main
from ascore_train.data import open_dataset, select_frames
from ascore_train.evaluate import evaluate_bias
from ascore_train.targets import prepare_frame

from .helpers import rotation_xyz
from .test_evaluate import HEIGHT, WIDTH, _oracle_model


def test_similarity_fit_recovers_scale_rotation_and_translation():
    rng = np.random.default_rng(1)
    source = rng.normal(size=(500, 3))
    rotation = rotation_xyz(0.3, -0.2, 0.9)
    target = 0.95 * source @ rotation.T + [1.0, -2.0, 0.5]
    scale, fitted_rotation, translation = similarity_fit(source, target)
    assert scale == pytest.approx(0.95, abs=1e-9)
    assert np.allclose(fitted_rotation, rotation, atol=1e-9) and np.allclose(translation, [1.0, -2.0, 0.5])
    # Noise on the fitted side (the predictions) does not bias the scale.
    noisy = target + rng.normal(scale=0.05, size=target.shape)
    assert similarity_fit(source, noisy)[0] == pytest.approx(0.95, abs=0.01)


@pytest.mark.parametrize("shrink", [1.0, 0.95])
def test_bias_check_reports_the_scale_of_a_shrunk_model(redkitchen, tmp_path, shrink, capsys):
    dataset = select_frames(open_dataset(redkitchen), "frame-000420")
    sample = prepare_frame(dataset.frames[0], HEIGHT, WIDTH)
    centroid = sample.coords_3hw[:, sample.valid_hw].mean(axis=1)[:, None, None]
    coords_3hw = centroid + shrink * (sample.coords_3hw - centroid)
    coords_3hw[:, ~sample.valid_hw] = np.nan  # no prediction where there is no depth: PnP on the valid cells only
    _oracle_model(tmp_path / "oracle.onnx", coords_3hw.astype(np.float32))
    report = evaluate_bias(tmp_path / "oracle.onnx", dataset, progress=False)
    summary, (frame,) = report["summary"], report["frames"]
    assert frame["scale"] == pytest.approx(shrink, abs=1e-4)
    assert summary["overall_scale"] == pytest.approx(shrink, abs=1e-4)
    x_cm, y_cm, z_cm = frame["camera_axis_error_cm"]
    if shrink == 1.0:
        assert summary["warnings"] == [] and frame["translation_cm"] < 1.0
        assert frame["ray_radius_ratio"] == pytest.approx(1.0, abs=1e-3)
    else:
        # A map shrunk about its centroid looks farther away: the camera moves back along its optical axis.
        assert any("shrunk" in w for w in summary["warnings"])
        assert z_cm < -1.0 or z_cm > 1.0
        assert abs(z_cm) > 3 * max(abs(x_cm), abs(y_cm))
    # The CLI writes it into the evaluate JSON and prints the summary line.
    out = tmp_path / "eval.json"
    argv = ["evaluate", "--model", str(tmp_path / "oracle.onnx"), "--dataset", str(redkitchen)]
    assert main([*argv, "--frames", "frame-000420", "--json", str(out), "--bias-check"]) == 0
    written = json.loads(out.read_text())["bias_check"]["summary"]
    assert written["overall_scale"] == pytest.approx(shrink, abs=1e-4)
    printed = capsys.readouterr().out
    assert "bias check on 1 frames" in printed and (("warning:" in printed) == (shrink != 1.0))
