"""Training: loss, learning-rate schedule, batches from the target cache, the loop, checkpoints and resume.

As in the released A-SCoRe code (shared/docs/reference-facts.md): loss = mean over valid cells of the L2 norm (not
squared) of predicted minus true coordinate; Adam lr 1e-4, eps 1e-8, betas (0.9, 0.999); batches of random frames
of one scene; the halving schedule `lr_at`; HSCNet augmentation (`augment`).

Determinism: batch composition and each sample's augmentation are drawn from generators seeded by
(seed, iteration), not by a running stream, so a resumed run sees exactly the batches an uninterrupted one would,
whatever the number of loader workers.

The scene centre (mean of all valid training coordinates) is stored in the model's `scene_centre_xyz_m` buffer,
so the network regresses coordinates relative to it and still outputs world coordinates.
"""

from __future__ import annotations

import json
import math
import platform
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler
from tqdm import tqdm

from .augment import AugmentConfig, augment_sample
from .errors import CheckpointError
from .model import AScoreNet, count_parameters, get_preset
from .targets import FrameSample, load_cache

CHECKPOINT_VERSION = 1


def lr_at(
    iteration: int, total_iterations: int, lr0: float = 1e-4, decay_span: float = 2e5, decay_step: float = 5e4
) -> float:
    """The released code's schedule: lr0 * 0.5^k, k = floor((c + span - N) / step) + 1 once c >= N - span, else 0.
    With N = 300k: 1e-4 until 100k, then halved at 100k, 150k, 200k and 250k."""
    c, n = iteration, total_iterations
    if c < n - decay_span:
        return lr0
    k = math.floor((c + decay_span - n) / decay_step) + 1
    return lr0 * 0.5**k


def scaled_lr_at(iteration: int, total_iterations: int, lr0: float = 1e-4) -> float:
    """The same schedule stretched to any N (span 2/3 N, step 1/6 N); equal to `lr_at` at N = 300k."""
    return lr_at(iteration, total_iterations, lr0, decay_span=total_iterations * 2 / 3, decay_step=total_iterations / 6)


def coordinate_loss(
    pred_b3hw: torch.Tensor, target_b3hw: torch.Tensor, valid_bhw: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean L2 error over valid cells, the per-valid-cell errors in metres), in fp32."""
    error_bhw = torch.linalg.vector_norm(pred_b3hw.float() - target_b3hw.float(), dim=1)
    errors = error_bhw[valid_bhw]
    if errors.numel() == 0:
        return pred_b3hw.sum() * 0.0, errors
    return errors.mean(), errors


def scene_centre_xyz_m(samples: list[FrameSample]) -> np.ndarray:
    """Mean of all valid cell targets of the training frames, metres, world frame."""
    total = np.zeros(3)
    count = 0
    for sample in samples:
        total += sample.coords_3hw[:, sample.valid_hw].sum(axis=1, dtype=np.float64)
        count += int(sample.valid_hw.sum())
    if count == 0:
        raise CheckpointError("no valid ground-truth cell in the training frames (no depth?)")
    return total / count


class TrainingSamples(torch.utils.data.Dataset):
    """Cached frames -> (image_1hw in [-1, 1], coords_3hw, valid_hw); keys are (frame index, augmentation seed)."""

    def __init__(self, samples: list[FrameSample], augment: AugmentConfig | None):
        self.samples = samples
        self.augment = augment

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, key: tuple[int, int]):
        index, seed = key
        sample = self.samples[index]
        if self.augment is None:
            image_hw = sample.image_hw.astype(np.float32)
            coords_3hw, valid_hw = sample.coords_3hw, sample.valid_hw
        else:
            rng = np.random.default_rng(seed)
            image_hw, coords_3hw, valid_hw, _ = augment_sample(
                sample.image_hw, sample.depth_mm_hw, sample.k_in, sample.world_from_camera, rng, self.augment
            )
        image_1hw = torch.from_numpy(image_hw / 255.0 * 2.0 - 1.0).float()[None]
        return image_1hw, torch.from_numpy(np.ascontiguousarray(coords_3hw)), torch.from_numpy(valid_hw)


class BatchKeys(Sampler):
    """Batches for iterations [start, end): frame indices and augmentation seeds drawn from (seed, iteration)."""

    def __init__(self, frames: int, batch_size: int, seed: int, start: int, end: int):
        self.frames, self.batch_size, self.seed, self.start, self.end = frames, batch_size, seed, start, end

    def __len__(self) -> int:
        return max(self.end - self.start, 0)

    def __iter__(self):
        for iteration in range(self.start, self.end):
            rng = np.random.default_rng([self.seed, iteration])
            indices = rng.choice(self.frames, size=self.batch_size, replace=self.frames < self.batch_size)
            seeds = rng.integers(0, 2**62, size=self.batch_size)
            yield [(int(i), int(s)) for i, s in zip(indices, seeds, strict=True)]


@dataclass
class TrainConfig:
    cache: str  # <cache>/<H>x<W> folder written by prepare
    out_dir: str
    preset: str = "cpu-small"
    iterations: int = 1000
    batch_size: int = 4
    lr: float = 1e-4
    schedule: str = "scaled"  # "scaled" (the paper's shape over N) or "paper" (absolute iteration counts)
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    precision: str = "auto"  # auto (bf16 autocast on CPU, bf16/fp16 on CUDA) | fp32
    augment: bool = True
    workers: int = 1
    checkpoint_every: int = 200
    resume: bool = False
    stop_at: int | None = None  # end this run early at this iteration (time-boxed runs); resume continues it
    threads: int | None = None
    progress: bool = True
    extra: dict = field(default_factory=dict)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise CheckpointError("--device cuda but no CUDA device is available")
    return torch.device(name)


def _autocast(device: torch.device, precision: str):
    """(autocast dtype or None, whether a GradScaler is needed)."""
    if precision == "fp32":
        return None, False
    if precision != "auto":
        raise CheckpointError(f"unknown precision {precision!r}; use auto or fp32")
    if device.type == "cuda":
        return (torch.bfloat16, False) if torch.cuda.is_bf16_supported() else (torch.float16, True)
    return torch.bfloat16, False  # CPU: bf16 autocast, ~2x faster where AMX is present (stack-notes)


def checkpoint_path(out_dir: str | Path) -> Path:
    return Path(out_dir) / "checkpoint.pt"


def save_checkpoint(path: Path, payload: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # torch raises many types for a damaged file
        raise CheckpointError(f"{path}: cannot read checkpoint ({error})") from None
    if not isinstance(payload, dict) or payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: not an ascore-train checkpoint of version {CHECKPOINT_VERSION}")
    return payload


def model_from_checkpoint(payload: dict) -> AScoreNet:
    model = AScoreNet(payload["preset"])
    model.load_state_dict(payload["model"])
    return model


def prepare_optimisation(
    model: torch.nn.Module, device: torch.device, lr: float, needs_scaler: bool, payload: dict | None
) -> tuple[torch.optim.Optimizer, torch.amp.GradScaler | None]:
    """Both modes' optimiser: the model moved to `device` in training mode with the SDPA attention, Adam with the
    reference's eps and betas (0.9, 0.999), a gradient scaler for fp16 autocast, and their states from `payload`
    when resuming."""
    model.to(device).train()
    model.set_attention_impl("sdpa")
    optimizer = torch.optim.Adam(model.parameters(), lr=lr, betas=(0.9, 0.999), eps=1e-8)
    scaler = torch.amp.GradScaler("cuda") if needs_scaler else None
    if payload is not None:
        optimizer.load_state_dict(payload["optimizer"])
        if scaler is not None and payload.get("scaler"):
            scaler.load_state_dict(payload["scaler"])
    return optimizer, scaler


def optimisation_loop(
    config: TrainConfig, loader, forward, model, optimizer, scaler, precision, start: int, payload, make_payload, desc
) -> dict:
    """The loop both modes share. Per batch: the learning rate from `config.schedule`,
    `forward(batch, precision_context)` -> (loss, per-target errors in metres), the optimiser step (through
    `scaler` when there is one), a line in train_log.jsonl and a checkpoint (`make_payload(next_iteration,
    last_loss)`) every `config.checkpoint_every` iterations and at the end. `precision` is (device, autocast dtype
    or None). Returns the run's summary."""
    device, autocast_dtype = precision
    schedule = scaled_lr_at if config.schedule == "scaled" else lr_at
    out_dir = Path(config.out_dir)
    ckpt_file = checkpoint_path(out_dir)
    log_file = (out_dir / "train_log.jsonl").open("a" if payload is not None else "w")  # a fresh run starts anew
    losses: list[float] = []
    started = time.time()
    bar = tqdm(total=config.iterations, initial=start, disable=not config.progress, unit="it", desc=desc)
    iteration = start
    last_loss = payload.get("last_loss_m") if payload else None
    try:
        for batch in loader:
            lr = schedule(iteration, config.iterations, config.lr)
            for group in optimizer.param_groups:
                group["lr"] = lr
            precision_context = (
                torch.autocast(device.type, dtype=autocast_dtype) if autocast_dtype is not None else nullcontext()
            )
            loss, errors = forward(batch, precision_context)
            optimizer.zero_grad(set_to_none=True)
            if scaler is not None:
                scaler.scale(loss).backward()
                scaler.step(optimizer)
                scaler.update()
            else:
                loss.backward()
                optimizer.step()
            last_loss = float(loss.detach())
            median_cm = float(errors.detach().median()) * 100 if errors.numel() else float("nan")
            losses.append(last_loss)
            iteration += 1
            log_file.write(json.dumps({"iteration": iteration, "loss_m": last_loss, "median_cm": median_cm, "lr": lr}))
            log_file.write("\n")
            bar.set_postfix(loss=f"{last_loss:.3f}m", median=f"{median_cm:.1f}cm", lr=f"{lr:.1e}")
            bar.update(1)
            if config.checkpoint_every and iteration % config.checkpoint_every == 0:
                save_checkpoint(ckpt_file, make_payload(iteration, last_loss))
                log_file.flush()
    finally:
        bar.close()
        log_file.close()
    save_checkpoint(ckpt_file, make_payload(iteration, last_loss))
    elapsed = time.time() - started
    run_iterations = iteration - start
    return {
        "checkpoint": str(ckpt_file),
        "iterations": iteration,
        "losses_m": losses,
        "seconds": elapsed,
        "seconds_per_iteration": elapsed / run_iterations if run_iterations else None,
        "parameters": count_parameters(model),
    }


def train(config: TrainConfig) -> dict:
    """Run (or resume) training; returns a summary. Writes checkpoint.pt and train_log.jsonl in out_dir."""
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest, samples = load_cache(Path(config.cache))
    if not samples:
        raise CheckpointError(f"{config.cache}: the cache holds no frames")
    if config.threads:
        torch.set_num_threads(config.threads)
    device = _device(config.device)
    autocast_dtype, needs_scaler = _autocast(device, config.precision)
    torch.manual_seed(config.seed)
    get_preset(config.preset)  # fail early on a bad name

    model = AScoreNet(config.preset)
    start = 0
    ckpt_file = checkpoint_path(out_dir)
    payload = load_checkpoint(ckpt_file) if config.resume and ckpt_file.exists() else None
    if payload is not None:
        if payload["preset"] != config.preset or payload["resolution"] != [manifest["height"], manifest["width"]]:
            raise CheckpointError(
                f"{ckpt_file}: checkpoint is preset {payload['preset']} at {payload['resolution']}, "
                f"asked for {config.preset} at {[manifest['height'], manifest['width']]}"
            )
        model.load_state_dict(payload["model"])
        start = int(payload["iteration"])
    else:
        centre = scene_centre_xyz_m(samples)
        model.scene_centre_xyz_m.copy_(torch.from_numpy(centre).float())
    optimizer, scaler = prepare_optimisation(model, device, config.lr, needs_scaler, payload)

    end = min(config.iterations, config.stop_at) if config.stop_at is not None else config.iterations
    if config.schedule not in ("scaled", "paper"):
        raise CheckpointError(f"unknown schedule {config.schedule!r}; use scaled or paper")
    dataset = TrainingSamples(samples, AugmentConfig() if config.augment else None)
    loader = DataLoader(
        dataset,
        batch_sampler=BatchKeys(len(samples), config.batch_size, config.seed, start, end),
        num_workers=config.workers,
        pin_memory=device.type == "cuda",
        persistent_workers=False,
    )

    def make_payload(next_iteration: int, last_loss: float | None) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "iteration": next_iteration,
            "preset": config.preset,
            "resolution": [manifest["height"], manifest["width"]],
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "scaler": scaler.state_dict() if scaler is not None else None,
            "config": asdict(config),
            "scene_centre_xyz_m": model.scene_centre_xyz_m.cpu().tolist(),
            "parameters": count_parameters(model),
            "training_data": {
                "dataset": manifest["dataset"],
                "frames": len(samples),
                "valid_cell_fraction": manifest.get("valid_cell_fraction"),
            },
            "last_loss_m": last_loss,
            "hardware": {"device": str(device), "platform": platform.platform(), "torch": torch.__version__},
        }

    def forward(batch, precision_context):
        images_b1hw, coords_b3hw, valid_bhw = (t.to(device, non_blocking=True) for t in batch)
        with precision_context:
            pred_b3hw = model(images_b1hw)
        return coordinate_loss(pred_b3hw, coords_b3hw, valid_bhw)

    return optimisation_loop(
        config,
        loader,
        forward,
        model,
        optimizer,
        scaler,
        (device, autocast_dtype),
        start,
        payload,
        make_payload,
        "train",
    )
