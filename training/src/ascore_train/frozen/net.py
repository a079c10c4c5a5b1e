"""The trained part of a frozen-encoder scene and the whole exported network.

`CellHead`: encoder descriptors per cell [B, C, H/8, W/8] -> a 1x1 projection to D channels, A-SCoRe's
self-attention layers over the cells (`model.AttentionalLayer`, the released code's update), the per-cell
coordinate MLP (`model.CoordinateHead`) and the scene centre, giving coords_b3hw in metres, world frame.
`FrozenEncoderNet`: image_b1hw (the contract's input) -> encoder -> CellHead; this is what is exported.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from ..model import AttentionalLayer, CoordinateHead, set_attention_impl


@dataclass(frozen=True)
class HeadPreset:
    """Sizes of the trained head: projection to `dim`, `attention_layers` layers of `heads` heads, then the MLP
    dim -> head_widths... -> 3."""

    name: str
    dim: int
    attention_layers: int
    heads: int
    head_widths: tuple[int, ...]


HEAD_PRESETS: dict[str, HeadPreset] = {
    # cpu-small's attention and head sizes (model.PRESETS) on the encoder's features.
    "attention": HeadPreset("attention", 128, 3, 4, (256, 256)),
    # No attention: ACE's per-cell MLP, wider (ACE uses 512 channels).
    "mlp": HeadPreset("mlp", 512, 0, 4, (512, 512, 512)),
}


def get_head_preset(name: str) -> HeadPreset:
    try:
        return HEAD_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown head {name!r}; choose one of {', '.join(HEAD_PRESETS)}") from None


class CellHead(nn.Module):
    def __init__(self, in_dim: int, preset: HeadPreset):
        super().__init__()
        self.preset = preset
        self.in_dim = in_dim
        self.project = nn.Conv1d(in_dim, preset.dim, 1)
        self.layers = nn.ModuleList(AttentionalLayer(preset.dim, preset.heads) for _ in range(preset.attention_layers))
        self.head = CoordinateHead(preset.dim, preset.head_widths)
        # Mean of the training coordinates, metres, world frame; the head predicts coordinates relative to it.
        self.register_buffer("scene_centre_xyz_m", torch.zeros(3))

    def set_attention_impl(self, impl: str) -> None:
        set_attention_impl(self, impl)

    def forward_cells(self, features_bcn: torch.Tensor) -> torch.Tensor:
        """[B, C, N] descriptors -> [B, 3, N] world coordinates."""
        x_bdn = self.project(features_bcn)
        for layer in self.layers:
            x_bdn = layer(x_bdn)
        relative_b3n = self.head(x_bdn.unsqueeze(-1)).squeeze(-1)
        # In fp32 even under autocast: bf16 would round a coordinate of a few metres to centimetres.
        return relative_b3n.float() + self.scene_centre_xyz_m.float().reshape(1, 3, 1)

    def forward(self, features_bchw: torch.Tensor) -> torch.Tensor:
        b, c, h, w = features_bchw.shape
        return self.forward_cells(features_bchw.reshape(b, c, h * w)).reshape(b, 3, h, w)

    def summary(self) -> dict:
        return {**asdict(self.preset), "in_dim": self.in_dim, "parameters": sum(p.numel() for p in self.parameters())}


class FrozenEncoderNet(nn.Module):
    """image_b1hw in [-1, 1] -> coords_b3hw, metres, world frame, stride 8: the frozen encoder, then the head."""

    def __init__(self, encoder: nn.Module, head: CellHead):
        super().__init__()
        self.encoder = encoder
        self.head = head

    def forward(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(image_b1hw))
