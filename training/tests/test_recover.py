"""`ascore-train recover`: a dense scene file read back into a checkpoint that exports to the same graph outputs and
starts a fine-tune (`train --init-from`); files it cannot read back are refused and nothing is written."""

import numpy as np
import onnx
import pytest
import torch

from ascore_train.cli import main
from ascore_train.contract import onnx_session
from ascore_train.errors import ExportError
from ascore_train.export import export_onnx
from ascore_train.model import AScoreNet
from ascore_train.recover import checkpoint_from_onnx
from ascore_train.train import load_checkpoint

HEIGHT, WIDTH = 64, 80


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    torch.manual_seed(3)
    model = AScoreNet("cpu-small").eval()
    model.scene_centre_xyz_m.copy_(torch.tensor([0.5, -1.25, 2.0]))
    # As after training, no two parameters hold equal values (the exporter shares equal constants, such as the
    # zero-initialised biases of a fresh model, under one name).
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(torch.randn_like(parameter) * 1e-3)
    path = tmp_path_factory.mktemp("recover") / "scene.onnx"
    training = {
        "dataset": {"name": "synthetic"},
        "frames": 4,
        "iterations": 7,
        "resolution": [HEIGHT, WIDTH],
        "config": {"batch_size": 4, "lr": 1e-4, "schedule": "scaled", "seed": 0, "augment": True, "precision": "fp32"},
    }
    export_onnx(model, path, HEIGHT, WIDTH, training=training)
    return model, path


def outputs(path, image_b1hw):
    (coords,) = onnx_session(path, threads=1).run(None, {"image": image_b1hw})
    return coords


def test_recovered_checkpoint_has_the_weights_and_exports_the_same_outputs(scene, tmp_path):
    model, path = scene
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    assert main(["recover", "--model", str(path), "--out", str(checkpoint)]) == 0
    payload = load_checkpoint(checkpoint)
    assert payload["preset"] == "cpu-small" and payload["iteration"] == 7
    for key, tensor in model.state_dict().items():
        assert torch.equal(payload["model"][key], tensor), key
    again = tmp_path / "again.onnx"
    assert main(["export", "--checkpoint", str(checkpoint), "--out", str(again)]) == 0
    image_b1hw = np.random.default_rng(1).uniform(-1, 1, (1, 1, HEIGHT, WIDTH)).astype(np.float32)
    assert np.abs(outputs(again, image_b1hw) - outputs(path, image_b1hw)).max() < 1e-6


def test_files_it_cannot_read_back_are_refused_and_nothing_is_written(scene, tmp_path):
    _, path = scene
    broken = tmp_path / "broken.onnx"
    graph = onnx.load(str(path))
    graph.graph.initializer[0].name = "renamed"
    onnx.save(graph, str(broken))
    out = tmp_path / "checkpoint.pt"
    with pytest.raises(ExportError, match="no initialiser"):
        checkpoint_from_onnx(broken, out)
    assert not out.exists()
