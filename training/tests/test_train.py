"""Training on real frames: the loss falls in a short run; a resumed run equals an uninterrupted one."""

import hashlib
import json

import numpy as np
import pytest
import torch

from ascore_train.data import open_dataset, select_frames
from ascore_train.targets import load_cache, prepare_cache
from ascore_train.train import (
    TrainConfig,
    _autocast,
    config_summary,
    coordinate_loss,
    load_checkpoint,
    reprojection_loss,
    train,
)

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


def _camera_batch(points_n3):
    """One frame seen by a camera at the origin (world = camera axes), f = 100, principal point (12, 8), 3 x 4 cells;
    targets are the points on the cell centres' rays at depth 2 m."""
    k = np.array([[100.0, 0.0, 12.0], [0.0, 100.0, 8.0], [0.0, 0.0, 1.0]])
    rows, cols = np.meshgrid(np.arange(2), np.arange(3), indexing="ij")
    u, v = cols * 8 + 4.0, rows * 8 + 4.0
    target = np.stack([(u - 12.0) / 100.0 * 2.0, (v - 8.0) / 100.0 * 2.0, np.full(u.shape, 2.0)])
    projection = k @ np.eye(4)[:3]
    as_tensor = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)[None]  # noqa: E731
    pred = as_tensor(target).clone() if points_n3 is None else as_tensor(points_n3.T.reshape(3, 2, 3))
    return pred, as_tensor(target), torch.ones(1, 2, 3, dtype=torch.bool), as_tensor(projection)


def test_reprojection_loss_and_its_validity_rules():
    pred, target, valid, projection = _camera_batch(None)
    loss, errors, used = reprojection_loss(pred, target, valid, projection)
    assert loss.item() == pytest.approx(0.0, abs=1e-6) and bool(used.all())
    cells = target[0].reshape(3, -1).T.clone()
    # Cell 0 slides 5 cm along its own ray: no reprojection error (the 3D error is 5 cm but under the tolerance).
    ray = cells[0] / torch.linalg.vector_norm(cells[0])
    cells[0] += 0.05 * ray
    # Cell 1 moves 2 cm sideways at 2 m: 1 px at f = 100.
    cells[1, 0] += 0.02
    # Cell 2 is 0.3 m from its target (over the 0.1 m tolerance): its 3D error counts.
    cells[2, 1] += 0.3
    # Cell 3 sits 0.05 m in front of the camera (closer than 0.1 m): 3D error.
    cells[3] = torch.tensor([cells[3, 0] / 40.0, cells[3, 1] / 40.0, 0.05])
    # Cell 4 is behind the camera: 3D error.
    cells[4, 2] = -2.0
    pred = cells.T.reshape(1, 3, 2, 3)
    loss, errors, used = reprojection_loss(pred, target, valid, projection)
    assert used.tolist() == [True, True, False, False, False, True]
    expected_3d = torch.linalg.vector_norm(cells - target[0].reshape(3, -1).T, dim=1)
    expected = (0.0 + 1.0 + expected_3d[2] + expected_3d[3] + expected_3d[4] + 0.0) / 6
    assert loss.item() == pytest.approx(expected.item(), rel=1e-4)
    assert errors.tolist() == pytest.approx(expected_3d.tolist(), abs=1e-6)
    # Over the hard clamp (1000 px) the 3D error counts; between the soft clamp (100 px) and it, sqrt(e * 100).
    pred, target, valid, projection = _camera_batch(None)
    kwargs = dict(tolerance_m=10.0)
    pred[0, 0, 0, 0] += 1.0  # 1 m sideways at 2 m: 50 px, under the soft clamp
    pred[0, 0, 0, 1] += 6.0  # 300 px: soft-clamped to sqrt(300 * 100)
    pred[0, 0, 0, 2] += 30.0  # 1500 px: over the hard clamp, 3D error 30 m
    loss, _, used = reprojection_loss(pred, target, valid, projection, **kwargs)
    assert used.tolist() == [True, True, False, True, True, True]
    expected = (50.0 + (300.0 * 100.0) ** 0.5 + 30.0) / 6
    assert loss.item() == pytest.approx(expected, rel=1e-3)


def test_reprojection_phase_fine_tune_and_bias_check(cache, tmp_path):
    common = dict(cache=str(cache), preset="cpu-small", batch_size=2, workers=0, progress=False, checkpoint_every=0)
    train(TrainConfig(out_dir=str(tmp_path / "a"), iterations=3, bias_check=False, **common))
    summary = train(
        TrainConfig(
            out_dir=str(tmp_path / "b"),
            iterations=4,
            reprojection_from=2,
            init_from=str(tmp_path / "a" / "checkpoint.pt"),
            **common,
        )
    )
    assert summary["iterations"] == 4 and all(np.isfinite(summary["losses_m"]))
    a = load_checkpoint(tmp_path / "a" / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert torch.equal(a["model"]["scene_centre_xyz_m"], b["model"]["scene_centre_xyz_m"])  # kept from init_from
    check = summary["bias_check"]["summary"]
    assert check["frames"] == 4 and check["overall_scale"] is not None
    assert json.loads((tmp_path / "b" / "bias_check.json").read_text())["summary"]["frames"] == 4


def test_augment_probability_leaves_a_share_of_samples_as_they_are(cache):
    from ascore_train.augment import AugmentConfig
    from ascore_train.train import TrainingSamples

    _, samples = load_cache(cache)
    keys = [(i % len(samples), 1000 + i) for i in range(40)]
    plain = TrainingSamples(samples, None)
    always = TrainingSamples(samples, AugmentConfig())
    half = TrainingSamples(samples, AugmentConfig(probability=0.5))
    never = TrainingSamples(samples, AugmentConfig(probability=0.0))
    same_as_plain = []
    for key in keys:
        expected = plain[key]
        assert all(torch.equal(a, b) for a, b in zip(never[key], expected, strict=True))
        warped = half[key]
        is_plain = all(torch.equal(a, b) for a, b in zip(warped, expected, strict=True))
        if not is_plain:  # a warped sample is exactly the one probability 1.0 gives for that key
            assert all(torch.equal(a, b) for a, b in zip(warped, always[key], strict=True))
        same_as_plain.append(is_plain)
    assert 10 <= sum(same_as_plain) <= 30


def test_a_fine_tune_of_a_scene_file_records_what_it_started_from(cache, tmp_path):
    """Regression (issue 21): a fine-tune's contract said only its own iterations and settings, so the demo fine-tuned
    from the shipped file would have read as a 2000-iteration model. It now names the run it continues (file name,
    not path), that run's iterations and settings, and the iterations in all."""
    from ascore_train.cli import main
    from ascore_train.contract import read_contract

    from .test_portable_contracts import looks_like_a_path_of_this_machine, strings

    common = dict(cache=str(cache), preset="cpu-small", batch_size=2, workers=0, progress=False, precision="fp32")
    common["bias_check"] = False
    train(TrainConfig(out_dir=str(tmp_path / "a"), iterations=3, checkpoint_every=0, **common))
    scene = tmp_path / "scene.onnx"
    assert main(["export", "--checkpoint", str(tmp_path / "a" / "checkpoint.pt"), "--out", str(scene)]) == 0
    recovered = tmp_path / "recovered" / "checkpoint.pt"
    assert main(["recover", "--model", str(scene), "--out", str(recovered)]) == 0
    fine_tune = dict(lr=3e-5, augment_probability=0.0, init_from=str(recovered), checkpoint_every=0, **common)
    train(TrainConfig(out_dir=str(tmp_path / "b"), iterations=4, stop_at=2, **fine_tune))
    train(TrainConfig(out_dir=str(tmp_path / "b"), iterations=4, resume=True, **fine_tune))  # kept on resume
    out = tmp_path / "fine-tuned.onnx"
    assert main(["export", "--checkpoint", str(tmp_path / "b" / "checkpoint.pt"), "--out", str(out)]) == 0
    training = read_contract(out)["training"]
    assert training["iterations"] == 4 and training["total_iterations"] == 7
    assert training["config"]["lr"] == 3e-5 and training["config"]["augment_probability"] == 0.0
    source = training["init_from"]
    assert source["checkpoint"] == "checkpoint.pt" and source["recovered_from"] == "scene.onnx"
    assert source["recovered_from_sha256"] == hashlib.sha256(scene.read_bytes()).hexdigest()
    assert source["iterations"] == 3 and source["init_from"] is None
    assert source["config"]["lr"] == 1e-4 and source["config"]["augment_probability"] == 0.5
    assert source["training_data"]["dataset"]["name"] == "7scenes-redkitchen"
    assert [s for s in strings(training) if looks_like_a_path_of_this_machine(s)] == []
    # A run from scratch has neither field; a checkpoint from before --augment-probability warped every sample.
    assert "init_from" not in read_contract(scene)["training"]
    assert config_summary({"augment": True, "lr": 1e-4})["augment_probability"] == 1.0
    assert config_summary({"augment": False})["augment_probability"] == 0.0


def test_cpu_autocast_is_bf16_only_where_the_cpu_runs_bf16_natively():
    """Regression (2026-12-17): bf16 autocast on an AVX2-only CPU is emulated, 12x slower than fp32 (4.1 s per
    frozen-head step instead of 0.34 s), which left CI's time-budgeted test scene at 36 cm."""
    native = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    dtype, needs_scaler = _autocast(torch.device("cpu"), "auto")
    assert dtype is (torch.bfloat16 if native else None) and not needs_scaler
    assert _autocast(torch.device("cpu"), "fp32") == (None, False)


def test_unwarped_tail_is_a_phase_of_the_run(cache, tmp_path, monkeypatch):
    """Issue 21: the fine-tune that removed the demo's scale bias (unwarped frames, a fresh optimiser, lr 3e-5) as the
    last phase of one run: its learning rates, which samples are warped, and a resume inside the tail."""
    import ascore_train.train as train_module
    from ascore_train.train import lr_for, scaled_lr_at

    schedule = lr_for(TrainConfig(cache="", out_dir="", iterations=12, unwarped_tail=4, lr=1e-4, tail_lr=3e-5))
    assert [schedule(i) for i in (0, 7)] == [1e-4, scaled_lr_at(7, 8, 1e-4)]
    assert [schedule(i) for i in (8, 11)] == [3e-5, scaled_lr_at(3, 4, 3e-5)]
    assert lr_for(TrainConfig(cache="", out_dir="", iterations=12))(11) == scaled_lr_at(11, 12, 1e-4)

    warps = []
    real_augment = train_module.augment_sample
    monkeypatch.setattr(train_module, "augment_sample", lambda *a, **k: warps.append(1) or real_augment(*a, **k))
    common = dict(cache=str(cache), preset="cpu-small", batch_size=2, workers=0, progress=False, precision="fp32")
    common.update(bias_check=False, augment_probability=1.0, unwarped_tail=3, iterations=5, checkpoint_every=0)
    whole = train(TrainConfig(out_dir=str(tmp_path / "whole"), **common))
    assert len(warps) == 2 * 2  # batch 2, warped in iterations 0 and 1 only
    train(TrainConfig(out_dir=str(tmp_path / "parts"), stop_at=3, **common))
    train(TrainConfig(out_dir=str(tmp_path / "parts"), resume=True, **common))
    a = load_checkpoint(whole["checkpoint"])["model"]
    b = load_checkpoint(tmp_path / "parts" / "checkpoint.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    recorded = config_summary(load_checkpoint(whole["checkpoint"])["config"])
    assert recorded["unwarped_tail"] == 3 and recorded["tail_lr"] == 3e-5
    assert "unwarped_tail" not in config_summary({"augment": True, "unwarped_tail": 0})
    with pytest.raises(Exception, match="unwarped tail"):
        train(TrainConfig(out_dir=str(tmp_path / "bad"), **{**common, "unwarped_tail": 5}))


def test_a_wall_clock_budget_ends_the_run_and_is_recorded(cache, tmp_path):
    """--minutes (issue 12's GPU script trains for a fixed wall-clock budget): the loop stops once the budget is
    spent, its schedule runs over the budget, and what counts iterations is refused beside it."""
    common = dict(cache=str(cache), preset="cpu-small", batch_size=2, workers=0, progress=False, precision="fp32")
    common.update(bias_check=False, checkpoint_every=0, threads=1)
    summary = train(TrainConfig(out_dir=str(tmp_path / "budget"), minutes=0.05, **common))
    assert 3 <= summary["iterations"] and 3.0 <= summary["seconds"] < 3.0 + 10 * summary["seconds_per_iteration"]
    payload = load_checkpoint(summary["checkpoint"])
    assert payload["iteration"] == summary["iterations"] and config_summary(payload["config"])["minutes"] == 0.05
    log = [json.loads(line) for line in (tmp_path / "budget" / "train_log.jsonl").read_text().splitlines()]
    assert log[0]["lr"] == 1e-4 and log[-1]["lr"] < 1e-4  # the schedule's halvings, over the budget
    for bad in (dict(minutes=0.0), dict(minutes=1.0, stop_at=3), dict(minutes=1.0, unwarped_tail=2)):
        with pytest.raises(Exception, match="--minutes"):
            train(TrainConfig(out_dir=str(tmp_path / "bad"), **{**common, **bad}))
