"""Architecture: shapes, parameter counts against the paper, attention paths and head interleaving."""

import math

import pytest
import torch
import torch.nn.functional as F

from ascore_train.model import (
    SUPERPOINT_DETECTOR_HEAD_PARAMETERS,
    AScoreNet,
    MultiHeadAttention,
    count_parameters,
    paper_parameter_count,
)


def test_output_shape_and_stride():
    model = AScoreNet("cpu-small").eval()
    with torch.no_grad():
        coords_b3hw = model(torch.zeros(2, 1, 64, 96))
    assert coords_b3hw.shape == (2, 3, 8, 12)
    assert coords_b3hw.dtype == torch.float32


@pytest.mark.parametrize(
    ("preset", "ours", "paper_m"),
    [("lite", 5_984_323, 6.3), ("big", 16_348_995, 16.7)],
)
def test_paper_presets_match_paper_sizes(preset, ours, paper_m):
    model = AScoreNet(preset)
    assert count_parameters(model) == ours
    # The paper's totals include SuperPoint's detector head that the released weights carry (0.31 M).
    assert SUPERPOINT_DETECTOR_HEAD_PARAMETERS == 311_873
    assert abs(paper_parameter_count(model) / (paper_m * 1e6) - 1) < 0.02


def test_lite_without_detector_head_would_miss_the_paper_count():
    # Guards the docstring's claim about what is counted: the network alone is 5 % below the paper's 6.3 M.
    assert abs(count_parameters(AScoreNet("lite")) / 6.3e6 - 1) > 0.02


def test_cpu_small_preset_size_and_shape():
    model = AScoreNet("cpu-small")
    assert count_parameters(model) == 841_507
    assert model.preset.feature_dim == 128 and len(model.layers) == 3
    assert [c.out_channels for c in model.head.layers] == [256, 256, 3]


def test_big_trunk_tail_and_feature_dims():
    big = AScoreNet("big")
    assert [c.out_channels for c in big.trunk.pointwise] == [256, 512, 512]
    assert big.trunk.convPa.out_channels == 256
    lite = AScoreNet("lite")
    assert [c.out_channels for c in lite.trunk.pointwise] == [256]
    assert [c.out_channels for c in lite.head.layers] == [512, 1024, 1024, 3]
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, torch.nn.LayerNorm)) for m in big.modules())


def test_last_mlp_bias_starts_at_zero():
    model = AScoreNet("cpu-small")
    for layer in model.layers:
        assert torch.count_nonzero(layer.mlp[-1].bias) == 0
        assert torch.count_nonzero(layer.mlp[0].bias) > 0


def test_sdpa_and_matmul_paths_agree():
    model = AScoreNet("cpu-small").eval()
    image_b1hw = torch.rand(2, 1, 64, 80) * 2 - 1
    with torch.no_grad():
        model.set_attention_impl("sdpa")
        sdpa_b3hw = model(image_b1hw)
        model.set_attention_impl("matmul")
        matmul_b3hw = model(image_b1hw)
    assert sdpa_b3hw.abs().max() > 1e-3  # not trivially zero
    assert (sdpa_b3hw - matmul_b3hw).abs().max() < 1e-5


def test_heads_are_interleaved_channel_mod_heads():
    torch.manual_seed(1)
    dim, heads, n = 16, 4, 10
    attention = MultiHeadAttention(dim, heads)
    attention.impl = "matmul"
    x_bdn = torch.randn(1, dim, n)
    with torch.no_grad():
        q, k, v = attention.q(x_bdn)[0], attention.k(x_bdn)[0], attention.v(x_bdn)[0]
        out_dn = torch.zeros(dim, n)
        for h in range(heads):
            channels = [c for c in range(dim) if c % heads == h]
            scores_nn = q[channels].T @ k[channels] / math.sqrt(dim // heads)
            out_dn[channels] = (F.softmax(scores_nn, dim=-1) @ v[channels].T).T
        expected_bdn = attention.merge(out_dn[None])
        assert (attention(x_bdn) - expected_bdn).abs().max() < 1e-5
        # A blocked split (channels h*hd..(h+1)*hd) gives a different answer, so the check above can fail.
        blocked = torch.zeros(dim, n)
        hd = dim // heads
        for h in range(heads):
            channels = list(range(h * hd, (h + 1) * hd))
            scores_nn = q[channels].T @ k[channels] / math.sqrt(hd)
            blocked[channels] = (F.softmax(scores_nn, dim=-1) @ v[channels].T).T
        assert (attention(x_bdn) - attention.merge(blocked[None])).abs().max() > 1e-3


def test_scene_centre_is_added_inside_the_model():
    model = AScoreNet("cpu-small").eval()
    image_b1hw = torch.zeros(1, 1, 32, 32)
    with torch.no_grad():
        before = model(image_b1hw)
        model.scene_centre_xyz_m.copy_(torch.tensor([1.0, -2.0, 3.5]))
        after = model(image_b1hw)
    assert torch.allclose(after - before, torch.tensor([1.0, -2.0, 3.5]).reshape(1, 3, 1, 1), atol=1e-6)
