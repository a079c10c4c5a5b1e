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

import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch

from ..augment import AugmentConfig
from ..contract import CONTRACT_FORMAT, INPUT_NAME, OUTPUT_NAME, mapping_cameras
from ..data import Dataset
from ..errors import DatasetError, ExportError
from ..export import check_parity, dense_io_contract, export_graph, image_tensor
from ..heldout import gate_on_held_out
from ..lookup.encoder import AlikeCells, load_alike
from ..lookup.export import encoder_record
from ..settings import RegressionSettings, holdout_split
from ..targets import prepare_frame
from ..train import _device
from .features import BudgetError, build_feature_bank
from .net import CellHead, FrozenEncoderNet, get_head_preset
from .train import HeadTrainConfig, train_head

PARITY_TOLERANCE_M = 1e-3
# At most this share of the budget goes to the feature bank; the rest trains (fewer draws on short budgets).
BANK_SHARE = 1 / 3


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
            report = gate_on_held_out(partial, held, contract, training["holdout"], settings.min_pct_10cm_5deg, out)
        os.replace(partial, out)
    finally:
        partial.unlink(missing_ok=True)
    return contract, report
