"""Sparse training: padding and the loss, the loss falls on real frames, resume equals an uninterrupted run, and the
CLI chain train -> export -> evaluate on a sparse cache.

The test cache is written here in the sparse cache format (training/README.md, "Sparse mode") with points from the
registered depth at the detector's keypoints (not triangulated), so these tests do not depend on the triangulation."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ascore_train.cli import main
from ascore_train.contract import read_contract
from ascore_train.data import open_dataset, select_frames
from ascore_train.detector import DetectorConfig, detect_keypoints
from ascore_train.errors import CheckpointError
from ascore_train.targets import prepare_frame, scene_coordinates_at
from ascore_train.train import load_checkpoint
from ascore_train.train_sparse import (
    SparseTrainConfig,
    collate_padded,
    jitter_image,
    sparse_coordinate_loss,
    train_sparse,
)
from ascore_train.triangulate import load_sparse_cache

from .conftest import shared_root

HEIGHT, WIDTH = 48, 64
DETECTOR = DetectorConfig(threshold=1e-4, nms_radius_px=2, max_keypoints=128, border_px=4)


def write_depth_sparse_cache(dataset, root: Path, height: int, width: int, detector: DetectorConfig) -> Path:
    """A sparse cache with points from depth; every fourth keypoint (and those without depth) gets NaN."""
    folder = root / f"sparse-{height}x{width}"
    folder.mkdir(parents=True)
    for frame in dataset.frames:
        sample = prepare_frame(frame, height, width)
        keypoints = detect_keypoints(sample.image_hw, detector)
        points, valid = scene_coordinates_at(
            keypoints[:, 0].astype(np.float64),
            keypoints[:, 1].astype(np.float64),
            sample.depth_mm_hw,
            sample.k_in,
            sample.world_from_camera,
        )
        points = points.astype(np.float32)
        points[~valid] = np.nan
        points[::4] = np.nan
        np.savez_compressed(
            folder / f"{frame.name}.npz",
            image_hw=sample.image_hw,
            keypoints_xy_px=keypoints.astype(np.float32),
            points_world_m=points,
            k_in=sample.k_in,
            world_from_camera=sample.world_from_camera,
        )
    manifest = {
        "version": 1,
        "kind": "sparse",
        "height": height,
        "width": width,
        "resolution": [height, width],
        "dataset": dataset.summary(),
        "frames": [f.name for f in dataset.frames],
        "detector": detector.to_dict(),
        "report": {"source": "depth (test cache)"},
    }
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return folder


@pytest.fixture(scope="module")
def redkitchen_or_skip() -> Path:
    root = shared_root() / "data" / "7scenes-redkitchen"
    if not (root / "frames").is_dir():
        pytest.skip(f"{root}: shared RedKitchen frames not found")
    return root


@pytest.fixture(scope="module")
def cache(redkitchen_or_skip, tmp_path_factory):
    dataset = select_frames(open_dataset(redkitchen_or_skip), "0,10,20,30")
    return write_depth_sparse_cache(dataset, tmp_path_factory.mktemp("sparse-cache"), HEIGHT, WIDTH, DETECTOR)


def test_collate_pads_and_masks():
    items = [
        (torch.zeros(1, 8, 8), torch.ones(3, 2), torch.full((3, 3), 2.0)),
        (torch.ones(1, 8, 8), torch.ones(1, 2) * 5, torch.full((1, 3), 7.0)),
    ]
    images, keypoints, points, valid = collate_padded(items)
    assert images.shape == (2, 1, 8, 8) and keypoints.shape == (2, 3, 2) and points.shape == (2, 3, 3)
    assert valid.tolist() == [[True, True, True], [True, False, False]]
    assert keypoints[1, 0].tolist() == [5.0, 5.0] and points[1, 1:].abs().sum() == 0


def test_sparse_loss_is_mean_l2_norm_over_valid_keypoints():
    pred = torch.zeros(1, 3, 3)
    target = torch.tensor([[[3.0, 4.0, 0.0], [0.0, 1.0, 0.0], [100.0, 100.0, 100.0]]])
    valid = torch.tensor([[True, True, False]])
    loss, errors = sparse_coordinate_loss(pred, target, valid)
    assert loss.item() == pytest.approx((5.0 + 1.0) / 2)
    assert errors.tolist() == pytest.approx([5.0, 1.0])


def test_jitter_moves_no_pixel_and_stays_in_range():
    image = np.tile(np.arange(0, 256, 4, dtype=np.uint8), (8, 1))
    out = jitter_image(image, np.random.default_rng(0))
    assert out.shape == image.shape and out.min() >= 0 and out.max() <= 255
    # A monotone brightness/contrast map: the order of grey levels (and so the image's structure) is kept.
    assert np.all(np.diff(out[0]) >= 0)


def test_short_sparse_run_reduces_the_loss(cache, tmp_path):
    config = SparseTrainConfig(
        cache=str(cache),
        out_dir=str(tmp_path / "run"),
        iterations=40,
        batch_size=2,
        lr=1e-3,
        augment=False,
        progress=False,
        checkpoint_every=0,
        threads=1,
    )
    summary = train_sparse(config)
    losses = summary["losses_m"]
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    print(f"sparse loss {first:.3f} m -> {last:.3f} m in 40 iterations, {summary['seconds_per_iteration']:.3f} s/it")
    assert last < 0.7 * first
    payload = load_checkpoint(summary["checkpoint"])
    assert payload["mode"] == "sparse" and payload["preset"] == "cpu-small-sparse"
    assert payload["iteration"] == 40 and payload["resolution"] == [HEIGHT, WIDTH]
    assert payload["detector"]["max_keypoints"] == 128 and payload["detector"]["nms_radius_px"] == 2
    _, samples = load_sparse_cache(cache)
    points = np.concatenate([s.points_world_m for s in samples])
    points = points[np.all(np.isfinite(points), axis=1)]
    assert payload["training_data"]["keypoints_with_point"] == len(points)
    assert np.allclose(payload["scene_centre_xyz_m"], points.mean(axis=0, dtype=np.float64), atol=1e-5)
    log = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert len(log) == 40 and log[-1]["iteration"] == 40


def test_sparse_resume_matches_an_uninterrupted_run(cache, tmp_path):
    common = dict(cache=str(cache), iterations=6, batch_size=2, precision="fp32", progress=False, threads=1)
    straight = train_sparse(SparseTrainConfig(out_dir=str(tmp_path / "a"), **common))
    train_sparse(SparseTrainConfig(out_dir=str(tmp_path / "b"), stop_at=3, **common))
    assert load_checkpoint(tmp_path / "b" / "checkpoint.pt")["iteration"] == 3
    resumed = train_sparse(SparseTrainConfig(out_dir=str(tmp_path / "b"), resume=True, **common))
    assert resumed["iterations"] == 6 and len(resumed["losses_m"]) == 3
    assert resumed["losses_m"] == pytest.approx(straight["losses_m"][3:], rel=1e-5)
    a = load_checkpoint(tmp_path / "a" / "checkpoint.pt")["model"]
    b = load_checkpoint(tmp_path / "b" / "checkpoint.pt")["model"]
    assert max((a[k] - b[k]).abs().max().item() for k in a) < 1e-6
    with pytest.raises(CheckpointError, match="asked for sparse sparse"):
        train_sparse(SparseTrainConfig(out_dir=str(tmp_path / "b"), resume=True, preset="sparse", **common))


def test_cli_sparse_train_export_evaluate(cache, redkitchen_or_skip, tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "--cache", str(cache), "--out", str(run), "--iterations", "3", "--batch-size", "2"]
    assert main([*argv, "--workers", "0", "--threads", "1"]) == 0
    assert "sparse" in capsys.readouterr().out
    model = tmp_path / "sparse.onnx"
    assert main(["export", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(model)]) == 0
    assert "parity" in capsys.readouterr().out
    contract = read_contract(model)
    assert contract["mode"] == "sparse" and contract["architecture"]["preset"] == "cpu-small-sparse"
    assert contract["training"]["frames"] == 4 and contract["training"]["iterations"] == 3
    assert contract["input"]["height"] == HEIGHT and contract["detector"]["max_keypoints"] == 128
    out = tmp_path / "eval.json"
    dataset = ["--dataset", str(redkitchen_or_skip), "--frames", "60,61"]
    assert main(["evaluate", "--model", str(model), *dataset, "--json", str(out), "--threads", "1"]) == 0
    report = json.loads(out.read_text())
    assert report["mode"] == "sparse" and report["summary"]["frames"] == 2 and len(report["frames"]) == 2
    assert report["solver"]["threshold_px"] == pytest.approx(12 * WIDTH / 640)
    assert all(f["keypoints"] > 0 for f in report["frames"])
    for key in ("frames", "localized", "median_translation_cm", "median_rotation_deg", "pct_5cm_5deg"):
        assert key in report["summary"]
    # The accuracy goes into the sparse contract as into the dense one.
    argv = ["export", "--checkpoint", str(run / "checkpoint.pt"), "--out", str(model), "--accuracy", str(out)]
    assert main(argv) == 0
    assert read_contract(model)["accuracy"]["frames"] == 2
    capsys.readouterr()
