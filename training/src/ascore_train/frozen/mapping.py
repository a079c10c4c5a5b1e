"""`ascore-train map` (regression on a frozen encoder): frames with poses and depth -> one checked scene file.

Steps, all inside one wall-clock budget (`minutes`) except the export and the evaluation after it (or, with
`iterations`, a fixed step count and no budget: the same scene on any machine):
1. split the capture into mapping and held-out frames (`holdout_split`);
2. targets of the mapping frames (`targets.prepare_frame`) and the feature bank (`features.build_feature_bank`),
   refused early when the budget cannot pay for it;
3. the head trained for the rest of the budget (`train.train_head`), refused early when that is less than one
   pass over the bank;
4. export of encoder + head with the contract, ONNX Runtime parity, evaluation of the held-out frames (the same
   `evaluate` as `ascore-train evaluate`), and the file renamed into place only when the held-out accuracy
   passes `min_pct_10cm_5deg`. Any failure leaves nothing at `out`.

Contract fields beyond the dense ones (export.py documents those): `method: "regression"`, `architecture.encoder`
(lookup.export.encoder_record: name, file, sha256, licence and its text), `architecture.head` (the trained part),
`training` (data, budget, iterations, times, hardware, settings) and `accuracy` (the held-out summary with the
hold-out it was measured on, or the development run's when the scene was mapped on every frame: `accuracy.source`).
"""

from __future__ import annotations

import bisect
import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from ..augment import AugmentConfig
from ..contract import CONTRACT_FORMAT, INPUT_NAME, OUTPUT_NAME, mapping_cameras, write_contract
from ..data import Dataset, select_frames
from ..errors import AscoreError, DatasetError, ExportError
from ..evaluate import evaluate
from ..export import check_parity, dense_io_contract, export_graph, image_tensor
from ..lookup.encoder import AlikeCells, load_alike
from ..lookup.export import encoder_record
from ..targets import prepare_frame
from ..train import _device
from .features import BudgetError, build_feature_bank
from .net import CellHead, FrozenEncoderNet, get_head_preset
from .train import HeadTrainConfig, train_head

PARITY_TOLERANCE_M = 1e-3
# At most this share of the budget goes to the feature bank; the rest trains (fewer draws on short budgets).
BANK_SHARE = 1 / 3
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


def build_contract(
    net: FrozenEncoderNet, settings: RegressionSettings, encoder: dict, training: dict, accuracy: dict | None
) -> dict:
    head = net.head
    contract = {
        "format": CONTRACT_FORMAT,
        "mode": "dense",
        "method": "regression",
        **dense_io_contract(settings.height, settings.width),
        "scene_offset": [float(x) for x in head.scene_centre_xyz_m.tolist()],
        "scene_offset_applied": "in_graph",
        "architecture": {
            "name": "A-SCoRe dense on a frozen encoder",
            "encoder": encoder,
            "head": head.summary(),
            "parameters": int(sum(p.numel() for p in net.parameters())),
        },
        "training": training,
        "accuracy": accuracy,
    }
    return json.loads(json.dumps(contract))


def bank_draws(
    settings: RegressionSettings, encoder_dim: int, frames: int, entry_s: float | None, left_s: float | None
) -> int:
    """`settings.draws`, or fewer so that the bank fits `max_bank_mb` and, at `entry_s` seconds per encoded entry,
    BANK_SHARE of the `left_s` seconds of budget (no time cap when `left_s` is None: a step count, no budget); at
    least 1 (the frames themselves)."""
    cells = (settings.height // 8) * (settings.width // 8)
    entry_bytes = cells * (encoder_dim * 2 + 3 * 4 + 1)
    frames = max(frames, 1)
    by_memory = int(settings.max_bank_mb * 1e6 // (entry_bytes * frames))
    by_time = settings.draws if left_s is None else int(BANK_SHARE * left_s // (entry_s * frames))
    return max(1, min(settings.draws, by_memory, by_time))


def entry_seconds(encoder: torch.nn.Module, sample, seed: int, device: torch.device) -> float:
    """Time per bank entry, from a bank of one frame and two draws (one plain, one warped)."""
    return build_feature_bank(encoder, [sample], 2, AugmentConfig(), seed, device=device).seconds / 2


def map_regression_scene(
    dataset: Dataset,
    encoder_path: str | Path,
    out: str | Path,
    settings: RegressionSettings,
    accuracy: dict | None = None,
    frames_progress: Callable[[int, int], None] | None = None,
    train_progress: Callable[[float, float, int, float, float], None] | None = None,
) -> tuple[dict, dict | None]:
    """Maps, checks and writes the scene; returns (contract, held-out evaluation report or None). `accuracy` is
    recorded when there are no held-out frames (the development run's, with its source). Raises AscoreError
    subclasses before anything is written."""
    started = time.perf_counter()
    encoder_path, out = Path(encoder_path), Path(out)
    if settings.height % 8 or settings.width % 8 or settings.height <= 0 or settings.width <= 0:
        raise ExportError(f"input size {settings.width}x{settings.height} must be positive multiples of 8")
    fixed = settings.iterations is not None
    if fixed and not settings.iterations > 0:
        raise BudgetError(f"--iterations must be positive, not {settings.iterations}")
    if not fixed and not settings.minutes > 0:
        raise BudgetError(f"--minutes must be positive, not {settings.minutes}")
    get_head_preset(settings.head)
    encoder = AlikeCells(load_alike(encoder_path), settings.height, settings.width)
    record = encoder_record(encoder_path)
    device = _device(settings.device)
    encoder.to(device)
    mapping, held = holdout_split(dataset, settings.holdout, settings.holdout_gap)
    if any(f.depth_path is None for f in mapping.frames):
        raise DatasetError(f"{dataset.root}: regression mapping needs depth for every mapping frame")
    budget_s = None if fixed else settings.minutes * 60.0
    samples = []
    for done, frame in enumerate(mapping.frames, start=1):
        samples.append(prepare_frame(frame, settings.height, settings.width))
        elapsed = time.perf_counter() - started
        if budget_s is not None and done in (2, 10) and elapsed / done * len(mapping.frames) > budget_s:
            raise BudgetError(
                f"preparing {len(mapping.frames)} frames takes about {elapsed / done * len(mapping.frames) / 60:.1f}"
                f" minutes, more than the budget of {settings.minutes:g}; raise --minutes or map fewer frames"
            )

    def left_s() -> float | None:
        return None if budget_s is None else budget_s - (time.perf_counter() - started)

    entry_s = None if fixed else entry_seconds(encoder, samples[0], settings.seed, device)
    draws = bank_draws(settings, encoder.dim, len(samples), entry_s, left_s())
    bank = build_feature_bank(
        encoder, samples, draws, AugmentConfig(), settings.seed, left_s(), frames_progress, device
    )
    torch.manual_seed(settings.seed)
    head = CellHead(encoder.dim, get_head_preset(settings.head))
    head.scene_centre_xyz_m.copy_(torch.from_numpy(bank.scene_centre_xyz_m()).float())
    config = HeadTrainConfig(
        seconds=left_s(),
        iterations=settings.iterations,
        batch_size=settings.batch_size,
        lr=settings.lr,
        seed=settings.seed,
        device=settings.device,
    )
    result = train_head(head, bank, config, train_progress)
    net = FrozenEncoderNet(encoder.cpu(), head).eval()
    training = {
        "dataset": dataset.summary(),
        "frames": len(bank.frame_names),
        "draws": bank.draws,
        "resolution": [settings.height, settings.width],
        "holdout": {"spec": settings.holdout, "gap": settings.holdout_gap, "frames": len(held.frames) if held else 0},
        "budget_minutes": None if fixed else settings.minutes,
        "bank_seconds": round(bank.seconds, 1),
        "train_seconds": round(result.seconds, 1),
        "train_cpu_seconds": round(result.cpu_seconds, 1),
        "mapping_seconds": round(time.perf_counter() - started, 1),
        "iterations": result.iterations,
        "last_loss_m": result.last_loss_m,
        "median_cell_error_cm": result.median_cell_error_cm,
        "hardware": {
            "device": result.device,
            "threads": torch.get_num_threads(),
            "platform": platform.platform(),
            "torch": torch.__version__,
        },
        "config": {
            k: v
            for k, v in asdict(settings).items()
            if k not in ("height", "width", "device") and not (fixed and k == "minutes")
        },
    }
    contract = build_contract(net, settings, record, training, accuracy if held is None else None)
    contract["mapping_cameras"] = mapping_cameras([s.world_from_camera for s in samples])
    image_b1hw = image_tensor(samples[0].image_hw)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(f".{out.name}.partial-{os.getpid()}")
    report = None
    try:
        export_graph(net, net, (image_b1hw,), [INPUT_NAME], [OUTPUT_NAME], partial, contract)
        check_parity(net, partial, image_b1hw, tolerance=PARITY_TOLERANCE_M)
        if held is not None:
            report = evaluate(partial, held, progress=False)
            summary = report["summary"]
            contract["accuracy"] = {
                **summary,
                "source": "held-out frames of this run",
                "holdout": training["holdout"],
            }
            write_contract(partial, contract)
            reached = summary.get("pct_10cm_5deg") or 0.0
            if reached < settings.min_pct_10cm_5deg:
                raise AscoreError(
                    f"{out}: not written: {reached:.1f} % of the {summary['frames']} held-out frames are within "
                    f"10 cm / 5 deg (median {summary.get('median_translation_cm')} cm), under the minimum of "
                    f"{settings.min_pct_10cm_5deg:g} % (--min-accuracy); map longer or from more frames"
                )
        os.replace(partial, out)
    finally:
        partial.unlink(missing_ok=True)
    return contract, report
