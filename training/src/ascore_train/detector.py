"""The sparse mode's keypoint detector: a Harris corner response with non-maximum suppression, in torch ops that
export to ONNX opset 17, so the server gets it inside the sparse model file.

Input: the network's normalised grayscale image x/255*2-1, shape [B, 1, H, W].
- Gradients: Sobel 3x3 (unnormalised kernel [[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]] and its transpose, zero padding).
- Structure tensor Ixx, Iyy, Ixy smoothed by a 5x5 Gaussian, sigma 1, weights summing to 1, zero padding.
- R = det(M) - 0.04 * trace(M)^2.
- A pixel is kept iff R == maxpool(R, 2r+1, stride 1, padding r) (r = nms_radius_px), R > threshold and the pixel
  is at least border_px from every image edge (border_px <= x <= W-1-border_px, same for y).
  Output `scores_b1hw = R * keep` (0 elsewhere).

Keypoint selection (identical in Python and Rust): every pixel with score > 0, by score descending, ties by
row-major index (y*W + x) ascending, the first max_keypoints; `select_keypoints` returns them as float32 [x, y].

Default threshold 1e-4, in the units of R for the unnormalised Sobel on the [-1, 1] input (the corner of a square
of about 6 grey levels contrast on a flat background peaks there; 4 levels give 2e-5, 8 give 3.4e-4). Measured on
20 RedKitchen frames (0, 25, 50, 75, 200, 225, ..., 875 of shared/data/7scenes-redkitchen) read with
`read_gray_image(path, size_wh=(160, 120))`, normalised x/255*2-1, NMS radius 3, border 4: keypoints per frame
min 99, median 130, mean 127, max 144 (threshold 1e-3: 85 / 110 / 106 / 119; threshold 0: 136 / 157 / 156 / 172).
NMS radius 3 at 120x160 caps the count near 160 whatever the threshold (at most one maximum per 7x7 window in
practice); radius 2 gives median 190 and radius 1 median 289 at threshold 1e-4. So the default max_keypoints 512 is
never reached at 120x160 with radius 3.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

HARRIS_K = 0.04
DEFAULT_THRESHOLD = 1e-4


@dataclass(frozen=True)
class DetectorConfig:
    threshold: float = DEFAULT_THRESHOLD
    nms_radius_px: int = 3
    max_keypoints: int = 512
    border_px: int = 4

    def __post_init__(self):
        if not (self.threshold >= 0.0 and np.isfinite(self.threshold)):
            raise ValueError(f"detector threshold must be a finite number >= 0, got {self.threshold}")
        if self.nms_radius_px < 0 or self.border_px < 0 or self.max_keypoints < 1:
            raise ValueError(
                f"detector needs nms_radius_px >= 0, border_px >= 0, max_keypoints >= 1, got {self.to_dict()}"
            )

    def to_dict(self) -> dict:
        return {**asdict(self), "kind": "harris", "harris_k": HARRIS_K}

    @classmethod
    def from_dict(cls, values: dict) -> DetectorConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in values.items() if k in names})


def _gaussian_5x5(sigma: float = 1.0) -> torch.Tensor:
    offsets = torch.arange(5, dtype=torch.float64) - 2.0
    g = torch.exp(-(offsets**2) / (2.0 * sigma**2))
    kernel = torch.outer(g, g)
    return (kernel / kernel.sum()).float()


class HarrisDetector(nn.Module):
    """forward(image_b1hw) -> scores_b1hw: Harris response at kept corners, 0 elsewhere (see the module text)."""

    def __init__(self, config: DetectorConfig | None = None):
        super().__init__()
        self.config = config or DetectorConfig()
        sobel_x = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])
        self.register_buffer("sobel", torch.stack([sobel_x, sobel_x.T])[:, None], persistent=False)  # [2,1,3,3]
        self.register_buffer("gauss", _gaussian_5x5().expand(3, 1, 5, 5).contiguous(), persistent=False)
        b = self.config.border_px
        self.register_buffer("box", torch.ones(1, 1, 2 * b + 1, 2 * b + 1), persistent=False)

    def response(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        """The Harris response R for every pixel, [B, 1, H, W]."""
        grad = F.conv2d(image_b1hw, self.sobel, padding=1)
        gx, gy = grad[:, 0:1], grad[:, 1:2]
        products = torch.cat([gx * gx, gy * gy, gx * gy], dim=1)
        m = F.conv2d(products, self.gauss, padding=2, groups=3)
        ixx, iyy, ixy = m[:, 0:1], m[:, 1:2], m[:, 2:3]
        trace = ixx + iyy
        return ixx * iyy - ixy * ixy - HARRIS_K * trace * trace

    def forward(self, image_b1hw: torch.Tensor) -> torch.Tensor:
        r = self.response(image_b1hw)
        radius = self.config.nms_radius_px
        is_max = torch.eq(r, F.max_pool2d(r, kernel_size=2 * radius + 1, stride=1, padding=radius))
        strong = torch.gt(r, self.config.threshold)
        b = self.config.border_px
        # Inside iff the (2b+1)^2 box around the pixel lies in the image: box sum of ones == (2b+1)^2.
        coverage = F.conv2d(torch.ones_like(image_b1hw), self.box, padding=b)
        inside = torch.gt(coverage, (2 * b + 1) ** 2 - 0.5)
        keep = torch.logical_and(torch.logical_and(is_max, strong), inside)
        return r * keep.to(r.dtype)


def normalise_image(image_hw: np.ndarray) -> torch.Tensor:
    """uint8 grayscale H x W -> the network input [1, 1, H, W] float32, x/255*2-1."""
    return torch.from_numpy(np.asarray(image_hw, dtype=np.float32) / 255.0 * 2.0 - 1.0)[None, None]


def select_keypoints(scores_hw, max_keypoints: int | None = None) -> np.ndarray:
    """Pixels with score > 0 by score descending, ties by row-major index ascending, the first max_keypoints
    (all when None): float32 (N, 2) [x, y]. Accepts a numpy array or tensor of shape H x W (or 1 x 1 x H x W)."""
    if isinstance(scores_hw, torch.Tensor):
        scores_hw = scores_hw.detach().cpu().numpy()
    scores_hw = np.asarray(scores_hw)
    while scores_hw.ndim > 2 and scores_hw.shape[0] == 1:
        scores_hw = scores_hw[0]
    if scores_hw.ndim != 2:
        raise ValueError(f"select_keypoints needs an H x W score map, got shape {scores_hw.shape}")
    width = scores_hw.shape[1]
    flat = scores_hw.reshape(-1)
    index = np.flatnonzero(flat > 0)
    order = np.lexsort((index, -flat[index].astype(np.float64)))  # last key is primary: score desc, then index
    index = index[order]
    if max_keypoints is not None:
        index = index[:max_keypoints]
    return np.stack([index % width, index // width], axis=1).astype(np.float32)


def detect_keypoints(
    image_hw: np.ndarray, config: DetectorConfig | None = None, detector: HarrisDetector | None = None
) -> np.ndarray:
    """Keypoints [x, y] (float32, N x 2) of one uint8 grayscale image, as the exported model would give them."""
    detector = detector or HarrisDetector(config)
    with torch.no_grad():
        scores = detector(normalise_image(image_hw))[0, 0]
    return select_keypoints(scores, detector.config.max_keypoints)
