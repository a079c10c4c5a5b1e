"""What `ascore-train map` builds (its settings and the split into mapping and held-out frames), without torch: the
parser and `ascore-train check` read these, and a check must start in a fraction of a second (the server runs it
on every capture upload, issue 17)."""

from __future__ import annotations

import bisect
from dataclasses import dataclass, replace

from .data import Dataset, select_frames
from .errors import DatasetError

# Fewer mapping or held-out frames than these make neither a scene nor a measurement.
MIN_MAPPING_FRAMES = 10
MIN_HELDOUT_FRAMES = 5


@dataclass
class RegressionSettings:
    """What `map --method regression` builds; defaults chosen on RedKitchen (training/README.md, issue 12)."""

    height: int = 240
    width: int = 320
    head: str = "mlp"
    minutes: float = 15.0
    # A fixed number of training steps instead of `minutes` (then not used): the scene is the same on every
    # machine (one torch thread), which tests and comparisons need; the bank then has `draws` per frame.
    iterations: int | None = None
    # Bank entries per frame: the frame itself and draws - 1 warps; fewer when the bank would take more than
    # BANK_SHARE of the budget or more than max_bank_mb.
    draws: int = 24
    max_bank_mb: float = 2000.0  # memory of the feature bank (float16 descriptors, float32 targets)
    batch_size: int = 4
    lr: float = 1e-3
    seed: int = 0
    holdout: str = "auto"  # "auto", "none" or a frame spec (data.select_frames)
    holdout_gap: int = 20  # mapping frames this close (in capture order) to a held-out frame are left out
    min_pct_10cm_5deg: float = 50.0  # the file is written only when this share of held-out frames is within
    device: str = "auto"


def holdout_split(dataset: Dataset, spec: str, gap: int) -> tuple[Dataset, Dataset | None]:
    """(mapping frames, held-out frames or None). "auto": the capture in five equal runs, the last fifth of each
    held out; "none": every frame maps. Mapping frames within `gap` frames of a held-out frame are dropped, so
    that the held-out frames are whole blocks away from what the scene learnt; the distance is in frame numbers
    where every frame has one (a --frames selection with holes stays in capture time), else in positions."""
    frames = dataset.frames
    numbered = all(f.index is not None for f in frames)
    key = {f.name: (f.index if numbered else i) for i, f in enumerate(frames)}
    if spec == "none":
        return dataset, None
    if spec == "auto":
        run = len(frames) / 5
        held_positions = {i for i in range(len(frames)) if i % run >= 0.8 * run}
    else:
        chosen = {f.name for f in select_frames(dataset, spec).frames}
        held_positions = {i for i, f in enumerate(frames) if f.name in chosen}
    held_keys = sorted(key[frames[i].name] for i in held_positions)
    mapping = [
        f for f in frames if not held_keys or min(abs(key[f.name] - h) for h in _nearest(held_keys, key[f.name])) > gap
    ]
    held = [f for i, f in enumerate(frames) if i in held_positions]
    if len(mapping) < MIN_MAPPING_FRAMES or len(held) < MIN_HELDOUT_FRAMES:
        raise DatasetError(
            f"{dataset.root}: {len(frames)} frames leave {len(mapping)} to map and {len(held)} to hold out with "
            f"--holdout {spec} and a gap of {gap}; a scene needs {MIN_MAPPING_FRAMES} and a measurement "
            f"{MIN_HELDOUT_FRAMES} (use more frames, a smaller --holdout-gap, or --holdout none)"
        )
    return replace(dataset, frames=mapping), replace(dataset, frames=held)


def _nearest(sorted_keys: list[int], value: int) -> list[int]:
    """The keys either side of `value` in `sorted_keys` (the only candidates for the nearest one)."""
    at = bisect.bisect_left(sorted_keys, value)
    return sorted_keys[max(at - 1, 0) : at + 1]


@dataclass
class LookupSettings:
    """What `map --method lookup` builds; defaults chosen from the RedKitchen measurements (training/README.md)."""

    height: int = 240
    width: int = 320
    retrieve_frames: int = 8  # mapping frames searched per query (global-descriptor TopK)
    descriptor_dim: int = 64  # PCA dimensions of the map descriptors
    cells_per_frame: int = 600  # map entries kept per frame, valid cells first (halves the file and the search)
    temperature: float = 0.02  # softmax temperature on cosine similarity
    max_file_mb: float = 100.0
    # Held-out frames, as `map --method regression` (RegressionSettings): "none" (today's default for lookup: every
    # given frame maps), "auto" or a frame spec; with held-out frames the file is written only when
    # min_pct_10cm_5deg of them are within 10 cm / 5 deg.
    holdout: str = "none"
    holdout_gap: int = 20
    min_pct_10cm_5deg: float = 50.0
