"""The feature bank: the frozen encoder's descriptors of every mapping frame and augmentation draw, with targets.

Draw 0 of each frame is the frame as it is (the query distribution: issue 21 showed that a model that only ever
sees warped frames shrinks its maps on real queries); draws 1.. are HSCNet warps (`augment.augment_sample`), each
seeded by (seed, frame, draw) so a bank is reproducible. The encoder runs once per entry; training then reads only
the bank, which is why a frozen-encoder iteration costs a fraction of a from-scratch one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..augment import AugmentConfig, augment_sample
from ..errors import AscoreError
from ..export import image_tensor
from ..targets import FrameSample

# A frame with fewer cells with depth than this teaches the head nothing and is left out of the bank.
MIN_VALID_CELLS = 16


class BudgetError(AscoreError):
    """A time budget that cannot pay for one pass of the encoder over the mapping frames."""


@dataclass
class FeatureBank:
    """Entries are (frame, draw) pairs, frame-major: entry e is frame e // draws, draw e % draws."""

    features_enc: torch.Tensor  # float16 [E, cells, C], L2-normalised encoder descriptors (cell-major: a
    # cell's descriptor is contiguous, so drawing single cells is a gather of rows)
    coords_e3n: torch.Tensor  # float32 [E, 3, cells], metres, world frame
    valid_en: torch.Tensor  # bool [E, cells]
    grid_hw: tuple[int, int]  # cells per column and row (H/8, W/8)
    frame_names: list[str]
    draws: int
    seconds: float

    @property
    def entries(self) -> int:
        return int(self.features_enc.shape[0])

    def scene_centre_xyz_m(self) -> np.ndarray:
        """Mean of the valid coordinates of the unwarped draws (what the head regresses relative to)."""
        plain = torch.arange(0, self.entries, self.draws)
        coords_n3 = self.coords_e3n[plain].permute(0, 2, 1)[self.valid_en[plain]]
        return coords_n3.double().mean(dim=0).numpy()


def build_feature_bank(
    encoder: torch.nn.Module,
    samples: list[FrameSample],
    draws: int,
    augment: AugmentConfig,
    seed: int,
    budget_s: float | None = None,
    progress: Callable[[int, int], None] | None = None,
    device: torch.device | None = None,
) -> FeatureBank:
    """Encode every sample `draws` times (draw 0 unwarped), on `device` (the bank itself is kept in host memory
    until training moves it). With `budget_s`, the time of the first frames is extrapolated and a bank that would
    not fit the budget is refused early (BudgetError)."""
    if draws < 1:
        raise AscoreError(f"draws must be at least 1, not {draws}")
    started = time.perf_counter()
    grid_h, grid_w = samples[0].valid_hw.shape
    cells, capacity = grid_h * grid_w, len(samples) * draws
    # Filled in place, not stacked from a list: a list and its stack would hold the bank twice at the peak.
    features_enc = torch.empty((capacity, cells, encoder.dim), dtype=torch.float16)
    coords_e3n = torch.empty((capacity, 3, cells), dtype=torch.float32)
    valid_en = torch.empty((capacity, cells), dtype=torch.bool)
    entry, names = 0, []
    with torch.no_grad():
        for index, sample in enumerate(samples):
            if int(sample.valid_hw.sum()) < MIN_VALID_CELLS:
                continue
            for draw in range(draws):
                if draw == 0:
                    image_hw, coords_3hw, valid_hw = sample.image_hw, sample.coords_3hw, sample.valid_hw
                else:
                    rng = np.random.default_rng([seed, index, draw])
                    image_hw, coords_3hw, valid_hw, _ = augment_sample(
                        sample.image_hw, sample.depth_mm_hw, sample.k_in, sample.world_from_camera, rng, augment
                    )
                features_1chw = encoder(image_tensor(image_hw).to(device or "cpu"))
                features_enc[entry] = features_1chw[0].flatten(1).T.cpu()
                coords_e3n[entry] = torch.from_numpy(np.ascontiguousarray(coords_3hw)).flatten(1)
                valid_en[entry] = torch.from_numpy(np.ascontiguousarray(valid_hw)).flatten()
                entry += 1
            names.append(sample.name)
            elapsed = time.perf_counter() - started
            done = index + 1
            if budget_s is not None and done in (2, 10) and elapsed / done * len(samples) > budget_s:
                raise BudgetError(
                    f"encoding {len(samples)} frames x {draws} draws takes about "
                    f"{elapsed / done * len(samples) / 60:.1f} minutes, more than the budget of "
                    f"{budget_s / 60:.1f}; raise --minutes, or use fewer frames or draws"
                )
            if progress is not None:
                progress(done, len(samples))
    if not names:
        raise AscoreError(f"no mapping frame has {MIN_VALID_CELLS} or more cells with depth")
    return FeatureBank(
        features_enc[:entry],
        coords_e3n[:entry],
        valid_en[:entry],
        (int(grid_h), int(grid_w)),
        names,
        draws,
        time.perf_counter() - started,
    )
