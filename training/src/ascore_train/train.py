"""Training: loss, learning-rate schedule, batches from the target cache, the loop, checkpoints and resume.

As in the released A-SCoRe code (shared/docs/reference-facts.md): loss = mean over valid cells of the L2 norm (not
squared) of predicted minus true coordinate; Adam lr 1e-4, eps 1e-8, betas (0.9, 0.999); batches of random frames
of one scene; the halving schedule `lr_at`; HSCNet augmentation (`augment`).

Determinism: batch composition and each sample's augmentation are drawn from generators seeded by
(seed, iteration), not by a running stream, so a resumed run sees exactly the batches an uninterrupted one would,
whatever the number of loader workers.

The scene centre (mean of all valid training coordinates) is stored in the model's `scene_centre_xyz_m` buffer,
so the network regresses coordinates relative to it and still outputs world coordinates.

Issue 21: a model trained on warped frames only (every sample augmented, the reference recipe) compresses the rays
of unwarped queries toward the image centre, so PnP puts the camera too far back. `augment_probability` (default
0.5) leaves a share of the samples unwarped, as the queries are; training/README.md has the measurements. The
reprojection phase (`reprojection_from`, off by default) trains from that iteration on the reprojection error under
the frame's true pose and (augmented) intrinsics, with DSAC*'s validity rules (`reprojection_loss`); it was measured
and did not remove that bias. `init_from` starts a run from another checkpoint's weights with a fresh optimiser
(fine-tuning); the checkpoint, and the contract exported from it, record what it started from (`init_record`). At
the end of every run the model is checked on its unaugmented training frames (`bias.bias_check`).
"""

from __future__ import annotations

import itertools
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
from .data import portable_summary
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


def lr_for(config: TrainConfig):
    """iteration -> learning rate of a run: `config.schedule` over its first iterations - unwarped_tail, then the
    scaled schedule from `tail_lr` over the tail."""
    schedule = scaled_lr_at if config.schedule == "scaled" else lr_at
    main = config.iterations - config.unwarped_tail

    def at(iteration: int) -> float:
        if iteration < main:
            return schedule(iteration, main, config.lr)
        return scaled_lr_at(iteration - main, config.unwarped_tail, config.tail_lr)

    return at


# The scaled schedule evaluated on this many steps across a wall-clock budget (its shape does not depend on the count).
SCHEDULE_STEPS = 6000


def budget_lr(spent: float, budget: float, lr0: float) -> float:
    """The scaled schedule at `spent` of `budget` (seconds of seconds, or steps of steps)."""
    fraction = min(max(spent / budget, 0.0), 1.0) if budget > 0 else 1.0
    return scaled_lr_at(int(fraction * SCHEDULE_STEPS), SCHEDULE_STEPS, lr0)


def coordinate_loss(
    pred_b3hw: torch.Tensor, target_b3hw: torch.Tensor, valid_bhw: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean L2 error over valid cells, the per-valid-cell errors in metres), in fp32."""
    error_bhw = torch.linalg.vector_norm(pred_b3hw.float() - target_b3hw.float(), dim=1)
    errors = error_bhw[valid_bhw]
    if errors.numel() == 0:
        return pred_b3hw.sum() * 0.0, errors
    return errors.mean(), errors


# DSAC* (train_init.py) defaults, in pixels of the network input and metres: a cell is supervised by its
# reprojection error only when its prediction is in front of the camera by at least MIN_DEPTH_M, reprojects within
# HARD_CLAMP_PX and lies within INIT_TOLERANCE_M of its target; otherwise by its 3D error toward the target.
# Errors above SOFT_CLAMP_PX grow as sqrt(e * SOFT_CLAMP_PX).
MIN_DEPTH_M = 0.1
HARD_CLAMP_PX = 1000.0
SOFT_CLAMP_PX = 100.0
INIT_TOLERANCE_M = 0.1


def reprojection_loss(
    pred_b3hw: torch.Tensor,
    target_b3hw: torch.Tensor,
    valid_bhw: torch.Tensor,
    projection_b34: torch.Tensor,
    tolerance_m: float = INIT_TOLERANCE_M,
    min_depth_m: float = MIN_DEPTH_M,
    hard_clamp_px: float = HARD_CLAMP_PX,
    soft_clamp_px: float = SOFT_CLAMP_PX,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, per-valid-cell 3D errors in metres, per-valid-cell flag "supervised by reprojection"), fp32.

    `projection_b34` maps a world point X to the homogeneous pixel of the (warped) input image, [u z, v z, z] with
    z the depth in the camera (A K [R | t], A the augmentation's affine); the cell centres (8j+4, 8i+4) are the
    pixels the cells must reproject to. A reprojection cell contributes its (soft-clamped) error in pixels of the
    network input, any other valid cell its 3D error in metres, as DSAC* does (so the reprojection cells dominate).
    Mean over valid cells."""
    pred = pred_b3hw.float()
    b, _, h, w = pred.shape
    errors_3d_bhw = torch.linalg.vector_norm(pred - target_b3hw.float(), dim=1)
    homogeneous_b4n = torch.cat([pred.reshape(b, 3, h * w), pred.new_ones(b, 1, h * w)], dim=1)
    projected_b3n = torch.bmm(projection_b34.float(), homogeneous_b4n)
    depth_bn = projected_b3n[:, 2]
    safe_depth_bn = torch.where(depth_bn > min_depth_m, depth_bn, torch.ones_like(depth_bn))
    pixels_b2n = projected_b3n[:, :2] / safe_depth_bn[:, None]
    rows, cols = torch.meshgrid(torch.arange(h, device=pred.device), torch.arange(w, device=pred.device), indexing="ij")
    centres_2n = torch.stack([cols.reshape(-1) * 8 + 4, rows.reshape(-1) * 8 + 4]).to(pred.dtype)
    reprojection_bn = torch.linalg.vector_norm(pixels_b2n - centres_2n[None], dim=1)
    use_bn = (depth_bn > min_depth_m) & (reprojection_bn < hard_clamp_px)
    use_bn = use_bn & (errors_3d_bhw.reshape(b, -1) < tolerance_m)
    softened_bn = torch.sqrt(reprojection_bn.clamp(min=soft_clamp_px) * soft_clamp_px)
    clamped_bn = torch.where(reprojection_bn > soft_clamp_px, softened_bn, reprojection_bn)
    per_cell_bn = torch.where(use_bn, clamped_bn, errors_3d_bhw.reshape(b, -1))
    valid_bn = valid_bhw.reshape(b, -1)
    if not bool(valid_bn.any()):
        return pred.sum() * 0.0, errors_3d_bhw[valid_bhw], use_bn[valid_bn]
    return per_cell_bn[valid_bn].mean(), errors_3d_bhw.reshape(b, -1)[valid_bn], use_bn[valid_bn]


def projection_matrix(k_in: np.ndarray, world_from_camera: np.ndarray, target_from_source: np.ndarray | None):
    """3x4 A K [R | t] of a (warped) training image; see `reprojection_loss`."""
    affine = np.eye(3)
    if target_from_source is not None:
        affine[:2] = target_from_source
    return (affine @ k_in @ np.linalg.inv(world_from_camera)[:3]).astype(np.float32)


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
    """Cached frames -> (image_1hw in [-1, 1], coords_3hw, valid_hw, projection_34); keys are (frame index,
    augmentation seed). projection_34 is for `reprojection_loss`."""

    def __init__(self, samples: list[FrameSample], augment: AugmentConfig | None):
        self.samples = samples
        self.augment = augment

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, key: tuple[int, int]):
        index, seed = key
        sample = self.samples[index]
        plain = self.augment is None
        if not plain and self.augment.probability < 1.0:
            # A generator of its own, so that probability 1.0 keeps the warps of earlier runs bit for bit.
            plain = bool(np.random.default_rng([seed, 1]).uniform() >= self.augment.probability)
        if plain:
            image_hw = sample.image_hw.astype(np.float32)
            coords_3hw, valid_hw, target_from_source = sample.coords_3hw, sample.valid_hw, None
        else:
            rng = np.random.default_rng(seed)
            image_hw, coords_3hw, valid_hw, target_from_source = augment_sample(
                sample.image_hw, sample.depth_mm_hw, sample.k_in, sample.world_from_camera, rng, self.augment
            )
        image_1hw = torch.from_numpy(image_hw / 255.0 * 2.0 - 1.0).float()[None]
        projection_34 = projection_matrix(sample.k_in, sample.world_from_camera, target_from_source)
        return (
            image_1hw,
            torch.from_numpy(np.ascontiguousarray(coords_3hw)),
            torch.from_numpy(valid_hw),
            torch.from_numpy(projection_34),
        )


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
    precision: str = "auto"  # auto (bf16 autocast on a CPU with native bf16, else fp32; bf16/fp16 on CUDA) | fp32
    augment: bool = True
    # Share of samples warped (AugmentConfig.probability). 0.5, not the reference's 1.0: a model that never sees an
    # unwarped frame shrinks its coordinate maps toward the image centre on real queries (issue 21, training/README).
    augment_probability: float = 0.5
    workers: int = 1
    checkpoint_every: int = 200
    resume: bool = False
    stop_at: int | None = None  # end this run early at this iteration (time-boxed runs); resume continues it
    threads: int | None = None
    progress: bool = True
    reprojection_from: int | None = None  # iteration from which the loss is reprojection_loss (None: 3D loss only)
    # The run's last `unwarped_tail` iterations see every sample unwarped, with Adam's moments reset and the learning
    # rate restarted at `tail_lr` (the scaled schedule over the tail): the fine-tune that removed the demo's scale
    # bias (issue 21), as one phase of a run from scratch. 0: no tail. See `lr_for`.
    unwarped_tail: int = 0
    tail_lr: float = 3e-5
    # A wall-clock budget for the optimisation loop instead of `iterations` (the GPU script's fixed budget): the
    # learning rate follows the scaled schedule over the fraction of the budget spent (`budget_lr`), as the frozen
    # head's does. Not with resume, stop_at or an unwarped tail, which count iterations.
    minutes: float | None = None
    init_from: str | None = None  # a checkpoint whose weights (and scene centre) start a fresh run
    bias_check: bool = True  # check the final model on its training frames (bias.bias_check)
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
    # CPU: bf16 autocast only where oneDNN has native bf16 (AVX512-BF16 or AMX): about 2x faster with AMX
    # (stack-notes), but emulated on an AVX2-only CPU, where one frozen-head step took 4.1 s instead of 0.34 s
    # in fp32 (CI's slow scenes, 2026-12-17).
    return (torch.bfloat16, False) if cpu_has_native_bf16() else (None, False)


def cpu_has_native_bf16() -> bool:
    """Whether this CPU runs oneDNN's bf16 kernels natively (the check PyTorch's own bf16 CPU paths use)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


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


# The settings of a run that its summaries (the contract's `training`, a fine-tune's `init_from`) record.
SUMMARY_CONFIG_KEYS = ("batch_size", "lr", "schedule", "seed", "augment", "augment_probability", "precision")
# Recorded only when set (tail_lr with a tail), so that the contracts of runs without them are unchanged.
OPTIONAL_SUMMARY_KEYS = ("reprojection_from", "unwarped_tail", "minutes")


def config_summary(config: dict) -> dict:
    """The recorded settings of a run from its checkpoint's config. A checkpoint without `augment_probability`
    predates the option, when augmentation warped every sample (1.0); the optional keys are recorded when set (a tail
    only with its learning rate)."""
    summary = {k: config.get(k) for k in SUMMARY_CONFIG_KEYS}
    if "augment_probability" not in config:
        summary["augment_probability"] = 1.0 if config.get("augment") else 0.0
    summary.update({k: config[k] for k in OPTIONAL_SUMMARY_KEYS if config.get(k) is not None})
    if summary.get("unwarped_tail"):
        summary["tail_lr"] = config["tail_lr"]
    else:
        summary.pop("unwarped_tail", None)
    return summary


def init_record(source: dict, path: str | Path) -> dict:
    """What a fine-tune records of the checkpoint it started from (`init_from`): the file's name (not its path, so
    that a contract stays portable), the scene file it was recovered from if any, its run's iterations, settings and
    data, and, recursively, what that run started from."""
    record = {
        "checkpoint": Path(path).name,
        "iterations": int(source["iteration"]),
        "config": config_summary(source.get("config") or {}),
        "training_data": source.get("training_data"),
        "init_from": source.get("init_from"),
    }
    if source.get("recovered_from"):
        record["recovered_from"] = source["recovered_from"]
        record["recovered_from_sha256"] = source.get("recovered_from_sha256")
    return record


def training_summary(payload: dict) -> dict:
    """The contract's `training` section for a dense checkpoint: its data, iterations (this run's), resolution,
    last loss, hardware and settings, and for a fine-tune `init_from` (the runs it continues, `init_record`) and
    `total_iterations` (this run's and theirs)."""
    summary = {
        **payload["training_data"],
        "iterations": payload["iteration"],
        "resolution": payload["resolution"],
        "last_loss_m": payload.get("last_loss_m"),
        "hardware": payload.get("hardware"),
        "config": config_summary(payload["config"]),
    }
    if payload.get("init_from"):
        summary["init_from"] = payload["init_from"]
        total, record = int(payload["iteration"]), payload["init_from"]
        while record:
            total, record = total + int(record["iterations"]), record.get("init_from")
        summary["total_iterations"] = total
    return summary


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


def optimiser_step(loss: torch.Tensor, optimizer: torch.optim.Optimizer, scaler) -> None:
    """One step: gradients cleared, back-propagated (through `scaler` for fp16 autocast, when there is one), applied."""
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        optimizer.step()


def optimisation_loop(
    config: TrainConfig, loader, forward, model, optimizer, scaler, precision, start: int, payload, make_payload, desc
) -> dict:
    """The loop both modes share. Per batch: the learning rate from `lr_for(config)`,
    `forward(batch, precision_context)` -> (loss, per-target errors in metres), the optimiser step (through
    `scaler` when there is one), a line in train_log.jsonl and a checkpoint (`make_payload(next_iteration,
    last_loss)`) every `config.checkpoint_every` iterations and at the end. `precision` is (device, autocast dtype
    or None). Returns the run's summary."""
    device, autocast_dtype = precision
    lr_of = lr_for(config)
    budget_s = config.minutes * 60.0 if config.minutes else None
    out_dir = Path(config.out_dir)
    ckpt_file = checkpoint_path(out_dir)
    log_file = (out_dir / "train_log.jsonl").open("a" if payload is not None else "w")  # a fresh run starts anew
    losses: list[float] = []
    started = time.time()
    total = None if budget_s else config.iterations
    bar = tqdm(total=total, initial=start, disable=not config.progress, unit="it", desc=desc)
    iteration = start
    last_loss = payload.get("last_loss_m") if payload else None
    try:
        for batch in loader:
            lr = budget_lr(time.time() - started, budget_s, config.lr) if budget_s else lr_of(iteration)
            for group in optimizer.param_groups:
                group["lr"] = lr
            precision_context = (
                torch.autocast(device.type, dtype=autocast_dtype) if autocast_dtype is not None else nullcontext()
            )
            loss, errors = forward(batch, precision_context)
            optimiser_step(loss, optimizer, scaler)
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
            if budget_s and time.time() - started >= budget_s:
                break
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
    initialised_from = payload.get("init_from") if payload is not None else None
    if payload is not None:
        if payload["preset"] != config.preset or payload["resolution"] != [manifest["height"], manifest["width"]]:
            raise CheckpointError(
                f"{ckpt_file}: checkpoint is preset {payload['preset']} at {payload['resolution']}, "
                f"asked for {config.preset} at {[manifest['height'], manifest['width']]}"
            )
        model.load_state_dict(payload["model"])
        start = int(payload["iteration"])
    elif config.init_from:
        source = load_checkpoint(config.init_from)
        if source.get("mode") == "sparse" or source["preset"] != config.preset:
            raise CheckpointError(f"{config.init_from}: preset {source['preset']} cannot start a {config.preset} run")
        model.load_state_dict(source["model"])  # its scene centre too: the weights regress relative to it
        initialised_from = init_record(source, config.init_from)
    else:
        centre = scene_centre_xyz_m(samples)
        model.scene_centre_xyz_m.copy_(torch.from_numpy(centre).float())
    optimizer, scaler = prepare_optimisation(model, device, config.lr, needs_scaler, payload)

    end = min(config.iterations, config.stop_at) if config.stop_at is not None else config.iterations
    if config.minutes is not None:
        if not config.minutes > 0 or config.resume or config.stop_at is not None or config.unwarped_tail:
            raise CheckpointError(
                "--minutes must be positive and cannot be combined with --resume, --stop-at or "
                "--unwarped-tail, which count iterations"
            )
        end = start + 10**12  # batches are drawn lazily; the loop stops when the budget is spent
    if config.schedule not in ("scaled", "paper"):
        raise CheckpointError(f"unknown schedule {config.schedule!r}; use scaled or paper")
    if not 0.0 <= config.augment_probability <= 1.0:
        raise CheckpointError(f"augment probability {config.augment_probability} is not in [0, 1]")
    if config.minutes is None and not 0 <= config.unwarped_tail < config.iterations:
        raise CheckpointError(f"unwarped tail {config.unwarped_tail} is not in [0, iterations {config.iterations})")
    augment = AugmentConfig(probability=config.augment_probability) if config.augment else None
    tail_start = end if config.minutes is not None else config.iterations - config.unwarped_tail

    def loader_over(dataset: TrainingSamples, first: int, last: int) -> DataLoader:
        return DataLoader(
            dataset,
            batch_sampler=BatchKeys(len(samples), config.batch_size, config.seed, first, last),
            num_workers=config.workers,
            pin_memory=device.type == "cuda",
            persistent_workers=False,
        )

    # Two phases, each its own batches of [first, last): the batch keys depend on the iteration only, so a run
    # resumed in either phase sees what an uninterrupted one would.
    loader = itertools.chain(
        loader_over(TrainingSamples(samples, augment), start, min(end, tail_start)),
        loader_over(TrainingSamples(samples, None), max(start, tail_start), end),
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
                "dataset": portable_summary(manifest["dataset"]),
                "frames": len(samples),
                "valid_cell_fraction": manifest.get("valid_cell_fraction"),
            },
            "last_loss_m": last_loss,
            "hardware": {"device": str(device), "platform": platform.platform(), "torch": torch.__version__},
            "init_from": initialised_from,
        }

    iteration_box = [start]

    def forward(batch, precision_context):
        images_b1hw, coords_b3hw, valid_bhw, projection_b34 = (t.to(device, non_blocking=True) for t in batch)
        with precision_context:
            pred_b3hw = model(images_b1hw)
        iteration, iteration_box[0] = iteration_box[0], iteration_box[0] + 1
        if config.unwarped_tail and iteration == tail_start:
            # A new phase at a restarted learning rate: Adam's moments start afresh, as in the fine-tune it replaces.
            optimizer.state.clear()
        if config.reprojection_from is not None and iteration >= config.reprojection_from:
            if iteration == config.reprojection_from:
                # The loss changes units (m -> px): Adam's moments start afresh, as DSAC*'s second stage does.
                optimizer.state.clear()
            loss, errors, _ = reprojection_loss(pred_b3hw, coords_b3hw, valid_bhw, projection_b34)
            return loss, errors
        return coordinate_loss(pred_b3hw, coords_b3hw, valid_bhw)

    summary = optimisation_loop(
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
    if config.bias_check:
        summary["bias_check"] = training_bias_check(model, samples, device)
        (out_dir / "bias_check.json").write_text(json.dumps(summary["bias_check"], indent=2) + "\n")
    return summary


def training_bias_check(model: AScoreNet, samples: list[FrameSample], device: torch.device) -> dict:
    """bias.bias_check of the model (fp32, eval mode) on the unaugmented cached frames; the model is left in
    training mode."""
    from .bias import bias_check

    model.eval()

    def predict(image_hw: np.ndarray) -> np.ndarray:
        image_b1hw = torch.from_numpy(image_hw.astype(np.float32) / 255.0 * 2.0 - 1.0)[None, None].to(device)
        with torch.no_grad():
            return model(image_b1hw)[0].float().cpu().numpy()

    try:
        return bias_check(predict, samples)
    finally:
        model.train()
