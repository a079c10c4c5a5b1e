"""The frozen ALIKE encoder, read from a state dict, and its descriptors at A-SCoRe's cell centres.

ALIKE (Zhao et al., IEEE TMM 2022; BSD-3-Clause, see ../shared/pretrained/alike/LICENSE) is a four-block pyramid
(strides 1, 2, 8, 32), each level reduced by a 1x1 convolution to dim/4 channels, upsampled bilinearly
(align_corners=True) to full resolution, concatenated, and mapped by a 1x1 head to dim descriptor channels plus one
score channel. The layer layout is written here from the state dict's keys and the paper; sizes are read from the
weights, so every published size (t, s, n, l) loads.

A lookup scene needs the descriptor only at the cell centres (8j + 4, 8i + 4). Everything after the upsampling
is per pixel, so sampling each level at those pixels first and applying the head there gives exactly the
full-resolution map's values at the centres, without building the map: the full-resolution level is sliced, each
coarser one sampled by two small matrix products with its bilinear weights (`bilinear_rows`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import AscoreError

# ALIKE needs a height and width that are multiples of its coarsest stride; the input is zero-padded at the
# bottom and right to the next multiple, as ALIKE's own dense extraction does.
ALIKE_STRIDE = 32
STRIDE = 8


class EncoderError(AscoreError):
    """An encoder file that is missing or is not an ALIKE state dict."""


class _Conv3x3Bn(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x):
        return self.bn(self.conv(x))


class _Block(nn.Module):
    """Two 3x3 conv + BN + ReLU; with `residual`, a 1x1 projection of the input is added before the last ReLU."""

    def __init__(self, cin: int, cout: int, residual: bool):
        super().__init__()
        self.a = _Conv3x3Bn(cin, cout)
        self.b = _Conv3x3Bn(cout, cout)
        self.downsample = nn.Conv2d(cin, cout, 1) if residual else None

    def forward(self, x):
        out = self.b(F.relu(self.a(x)))
        if self.downsample is not None:
            out = out + self.downsample(x)
        return F.relu(out)


def bilinear_rows(full_size: int, level_size: int, centres_px: np.ndarray) -> np.ndarray:
    """[len(centres), level_size] weights that read a level of `level_size` samples, upsampled bilinearly with
    align_corners=True to `full_size`, at the integer full-resolution positions `centres_px`."""
    scale = (level_size - 1) / (full_size - 1) if full_size > 1 else 0.0
    position = centres_px.astype(np.float64) * scale
    lower = np.clip(np.floor(position).astype(np.int64), 0, max(level_size - 2, 0))
    frac = position - lower
    weights = np.zeros((len(centres_px), level_size), dtype=np.float64)
    rows = np.arange(len(centres_px))
    weights[rows, lower] += 1.0 - frac
    if level_size > 1:
        weights[rows, lower + 1] += frac
    return weights.astype(np.float32)


class AlikeCells(nn.Module):
    """Grayscale input in the contract's normalisation ([1, 1, H, W], x/255*2-1) -> L2-normalised ALIKE
    descriptors at the cell centres, [1, D, H/8, W/8]. ALIKE was trained on RGB in [0, 1]; the grey value is
    given to all three channels (the server feeds one channel)."""

    def __init__(self, state: dict, height: int, width: int, channels: int = 1):
        super().__init__()
        if channels not in (1, 3):
            raise EncoderError(f"input channels must be 1 (grey) or 3 (RGB), not {channels}")
        self.channels = channels
        try:
            c1 = state["block1.conv1.weight"].shape[0]
            c2 = state["block2.conv1.weight"].shape[0]
            c3 = state["block3.conv1.weight"].shape[0]
            c4 = state["block4.conv1.weight"].shape[0]
            dim = state["convhead2.weight"].shape[0] - 1
        except (KeyError, AttributeError, IndexError) as error:
            raise EncoderError(f"not an ALIKE state dict (missing {error})") from None
        self.dim = int(dim)
        self.height, self.width = height, width
        self.padded_hw = (-(-height // ALIKE_STRIDE) * ALIKE_STRIDE, -(-width // ALIKE_STRIDE) * ALIKE_STRIDE)
        self.block1 = _Block(3, c1, residual=False)
        self.block2 = _Block(c1, c2, residual=True)
        self.block3 = _Block(c2, c3, residual=True)
        self.block4 = _Block(c3, c4, residual=True)
        self.reduce = nn.ModuleList(nn.Conv2d(c, dim // 4, 1, bias=False) for c in (c1, c2, c3, c4))
        # ALIKE-l has a second head layer (1x1 + ReLU) before the last; the smaller sizes are "single head".
        self.head_hidden = nn.Conv2d(dim, dim, 1, bias=False) if "convhead1.weight" in state else None
        self.head = nn.Conv2d(dim, dim + 1, 1, bias=False)
        self._load(state)
        ph, pw = self.padded_hw
        centres_v = np.arange(height // STRIDE) * STRIDE + STRIDE // 2
        centres_u = np.arange(width // STRIDE) * STRIDE + STRIDE // 2
        # Level l has stride (1, 2, 8, 32)[l]; rows_l [h/8, ph/s], cols_l [pw/s, w/8].
        for level, s in enumerate((1, 2, 8, 32)):
            if level == 0:
                continue  # sliced, see forward
            rows = bilinear_rows(ph, ph // s, centres_v)
            cols = bilinear_rows(pw, pw // s, centres_u).T.copy()
            self.register_buffer(f"rows{level}", torch.from_numpy(rows), persistent=False)
            self.register_buffer(f"cols{level}", torch.from_numpy(cols), persistent=False)
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)

    def train(self, mode: bool = True) -> AlikeCells:
        """Always evaluation mode: the encoder is frozen, and its batch norms must use their running statistics
        even inside a module in training mode (torch.onnx.export puts the exported module's mode back after
        tracing, which would otherwise switch these batch norms to batch statistics)."""
        return super().train(False)

    def _load(self, state: dict) -> None:
        mapping = {}
        for i in (1, 2, 3, 4):
            for ours, theirs in (("a", "1"), ("b", "2")):
                mapping[f"block{i}.{ours}.conv.weight"] = f"block{i}.conv{theirs}.weight"
                for field in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
                    mapping[f"block{i}.{ours}.bn.{field}"] = f"block{i}.bn{theirs}.{field}"
            if i > 1:
                mapping[f"block{i}.downsample.weight"] = f"block{i}.downsample.weight"
                mapping[f"block{i}.downsample.bias"] = f"block{i}.downsample.bias"
            mapping[f"reduce.{i - 1}.weight"] = f"conv{i}.weight"
        mapping["head.weight"] = "convhead2.weight"
        if self.head_hidden is not None:
            mapping["head_hidden.weight"] = "convhead1.weight"
        expected = set(self.state_dict())
        if set(mapping) != expected:
            raise AssertionError(f"layer mapping out of date: {sorted(expected ^ set(mapping))}")
        missing = sorted(v for v in mapping.values() if v not in state)
        if missing:
            raise EncoderError(f"not an ALIKE state dict (missing {', '.join(missing[:4])})")
        unused = sorted(set(state) - set(mapping.values()))
        if unused:
            raise EncoderError(f"not an ALIKE state dict (unexpected {', '.join(unused[:4])})")
        ours = {k: state[v] for k, v in mapping.items()}
        try:
            self.load_state_dict(ours, strict=True)
        except RuntimeError as error:
            raise EncoderError(f"ALIKE weights do not fit the layout read from them ({error})") from None

    def _sample(self, level: int, x: torch.Tensor) -> torch.Tensor:
        return torch.matmul(torch.matmul(getattr(self, f"rows{level}"), x), getattr(self, f"cols{level}"))

    def forward(self, image_bchw: torch.Tensor) -> torch.Tensor:
        rgb = (image_bchw + 1.0) * 0.5
        if self.channels == 1:
            rgb = rgb.expand(-1, 3, -1, -1)
        ph, pw = self.padded_hw
        rgb = F.pad(rgb, (0, pw - self.width, 0, ph - self.height))
        x1 = self.block1(rgb)
        x2 = self.block2(F.max_pool2d(x1, 2))
        x3 = self.block3(F.max_pool2d(x2, 4))
        x4 = self.block4(F.max_pool2d(x3, 4))
        # Level 1 is at full resolution: its value at a cell centre is that pixel, and its 1x1 reduction is per
        # pixel, so it is sliced first and reduced at the centres only. The coarser levels are reduced at their
        # own resolution and then interpolated (ReLU does not commute with interpolation).
        s = STRIDE // 2
        x1_cells = x1[:, :, s : self.height : STRIDE, s : self.width : STRIDE]
        cells = torch.cat(
            [F.relu(self.reduce[0](x1_cells))]
            + [self._sample(i, F.relu(self.reduce[i](x))) for i, x in ((1, x2), (2, x3), (3, x4))],
            dim=1,
        )
        if self.head_hidden is not None:
            cells = F.relu(self.head_hidden(cells))
        descriptors = self.head(cells)[:, : self.dim]
        return F.normalize(descriptors, p=2.0, dim=1, eps=1e-12)


def load_alike(path: str | Path) -> dict:
    """The state dict of an ALIKE .pth file, checked to be one."""
    path = Path(path)
    if not path.is_file():
        raise EncoderError(f"{path}: encoder file does not exist")
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for a file that is not a state dict
        raise EncoderError(f"{path}: cannot read as a PyTorch state dict ({error})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise EncoderError(f"{path}: not a PyTorch state dict")
    return state
