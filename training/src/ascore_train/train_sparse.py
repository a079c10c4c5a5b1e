"""Training of the sparse model from a sparse ground-truth cache (`ascore-train triangulate`).

The same recipe as train.py where it applies: loss = mean over keypoints that have a triangulated point of the L2
norm (not squared) of predicted minus true coordinate (`train.coordinate_loss` on [B, 3, N]); Adam lr 1e-4,
eps 1e-8, betas (0.9, 0.999); the "scaled" or "paper" halving schedule; batches of B random frames drawn from
generators seeded by (seed, iteration) (`train.BatchKeys`), so a resumed run sees the batches an uninterrupted one
would; checkpoint every N iterations, `resume`, `stop_at`.

Per frame only the keypoints with a point are used (rows of `points_world_m` that are finite); a batch pads them to
the batch's largest count and masks the padding. Augmentation moves no pixel (keypoints and their points are fixed):
brightness +-20 grey levels (the reference's range) and contrast x[0.8, 1.25] about mid-grey, clipped to [0, 255].

The scene centre (the mean of all training points) is the model's `scene_centre_xyz_m` buffer, as in the dense
model. Checkpoints are train.py's format (version 1) with "mode": "sparse" and the cache's detector config.
"""

from __future__ import annotations

import platform
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from .data import portable_summary
from .detector import DetectorConfig
from .errors import CheckpointError
from .model import count_parameters
from .sparse import SparseNet, get_sparse_preset, sample_bilinear
from .train import (
    CHECKPOINT_VERSION,
    BatchKeys,
    TrainConfig,
    _autocast,
    _device,
    checkpoint_path,
    coordinate_loss,
    load_checkpoint,
    optimisation_loop,
    prepare_optimisation,
)

BRIGHTNESS_GREY = 20.0
CONTRAST_RANGE = (0.8, 1.25)


def sparse_coordinate_loss(
    pred_bn3: torch.Tensor, target_bn3: torch.Tensor, valid_bn: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean L2 error over valid keypoints, the per-keypoint errors in metres): train.coordinate_loss on [B, 3, N]."""
    return coordinate_loss(pred_bn3.transpose(1, 2), target_bn3.transpose(1, 2), valid_bn)


def has_point(sample) -> np.ndarray:
    return np.all(np.isfinite(sample.points_world_m), axis=1)


def sparse_scene_centre_xyz_m(samples) -> np.ndarray:
    """Mean of all triangulated points of the training frames, metres, world frame."""
    total = np.zeros(3)
    count = 0
    for sample in samples:
        points = sample.points_world_m[has_point(sample)]
        total += points.sum(axis=0, dtype=np.float64)
        count += len(points)
    if count == 0:
        raise CheckpointError("no keypoint of the training frames has a triangulated point")
    return total / count


def jitter_image(image_hw: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness +-20 grey levels and contrast x[0.8, 1.25] about 127.5, clipped; float32 grey levels."""
    contrast = float(np.exp(rng.uniform(np.log(CONTRAST_RANGE[0]), np.log(CONTRAST_RANGE[1]))))
    brightness = float(rng.uniform(-BRIGHTNESS_GREY, BRIGHTNESS_GREY))
    out = (image_hw.astype(np.float32) - 127.5) * contrast + 127.5 + brightness
    return np.clip(out, 0.0, 255.0)


class SparseTrainingSamples(torch.utils.data.Dataset):
    """Cached frames -> (image_1hw in [-1, 1], keypoints_n2 [x, y] px, points_n3 world m) for the keypoints that
    have a point; keys are (frame index, augmentation seed)."""

    def __init__(self, samples, augment: bool):
        self.samples = samples
        self.augment = augment
        self.kept = [has_point(s) for s in samples]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, key: tuple[int, int]):
        index, seed = key
        sample = self.samples[index]
        if self.augment:
            image_hw = jitter_image(sample.image_hw, np.random.default_rng(seed))
        else:
            image_hw = sample.image_hw.astype(np.float32)
        image_1hw = torch.from_numpy(image_hw / 255.0 * 2.0 - 1.0).float()[None]
        kept = self.kept[index]
        keypoints_n2 = torch.from_numpy(np.ascontiguousarray(sample.keypoints_xy_px[kept], dtype=np.float32))
        points_n3 = torch.from_numpy(np.ascontiguousarray(sample.points_world_m[kept], dtype=np.float32))
        return image_1hw, keypoints_n2, points_n3


def collate_padded(batch):
    """Stack images; pad keypoints and points to the batch's largest count; valid_bn marks the real ones."""
    images = torch.stack([item[0] for item in batch])
    n = max((item[1].shape[0] for item in batch), default=0)
    keypoints = torch.zeros(len(batch), n, 2)
    points = torch.zeros(len(batch), n, 3)
    valid = torch.zeros(len(batch), n, dtype=torch.bool)
    for b, (_, k, p) in enumerate(batch):
        keypoints[b, : len(k)] = k
        points[b, : len(p)] = p
        valid[b, : len(k)] = True
    return images, keypoints, points, valid


@dataclass
class SparseTrainConfig(TrainConfig):
    """The dense options, for a <cache>/sparse-<H>x<W> folder written by triangulate; augmentation is brightness and
    contrast jitter only (nothing that moves pixels)."""

    preset: str = "cpu-small-sparse"
    workers: int = 0


def _detector_of(manifest: dict) -> dict:
    if not isinstance(manifest.get("detector"), dict):
        raise CheckpointError("the sparse cache's manifest has no detector config")
    return DetectorConfig.from_dict(manifest["detector"]).to_dict()


def train_sparse(config: SparseTrainConfig) -> dict:
    """Run (or resume) sparse training; returns a summary. Writes checkpoint.pt and train_log.jsonl in out_dir."""
    from .triangulate import load_sparse_cache

    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest, samples = load_sparse_cache(Path(config.cache))
    if not samples:
        raise CheckpointError(f"{config.cache}: the sparse cache holds no frames")
    resolution = list(samples[0].image_hw.shape)
    if any(list(s.image_hw.shape) != resolution for s in samples):
        raise CheckpointError(f"{config.cache}: frames of different sizes in one cache")
    detector = _detector_of(manifest)
    if config.schedule not in ("scaled", "paper"):
        raise CheckpointError(f"unknown schedule {config.schedule!r}; use scaled or paper")
    try:
        get_sparse_preset(config.preset)
    except ValueError as error:
        raise CheckpointError(str(error)) from None
    if config.threads:
        torch.set_num_threads(config.threads)
    device = _device(config.device)
    autocast_dtype, needs_scaler = _autocast(device, config.precision)
    torch.manual_seed(config.seed)

    model = SparseNet(config.preset)
    start = 0
    ckpt_file = checkpoint_path(out_dir)
    payload = load_checkpoint(ckpt_file) if config.resume and ckpt_file.exists() else None
    if payload is not None:
        if payload.get("mode") != "sparse" or payload["preset"] != config.preset or payload["resolution"] != resolution:
            raise CheckpointError(
                f"{ckpt_file}: checkpoint is {payload.get('mode', 'dense')} preset {payload['preset']} at "
                f"{payload['resolution']}, asked for sparse {config.preset} at {resolution}"
            )
        model.load_state_dict(payload["model"])
        start = int(payload["iteration"])
    else:
        model.scene_centre_xyz_m.copy_(torch.from_numpy(sparse_scene_centre_xyz_m(samples)).float())
    optimizer, scaler = prepare_optimisation(model, device, config.lr, needs_scaler, payload)

    end = min(config.iterations, config.stop_at) if config.stop_at is not None else config.iterations
    dataset = SparseTrainingSamples(samples, config.augment)
    loader = DataLoader(
        dataset,
        batch_sampler=BatchKeys(len(samples), config.batch_size, config.seed, start, end),
        collate_fn=collate_padded,
        num_workers=config.workers,
        pin_memory=device.type == "cuda",
        persistent_workers=False,
    )
    keypoints_total = sum(len(s.keypoints_xy_px) for s in samples)
    points_total = sum(int(k.sum()) for k in dataset.kept)

    def make_payload(next_iteration: int, last_loss: float | None) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "mode": "sparse",
            "iteration": next_iteration,
            "preset": config.preset,
            "resolution": resolution,
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "scaler": scaler.state_dict() if scaler is not None else None,
            "config": asdict(config),
            "detector": detector,
            "scene_centre_xyz_m": model.scene_centre_xyz_m.cpu().tolist(),
            "parameters": count_parameters(model),
            "training_data": {
                "dataset": portable_summary(manifest.get("dataset")),
                "frames": len(samples),
                "keypoints": keypoints_total,
                "keypoints_with_point": points_total,
                "keypoints_with_point_fraction": points_total / max(keypoints_total, 1),
            },
            "last_loss_m": last_loss,
            "hardware": {"device": str(device), "platform": platform.platform(), "torch": torch.__version__},
        }

    def forward(batch, precision_context):
        images_b1hw, keypoints_bn2, points_bn3, valid_bn = (t.to(device, non_blocking=True) for t in batch)
        with precision_context:
            pred_bn3 = model.coordinates(sample_bilinear(model.features(images_b1hw), keypoints_bn2))
        return sparse_coordinate_loss(pred_bn3, points_bn3, valid_bn)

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
        "train-sparse",
    )
