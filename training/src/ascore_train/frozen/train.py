"""Training the head of a frozen-encoder scene on a feature bank, within a wall-clock budget or a step count.

The loss is the released A-SCoRe code's (train.coordinate_loss: mean L2 over valid cells, 3D, metres), Adam with its
betas and eps. A head with attention layers trains on whole bank entries (its layers look at all the cells of an
image); a per-cell MLP trains, as ACE does, on cells drawn from the whole bank (`batch_size` x cells-per-entry of
them, valid cells only), which decorrelates a batch from any one image. Because a user gives minutes, not
iterations, the learning rate follows the scaled schedule (train.scaled_lr_at) over the *fraction of the budget*
spent: lr0 for the first third, then halved at 1/3, 1/2, 2/3 and 5/6. With a fixed step count instead (`iterations`:
the same steps and batches on any machine, for tests and comparisons) it runs over the fraction of the steps.
Batches are drawn from generators seeded by (seed, iteration). The bank moves to the device once; on CUDA autocast
uses bf16 (fp16 with a scaler where bf16 is missing), on a CPU bf16 where it is native, else fp32 (train._autocast).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import torch

from ..train import _autocast, _device, budget_lr, coordinate_loss, optimiser_step
from .features import BudgetError, FeatureBank
from .net import CellHead

# The loop's speed is measured over this many steps after the first before the one-pass check (`train_head`).
PROBE_ITERATIONS = 3


@dataclass
class HeadTrainConfig:
    seconds: float | None  # wall-clock budget for the optimisation loop; None with `iterations`
    iterations: int | None = None  # exactly this many steps instead of a budget (reproducible across machines)
    batch_size: int = 4
    lr: float = 1e-3
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"


@dataclass
class HeadTrainResult:
    iterations: int
    seconds: float
    cpu_seconds: float
    last_loss_m: float | None
    median_cell_error_cm: float | None  # of the last 50 batches' valid cells
    device: str


def _one_pass_refusal(bank: FeatureBank, shown: int, how: str) -> BudgetError:
    return BudgetError(
        f"{how} shows the head {shown} of the {bank.entries} bank entries (frames x draws), less than one pass; "
        "raise --minutes or --iterations, or use fewer frames or draws"
    )


def train_head(
    head: CellHead,
    bank: FeatureBank,
    config: HeadTrainConfig,
    progress: Callable[[float, float, int, float, float], None] | None = None,
) -> HeadTrainResult:
    """Trains `head` in place for `config.seconds` or `config.iterations` steps; `progress(done, total, iteration,
    loss_m, lr)` after each step, with done and total in seconds (a budget) or steps (`iterations`).
    The scene centre must already be set. The head is left in eval mode on the CPU. A budget that, at the speed
    of PROBE_ITERATIONS steps after the first, cannot show every bank entry once is refused (BudgetError), and so
    is a step count that cannot."""
    fixed = config.iterations is not None
    if fixed == (config.seconds is not None):
        raise ValueError("HeadTrainConfig takes seconds or iterations, one of them")
    if fixed and config.iterations * config.batch_size < bank.entries:
        raise _one_pass_refusal(bank, config.iterations * config.batch_size, f"{config.iterations} steps")
    device = _device(config.device)
    autocast_dtype, needs_scaler = _autocast(device, config.precision)
    head.to(device).train()
    head.set_attention_impl("sdpa")
    optimizer = torch.optim.Adam(head.parameters(), lr=config.lr, betas=(0.9, 0.999), eps=1e-8)
    scaler = torch.amp.GradScaler("cuda") if needs_scaler else None
    # The whole bank on the device once (a few hundred MB at 240x320): no host-to-device copy per step.
    features_enc, coords_e3n, valid_en = (t.to(device) for t in (bank.features_enc, bank.coords_e3n, bank.valid_en))
    per_cell = head.preset.attention_layers == 0
    valid_cells = torch.nonzero(valid_en)  # [V, 2]: (entry, cell)
    cells_per_batch = config.batch_size * valid_en.shape[1]
    started_wall, started_cpu = time.perf_counter(), time.process_time()
    iteration, last_loss, recent = 0, None, []
    total = config.iterations if fixed else config.seconds

    def spent() -> float:
        return iteration if fixed else time.perf_counter() - started_wall

    while spent() < total:
        lr = budget_lr(spent(), total, config.lr)
        for group in optimizer.param_groups:
            group["lr"] = lr
        rng = np.random.default_rng([config.seed, iteration])
        if per_cell:
            # Valid cells only: an MLP sees no context, so an invalid cell carries nothing.
            pick = torch.from_numpy(rng.integers(0, len(valid_cells), size=cells_per_batch)).to(device)
            entry, cell = valid_cells[pick, 0], valid_cells[pick, 1]
            # Shaped as batch_size rows of cells: the MLP is per cell, and oneDNN's 1x1 convolutions run a
            # [4, C, 1200] batch 2.7x faster than [1, C, 4800] (one thread, bf16 with AMX).
            shape = (config.batch_size, valid_en.shape[1], -1)
            features_bcn = features_enc[entry, cell].reshape(shape).transpose(1, 2).contiguous().float()
            target_b3n = coords_e3n[entry, :, cell].reshape(shape).transpose(1, 2).contiguous()
            valid_bn = torch.ones(shape[:2], dtype=torch.bool, device=device)
        else:
            index = torch.from_numpy(rng.choice(bank.entries, size=min(config.batch_size, bank.entries), replace=False))
            index = index.to(device)
            features_bcn = features_enc[index].transpose(1, 2).contiguous().float()
            target_b3n = coords_e3n[index]
            valid_bn = valid_en[index]
        context = torch.autocast(device.type, dtype=autocast_dtype) if autocast_dtype is not None else nullcontext()
        with context:
            pred_b3n = head.forward_cells(features_bcn)
        loss, errors = coordinate_loss(pred_b3n, target_b3n, valid_bn)
        optimiser_step(loss, optimizer, scaler)
        iteration += 1
        if iteration == 1:
            first_step_done = time.perf_counter()  # the first step carries one-time set-up (kernels, allocations)
        elif iteration == 1 + PROBE_ITERATIONS and not fixed:
            now = time.perf_counter()
            step_s = (now - first_step_done) / PROBE_ITERATIONS
            reachable = (iteration + int((config.seconds - (now - started_wall)) / step_s)) * config.batch_size
            if reachable < bank.entries:  # per cell: batch_size entries' worth of cells per step
                how = f"{config.seconds:.0f} s of training at {step_s:.2f} s per step"
                raise _one_pass_refusal(bank, reachable, how)
        last_loss = float(loss.detach())
        recent = (recent + [errors.detach().float().cpu()])[-50:]
        if progress is not None:
            progress(spent(), total, iteration, last_loss, lr)
    if iteration * config.batch_size < bank.entries:  # a budget over before the speed could even be measured
        raise _one_pass_refusal(bank, iteration * config.batch_size, f"{config.seconds:.1f} s of training")
    head.cpu().eval()
    cells = torch.cat(recent) if recent else torch.empty(0)
    return HeadTrainResult(
        iterations=iteration,
        seconds=time.perf_counter() - started_wall,
        cpu_seconds=time.process_time() - started_cpu,
        last_loss_m=last_loss,
        median_cell_error_cm=float(cells.median()) * 100 if cells.numel() else None,
        device=str(device),
    )
