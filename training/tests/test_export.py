"""ONNX export: contract metadata, plain ops only, and ONNX Runtime parity with PyTorch on a real frame."""

import onnx
import pytest
import torch

from ascore_train.contract import CONTRACT_KEY, read_contract
from ascore_train.data import open_dataset, read_gray_image
from ascore_train.errors import ExportError
from ascore_train.export import check_parity, export_onnx, image_tensor
from ascore_train.model import AScoreNet, count_parameters

HEIGHT, WIDTH = 64, 80


@pytest.fixture(scope="module")
def exported(redkitchen, tmp_path_factory):
    torch.manual_seed(0)
    model = AScoreNet("cpu-small").eval()
    model.scene_centre_xyz_m.copy_(torch.tensor([0.5, -1.25, 2.0]))
    path = tmp_path_factory.mktemp("export") / "scene.onnx"
    contract = export_onnx(model, path, HEIGHT, WIDTH, training={"frames": 4})
    frame = open_dataset(redkitchen).frames[0]
    image_b1hw = image_tensor(read_gray_image(frame.color_path, size_wh=(WIDTH, HEIGHT)))
    return model, path, contract, image_b1hw


def test_onnx_runtime_matches_pytorch_on_a_real_frame(exported):
    model, path, _, image_b1hw = exported
    difference = check_parity(model, path, image_b1hw, tolerance=1e-4)
    print(f"ONNX Runtime vs PyTorch: max |diff| = {difference:.2e} m")
    # The check can fail: a perturbed model no longer matches the exported file.
    with torch.no_grad():
        model.head.layers[-1].bias.add_(1e-3)
    try:
        with pytest.raises(ExportError, match="differs from PyTorch"):
            check_parity(model, path, image_b1hw, tolerance=1e-4)
    finally:
        with torch.no_grad():
            model.head.layers[-1].bias.sub_(1e-3)


def test_contract_is_embedded(exported):
    model, path, contract, _ = exported
    assert read_contract(path) == contract
    assert contract["format"] == "ascore-scene-v1" and contract["mode"] == "dense"
    assert contract["input"] == {
        **contract["input"],
        "height": 64,
        "width": 80,
        "channels": 1,
        "normalisation": "x/255*2-1",
    }
    assert contract["stride"] == 8 and contract["cell_centre"] == "8j+4,8i+4"
    assert contract["output"] == {"name": "scene_coordinates", "shape": [1, 3, 8, 10], "units": "m", "frame": "world"}
    assert contract["scene_offset"] == [0.5, -1.25, 2.0] and contract["scene_offset_applied"] == "in_graph"
    assert contract["architecture"]["preset"] == "cpu-small"
    assert contract["architecture"]["parameters"] == count_parameters(model) == 841_507
    assert contract["training"] == {"frames": 4} and contract["accuracy"] is None
    keys = [p.key for p in onnx.load(str(path)).metadata_props]
    assert keys.count(CONTRACT_KEY) == 1


def test_graph_uses_plain_ops_at_opset_17(exported):
    _, path, _, _ = exported
    graph = onnx.load(str(path))
    assert any(o.domain in ("", "ai.onnx") and o.version == 17 for o in graph.opset_import)
    ops = {node.op_type for node in graph.graph.node}
    assert {"MatMul", "Softmax", "Conv", "MaxPool"} <= ops
    assert not ops & {"Attention", "MultiHeadAttention", "Einsum", "LayerNormalization"}
    (shape,) = [[d.dim_value for d in i.type.tensor_type.shape.dim] for i in graph.graph.input]
    assert shape == [1, 1, HEIGHT, WIDTH]


def test_training_path_is_restored_after_export(exported):
    model, *_ = exported
    assert {m.impl for m in model.modules() if hasattr(m, "impl")} == {"sdpa"}


def test_bad_export_size(tmp_path):
    with pytest.raises(ExportError, match="multiples of 8"):
        export_onnx(AScoreNet("cpu-small"), tmp_path / "x.onnx", 60, 80)
