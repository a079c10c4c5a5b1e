"""Training on real frames: the loss falls in a short run; a resumed run equals an uninterrupted one."""

import json

import numpy as np
import pytest
import torch

from ascore_train.data import open_dataset, select_frames
from ascore_train.targets import load_cache, prepare_cache
from ascore_train.train import TrainConfig, coordinate_loss, load_checkpoint, train

HEIGHT, WIDTH = 48, 64


@pytest.fixture(scope="module")
def cache(redkitchen, tmp_path_factory):
    dataset = select_frames(open_dataset(redkitchen), "0,20,40,60")
    return prepare_cache(dataset, tmp_path_factory.mktemp("cache"), HEIGHT, WIDTH, progress=False)


def test_loss_is_mean_l2_norm_over_valid_cells():
    pred = torch.zeros(1, 3, 1, 3)
    target = torch.tensor([[3.0, 0.0, 100.0], [4.0, 1.0, 100.0], [0.0, 0.0, 100.0]]).reshape(1, 3, 1, 3)
    valid = torch.tensor([[[True, True, False]]])
    loss, errors = coordinate_loss(pred, target, valid)
    assert loss.item() == pytest.approx((5.0 + 1.0) / 2)  # norms, not squared norms; the invalid cell ignored
    assert errors.tolist() == pytest.approx([5.0, 1.0])


def test_short_training_run_reduces_the_loss(cache, tmp_path):
    config = TrainConfig(
        cache=str(cache),
        out_dir=str(tmp_path / "run"),
        preset="cpu-small",
        iterations=40,
        batch_size=2,
        lr=1e-3,
        augment=False,
        workers=0,
        progress=False,
        checkpoint_every=0,
    )
    summary = train(config)
    losses = summary["losses_m"]
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    print(f"loss {first:.3f} m -> {last:.3f} m in 40 iterations, {summary['seconds_per_iteration']:.3f} s/it")
    assert last < 0.7 * first
    payload = load_checkpoint(summary["checkpoint"])
    assert payload["iteration"] == 40 and payload["resolution"] == [HEIGHT, WIDTH]
    centre = np.array(payload["scene_centre_xyz_m"])
    assert np.abs(centre).max() > 0.05  # the mean of RedKitchen coordinates is not the origin
    _, samples = load_cache(cache)
    all_valid_n3 = np.concatenate([s.coords_3hw[:, s.valid_hw].T for s in samples])
    assert np.allclose(centre, all_valid_n3.mean(axis=0, dtype=np.float64), atol=1e-5)
    assert torch.allclose(payload["model"]["scene_centre_xyz_m"], torch.tensor(centre, dtype=torch.float32))
    log = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert len(log) == 40 and log[-1]["iteration"] == 40


def test_resume_matches_an_uninterrupted_run(cache, tmp_path):
    common = dict(
        cache=str(cache), preset="cpu-small", iterations=6, batch_size=2, precision="fp32", workers=0, progress=False
    )
    straight = train(TrainConfig(out_dir=str(tmp_path / "a"), **common))
    train(TrainConfig(out_dir=str(tmp_path / "b"), stop_at=3, **common))
    assert load_checkpoint(tmp_path / "b" / "checkpoint.pt")["iteration"] == 3
    resumed = train(TrainConfig(out_dir=str(tmp_path / "b"), resume=True, **common))
    assert resumed["iterations"] == 6 and len(resumed["losses_m"]) == 3
    assert resumed["losses_m"] == pytest.approx(straight["losses_m"][3:], rel=1e-5)
    a = load_checkpoint(tmp_path / "a" / "checkpoint.pt")["model"]
    b = load_checkpoint(tmp_path / "b" / "checkpoint.pt")["model"]
    assert max((a[k] - b[k]).abs().max().item() for k in a) < 1e-6
