"""The A-SCoRe dense network: SuperPoint VGG trunk, SuperGlue-style self-attention, per-cell coordinate head.

This module owns the architecture and its presets, exactly as in shared/docs/reference-facts.md (the released
A-SCoRe code, which differs from the paper's text): no normalisation layers, ReLU only, 4 interleaved heads,
update x <- x + MLP([x | merge(attn(x))]).

Input: `image_b1hw`, one-channel grayscale scaled to [-1, 1] (x/255*2-1), H and W multiples of 8.
Output: `coords_b3hw`, scene coordinates in metres in the dataset (world) frame, one per 8x8 cell; cell (i, j)
belongs to input pixel (8j+4, 8i+4). The scene centre (mean of the training coordinates) is a buffer added to the
head's output inside the graph, so an exported model outputs world coordinates directly.

Attention has two code paths with identical parameters: "sdpa" (torch's scaled_dot_product_attention, used in
training for its memory use) and "matmul" (plain MatMul/Softmax, switched on for ONNX export so that tract-onnx
and ONNX Runtime see only basic ops). `set_attention_impl` switches every layer.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

# The released A-SCoRe weights (and so the paper's parameter totals) also carry SuperPoint's detector head, which
# the dense model never uses: convDa 3x3 128->256 (295,168) + convDb 1x1 256->65 (16,705) = 311,873 parameters.
SUPERPOINT_DETECTOR_HEAD_PARAMETERS = (128 * 256 * 9 + 256) + (256 * 65 + 65)


@dataclass(frozen=True)
class Preset:
    """Architecture sizes. `trunk_widths` are the four VGG blocks (two 3x3 convs each, 2x2 max-pool after the
    first three); then one 3x3 conv to `stem_width` and the 1x1 chain `pointwise_widths` (ReLU between, none
    after the last); D = pointwise_widths[-1]. The head is D -> head_widths... -> 3 with ReLU between."""

    name: str
    trunk_widths: tuple[int, int, int, int]
    stem_width: int
    pointwise_widths: tuple[int, ...]
    attention_layers: int
    heads: int
    head_widths: tuple[int, ...]
    origin: str

    @property
    def feature_dim(self) -> int:
        return self.pointwise_widths[-1]


PRESETS: dict[str, Preset] = {
    # The paper's dense lite model (A-SCoRe D-L): D = 256. 5,984,323 parameters in this network; the paper's
    # 6.3 M also counts the unused detector head (5,984,323 + 311,873 = 6,296,196).
    "lite": Preset("lite", (64, 64, 128, 128), 256, (256,), 5, 4, (512, 1024, 1024), "paper"),
    # The paper's dense big model (A-SCoRe D-B): D = 512. 16,348,995 parameters here; with the detector head
    # 16,660,868 (paper: 16.7 M).
    "big": Preset("big", (64, 64, 128, 128), 256, (256, 512, 512), 5, 4, (512, 1024, 1024), "paper"),
    # Ours, not the paper's: for CPU-only training (shared/docs/stack-notes.md). Trunk widths halved, D = 128,
    # 3 attention layers, head 128-256-256-3: 841,507 parameters.
    "cpu-small": Preset("cpu-small", (32, 32, 64, 64), 128, (128,), 3, 4, (256, 256), "ascore"),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


class SuperPointTrunk(nn.Module):
    """VGG-style trunk of SuperPoint (no normalisation), stride 8, ending in D channels with no activation."""

    def __init__(self, preset: Preset):
        super().__init__()
        c1, c2, c3, c4 = preset.trunk_widths
        self.pool = nn.MaxPool2d(kernel_size=2, stride=2)
        self.conv1a = nn.Conv2d(1, c1, 3, padding=1)
        self.conv1b = nn.Conv2d(c1, c1, 3, padding=1)
        self.conv2a = nn.Conv2d(c1, c2, 3, padding=1)
        self.conv2b = nn.Conv2d(c2, c2, 3, padding=1)
        self.conv3a = nn.Conv2d(c2, c3, 3, padding=1)
        self.conv3b = nn.Conv2d(c3, c3, 3, padding=1)
        self.conv4a = nn.Conv2d(c3, c4, 3, padding=1)
        self.conv4b = nn.Conv2d(c4, c4, 3, padding=1)
        self.convPa = nn.Conv2d(c4, preset.stem_width, 3, padding=1)
        widths = (preset.stem_width, *preset.pointwise_widths)
        self.pointwise = nn.ModuleList(nn.Conv2d(a, b, 1) for a, b in zip(widths[:-1], widths[1:], strict=True))

    def forward(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.conv1a(image_b1hw))
        x = self.pool(F.relu(self.conv1b(x)))
        x = F.relu(self.conv2a(x))
        x = self.pool(F.relu(self.conv2b(x)))
        x = F.relu(self.conv3a(x))
        x = self.pool(F.relu(self.conv3b(x)))
        x = F.relu(self.conv4a(x))
        x = F.relu(self.conv4b(x))
        x = F.relu(self.convPa(x))
        for index, conv in enumerate(self.pointwise):
            x = conv(x)
            if index + 1 < len(self.pointwise):
                x = F.relu(x)
        return x


class MultiHeadAttention(nn.Module):
    """SuperGlue's attention: 1x1 q/k/v/merge with bias; channel c of a projection belongs to head c % heads."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"feature dimension {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.head_dim = dim // heads
        self.q = nn.Conv1d(dim, dim, 1)
        self.k = nn.Conv1d(dim, dim, 1)
        self.v = nn.Conv1d(dim, dim, 1)
        self.merge = nn.Conv1d(dim, dim, 1)
        # "sdpa" for training, "matmul" for export; set through AScoreNet.set_attention_impl.
        self.impl = "sdpa"

    def _split_heads(self, x_bdn: torch.Tensor) -> torch.Tensor:
        # view(B, head_dim, heads, N) puts channel c = d * heads + h in head h = c % heads (interleaved).
        b, _, n = x_bdn.shape
        return x_bdn.reshape(b, self.head_dim, self.heads, n).permute(0, 2, 3, 1)  # b, heads, n, head_dim

    def forward(self, x_bdn: torch.Tensor) -> torch.Tensor:
        b, d, n = x_bdn.shape
        q_bhnk = self._split_heads(self.q(x_bdn))
        k_bhnk = self._split_heads(self.k(x_bdn))
        v_bhnk = self._split_heads(self.v(x_bdn))
        if self.impl == "sdpa":
            # Contiguous inputs let the CPU kernel take its fast path: 0.95 -> 0.51 s per cpu-small training
            # iteration (240x320, batch 4, bf16, 2 cores). Default scale 1/sqrt(head_dim).
            q_bhnk, k_bhnk, v_bhnk = q_bhnk.contiguous(), k_bhnk.contiguous(), v_bhnk.contiguous()
            out_bhnk = F.scaled_dot_product_attention(q_bhnk, k_bhnk, v_bhnk)
        elif self.impl == "matmul":
            scores_bhnn = torch.matmul(q_bhnk, k_bhnk.transpose(-1, -2)) * (1.0 / math.sqrt(self.head_dim))
            out_bhnk = torch.matmul(torch.softmax(scores_bhnn, dim=-1), v_bhnk)
        else:
            raise ValueError(f"unknown attention implementation {self.impl!r}")
        out_bdn = out_bhnk.permute(0, 3, 1, 2).reshape(b, d, n)  # back to channel c = d * heads + h
        return self.merge(out_bdn)


def set_attention_impl(network: nn.Module, impl: str) -> None:
    """Switch every attention layer of `network` to "sdpa" (training) or "matmul" (export)."""
    if impl not in ("sdpa", "matmul"):
        raise ValueError(f"unknown attention implementation {impl!r}")
    for module in network.modules():
        if isinstance(module, MultiHeadAttention):
            module.impl = impl


class AttentionalLayer(nn.Module):
    """Self-attention layer with the concatenate-then-MLP residual update: x + MLP([x | merge(attn(x))])."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.attention = MultiHeadAttention(dim, heads)
        self.mlp = nn.Sequential(nn.Conv1d(2 * dim, 2 * dim, 1), nn.ReLU(), nn.Conv1d(2 * dim, dim, 1))
        # As in SuperGlue: the last bias starts at zero so each layer starts close to the identity plus a message.
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, x_bdn: torch.Tensor) -> torch.Tensor:
        message_bdn = self.attention(x_bdn)
        return x_bdn + self.mlp(torch.cat([x_bdn, message_bdn], dim=1))


class CoordinateHead(nn.Module):
    """Per-cell MLP (1x1 convs) D -> head_widths... -> 3 with ReLU between layers."""

    def __init__(self, dim: int, widths: tuple[int, ...]):
        super().__init__()
        sizes = (dim, *widths, 3)
        self.layers = nn.ModuleList(nn.Conv2d(a, b, 1) for a, b in zip(sizes[:-1], sizes[1:], strict=True))

    def forward(self, x_bdhw: torch.Tensor) -> torch.Tensor:
        for index, conv in enumerate(self.layers):
            x_bdhw = conv(x_bdhw)
            if index + 1 < len(self.layers):
                x_bdhw = F.relu(x_bdhw)
        return x_bdhw


class AttentionEncoder(nn.Module):
    """What dense and sparse A-SCoRe share: the SuperPoint-like trunk (stride 8), the self-attention layers over the
    cells, and the scene offset buffer. Subclasses add their head; their state-dict keys stay `trunk.*`,
    `layers.*` and `scene_centre_xyz_m`."""

    stride = 8

    def __init__(self, preset: Preset):
        super().__init__()
        self.preset = preset
        self.trunk = SuperPointTrunk(preset)
        self.layers = nn.ModuleList(
            AttentionalLayer(preset.feature_dim, preset.heads) for _ in range(preset.attention_layers)
        )
        # Mean of the training coordinates, metres, world frame; the head predicts coordinates relative to it.
        self.register_buffer("scene_centre_xyz_m", torch.zeros(3))

    def set_attention_impl(self, impl: str) -> None:
        set_attention_impl(self, impl)

    def encode(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        """image_b1hw in [-1, 1] -> the attention output per cell, [B, D, H/8, W/8]."""
        features_bdhw = self.trunk(image_b1hw)
        b, d, h, w = features_bdhw.shape
        x_bdn = features_bdhw.reshape(b, d, h * w)
        for layer in self.layers:
            x_bdn = layer(x_bdn)
        return x_bdn.reshape(b, d, h, w)


class AScoreNet(AttentionEncoder):
    """The dense A-SCoRe model: image_b1hw in [-1, 1] -> coords_b3hw in metres, world frame, stride 8."""

    def __init__(self, preset: Preset | str):
        super().__init__(get_preset(preset) if isinstance(preset, str) else preset)
        self.head = CoordinateHead(self.preset.feature_dim, self.preset.head_widths)

    def forward(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        relative_b3hw = self.head(self.encode(image_b1hw))
        # In fp32 even under autocast: bf16 would round a coordinate of a few metres to centimetres.
        return relative_b3hw.float() + self.scene_centre_xyz_m.float().reshape(1, 3, 1, 1)


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters of the network itself (weights and biases; the scene-centre buffer is not one)."""
    return sum(p.numel() for p in model.parameters())


def paper_parameter_count(model: AScoreNet) -> int:
    """The count the paper reports (6.3 M lite, 16.7 M big): this network plus SuperPoint's unused detector head,
    which the released weights carry. Only meaningful for the paper's presets."""
    return count_parameters(model) + SUPERPOINT_DETECTOR_HEAD_PARAMETERS


def preset_summary(preset: Preset) -> dict:
    return {**asdict(preset), "feature_dim": preset.feature_dim}
