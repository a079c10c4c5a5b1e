"""The lookup map: per mapping frame, the encoder's descriptor and the scene coordinate of its cells with depth, and
a global descriptor per frame for retrieval.

Map entries come from the same per-cell targets as training (`targets.prepare_frame`: registered depth
back-projected at the cell centres, world frame, metres). Every frame holds the same number of entries, so that a
graph can gather whole frames: `cells_per_frame` of them, its cells with depth evenly thinned (600 of 1200 at
240x320 gave the same accuracy as all of them on RedKitchen at half the file and search time), padded when it has
fewer with cells without depth, which get a zero descriptor (cosine similarity 0, never the nearest neighbour of
anything the map also holds) and the frame's mean valid coordinate.

Descriptors are compressed by a PCA projection fitted on the map's valid cells (128 -> 64 dimensions for ALIKE-n
halves the file and the query's similarity product at the same accuracy on RedKitchen: training/README.md,
"Lookup scenes"), then L2-normalised again.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..data import Dataset
from ..errors import AscoreError
from ..export import image_tensor
from ..targets import prepare_frame
from .encoder import AlikeCells

# A frame with fewer valid cells than this contributes nothing a query could use (PnP needs a spread of them).
MIN_VALID_CELLS = 16


class MapError(AscoreError):
    """A map that cannot be built from the given frames or does not fit the limits."""


@dataclass
class LookupMap:
    """Map entries for `frames` frames of `cells` entries each (which grid cells they are does not matter to a
    query: it reads their descriptors and coordinates only)."""

    descriptors_fcd: np.ndarray  # float32, projected and L2-normalised; zero at invalid cells
    coords_fc3: np.ndarray  # float32, world metres
    valid_fc: np.ndarray  # bool
    global_fd: np.ndarray  # float32, L2-normalised mean of each frame's (projected) cell descriptors
    projection_ed: np.ndarray  # float32 [encoder dim, D]: encoder descriptor -> map descriptor, before normalising
    frame_names: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return self.descriptors_fcd.shape[0]

    @property
    def cells(self) -> int:
        return self.descriptors_fcd.shape[1]


def global_descriptor(descriptors_cd: torch.Tensor) -> torch.Tensor:
    """A frame's retrieval descriptor: the L2-normalised mean of all its cells' descriptors (the query side
    cannot know which cells have depth, so both sides pool every cell)."""
    return torch.nn.functional.normalize(descriptors_cd.mean(dim=0), dim=0, eps=1e-12)


def fit_projection(descriptors_nd: np.ndarray, dims: int, seed: int = 0, sample: int = 50_000) -> np.ndarray:
    """[E, dims] principal directions of (a fixed-seed sample of) the valid cells' descriptors."""
    if dims >= descriptors_nd.shape[1]:
        return np.eye(descriptors_nd.shape[1], dtype=np.float32)
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(descriptors_nd), size=min(sample, len(descriptors_nd)), replace=False)
    x = descriptors_nd[np.sort(rows)].astype(np.float64)
    _, _, vh = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)
    return np.ascontiguousarray(vh[:dims].T, dtype=np.float32)


def project(descriptors_ncd: torch.Tensor, projection_ed: torch.Tensor) -> torch.Tensor:
    """Encoder descriptors -> map descriptors: projected, L2-normalised (the graph does the same)."""
    return torch.nn.functional.normalize(torch.matmul(descriptors_ncd, projection_ed), dim=-1, eps=1e-12)


def encode_frame(encoder: AlikeCells, image_hw: np.ndarray) -> torch.Tensor:
    """[cells, D] descriptors of a uint8 image at the encoder's input size."""
    with torch.no_grad():
        return encoder(image_tensor(image_hw))[0].flatten(1).transpose(0, 1)


def keep_cells(valid_c: np.ndarray, cells: int) -> np.ndarray:
    """Indices of the `cells` map entries of a frame: its valid cells, evenly thinned when there are more (in
    row-major order, so the kept ones stay spread over the image), then invalid ones as padding."""
    valid_idx, invalid_idx = np.flatnonzero(valid_c), np.flatnonzero(~valid_c)
    if len(valid_idx) >= cells:
        return valid_idx[np.linspace(0, len(valid_idx) - 1, cells).round().astype(np.int64)]
    return np.concatenate([valid_idx, invalid_idx[: cells - len(valid_idx)]])


def build_map(encoder: AlikeCells, dataset: Dataset, dims: int, cells_per_frame: int, progress=None) -> LookupMap:
    """Encode every frame of `dataset` and pair its cells with their targets; descriptors projected to `dims`;
    each frame keeps `cells_per_frame` entries (`keep_cells`; all of them when it has no more). Frames with fewer than
    MIN_VALID_CELLS cells of valid depth are skipped (and listed); none valid at all is an error."""
    height, width = encoder.height, encoder.width
    descriptors, coords, valid, names, skipped = [], [], [], [], []
    frames = dataset.frames
    iterator = progress(frames) if progress else frames
    for frame in iterator:
        sample = prepare_frame(frame, height, width)
        valid_c = sample.valid_hw.reshape(-1)
        if int(valid_c.sum()) < MIN_VALID_CELLS:
            skipped.append(frame.name)
            continue
        d_cd = encode_frame(encoder, sample.image_hw)
        coords_c3 = sample.coords_3hw.reshape(3, -1).T.copy()
        coords_c3[~valid_c] = coords_c3[valid_c].mean(axis=0)
        descriptors.append(d_cd.numpy())
        coords.append(coords_c3)
        valid.append(valid_c)
        names.append(frame.name)
    if not names:
        raise MapError(
            f"{dataset.root}: none of the {len(frames)} frames has {MIN_VALID_CELLS} or more cells with valid depth; "
            "a lookup map needs depth for its frames"
        )
    raw_fce = np.stack(descriptors)
    valid_fc = np.stack(valid)
    projection_ed = fit_projection(raw_fce[valid_fc], dims)
    projected_fcd = project(torch.from_numpy(raw_fce), torch.from_numpy(projection_ed))
    global_fd = torch.stack([global_descriptor(d_cd) for d_cd in projected_fcd]).numpy()
    projected_fcd = projected_fcd.numpy()
    projected_fcd[~valid_fc] = 0.0
    coords_fc3 = np.stack(coords)
    if cells_per_frame < valid_fc.shape[1]:
        kept_fc = np.stack([keep_cells(v, cells_per_frame) for v in valid_fc])
        rows = np.arange(len(kept_fc))[:, None]
        projected_fcd, coords_fc3, valid_fc = (
            projected_fcd[rows, kept_fc],
            coords_fc3[rows, kept_fc],
            valid_fc[rows, kept_fc],
        )
    return LookupMap(
        projected_fcd.astype(np.float32),
        coords_fc3.astype(np.float32),
        valid_fc,
        global_fd.astype(np.float32),
        projection_ed,
        names,
        skipped,
    )
