"""Regression on a frozen encoder (issue 12): the hold-out split, the feature bank, the time budget, and the map
command from frames to a checked scene file, with the refusals that must leave nothing written."""

import json

import numpy as np
import pytest
import torch

from ascore_train.augment import AugmentConfig
from ascore_train.cli import main
from ascore_train.contract import read_contract
from ascore_train.data import open_dataset, select_frames
from ascore_train.errors import DatasetError
from ascore_train.export import image_tensor
from ascore_train.frozen.features import BudgetError, build_feature_bank
from ascore_train.frozen.mapping import RegressionSettings, holdout_split, map_regression_scene
from ascore_train.frozen.net import CellHead, FrozenEncoderNet, get_head_preset
from ascore_train.frozen.train import HeadTrainConfig, train_head
from ascore_train.lookup.encoder import AlikeCells, EncoderError, load_alike
from ascore_train.targets import prepare_frame
from ascore_train.train import budget_lr

from .conftest import shared_root

ALIKE = shared_root() / "pretrained" / "alike"


def _indices(dataset):
    return [f.index for f in dataset.frames]


def test_auto_holdout_keeps_whole_blocks_between_mapping_and_held_out_frames(redkitchen):
    dataset = open_dataset(redkitchen)
    mapping, held = holdout_split(dataset, "auto", gap=20)
    # The shared frames are numbered 0-99, 200-299, ..., 800-899: five runs of 100, the last 20 of each held out
    # and the 20 before them not mapped (the lookup scene's mapping frames and the demo's held-out blocks' ends).
    assert _indices(held) == [i for r in range(5) for i in range(200 * r + 80, 200 * r + 100)]
    assert _indices(mapping) == [i for r in range(5) for i in range(200 * r, 200 * r + 60)]
    # The gap counts frame numbers, so a selection with holes keeps its frames on the far side of one (by
    # position, 200-239 would sit right after 60-99 and be dropped).
    selection = select_frames(dataset, "0-39,60-99,200-239")
    mapping, held = holdout_split(selection, "60-99", gap=20)
    assert _indices(held) == list(range(60, 100))
    assert _indices(mapping) == list(range(0, 40)) + list(range(200, 240))
    mapping, held = holdout_split(dataset, "none", gap=20)
    assert held is None and len(mapping.frames) == 500


def test_a_capture_too_small_for_the_holdout_is_refused(redkitchen):
    with pytest.raises(DatasetError, match="12 frames leave 0 to map and 2 to hold out"):
        holdout_split(select_frames(open_dataset(redkitchen), "0-11"), "auto", gap=20)


@pytest.fixture(scope="module")
def samples(redkitchen):
    return [prepare_frame(f, 64, 96) for f in select_frames(open_dataset(redkitchen), "0,10,20").frames]


def test_the_bank_holds_the_plain_frame_and_reproducible_warps(samples):
    encoder = AlikeCells(load_alike(ALIKE / "alike-t.pth"), 64, 96)
    bank = build_feature_bank(encoder, samples, draws=3, augment=AugmentConfig(), seed=0)
    assert bank.entries == 9 and bank.grid_hw == (8, 12) and bank.features_enc.shape == (9, 96, encoder.dim)
    with torch.no_grad():
        plain = encoder(image_tensor(samples[1].image_hw))[0].flatten(1)
    assert (bank.features_enc[3].float().T - plain).abs().max() < 2e-3  # stored as float16
    assert torch.equal(bank.coords_e3n[3], torch.from_numpy(samples[1].coords_3hw).flatten(1))
    assert not torch.equal(bank.coords_e3n[4], bank.coords_e3n[3])  # draw 1 is a warp
    again = build_feature_bank(encoder, samples, draws=3, augment=AugmentConfig(), seed=0)
    assert torch.equal(again.features_enc, bank.features_enc) and torch.equal(again.valid_en, bank.valid_en)
    # The centre is the mean over the plain draws only.
    plain_n3 = np.concatenate([s.coords_3hw.reshape(3, -1).T[s.valid_hw.reshape(-1)] for s in samples])
    assert np.allclose(bank.scene_centre_xyz_m(), plain_n3.mean(axis=0), atol=1e-5)


def test_budgets_that_cannot_pay_for_one_pass_are_refused(samples):
    encoder = AlikeCells(load_alike(ALIKE / "alike-t.pth"), 64, 96)
    with pytest.raises(BudgetError, match="more than the budget"):
        build_feature_bank(encoder, samples * 4, draws=4, augment=AugmentConfig(), seed=0, budget_s=1e-3)
    bank = build_feature_bank(encoder, samples, draws=2, augment=AugmentConfig(), seed=0)
    head = CellHead(encoder.dim, get_head_preset("mlp"))
    with pytest.raises(BudgetError, match="less than one pass"):
        train_head(head, bank, HeadTrainConfig(seconds=1e-3, batch_size=1))


def test_a_fixed_step_count_trains_the_same_head_twice_and_refuses_less_than_one_pass(samples, capsys):
    encoder = AlikeCells(load_alike(ALIKE / "alike-t.pth"), 64, 96)
    bank = build_feature_bank(encoder, samples, draws=2, augment=AugmentConfig(), seed=0)

    def trained(iterations: int) -> tuple[CellHead, int]:
        torch.manual_seed(0)
        head = CellHead(encoder.dim, get_head_preset("mlp"))
        head.scene_centre_xyz_m.copy_(torch.from_numpy(bank.scene_centre_xyz_m()).float())
        config = HeadTrainConfig(seconds=None, iterations=iterations, batch_size=1)
        return head, train_head(head, bank, config).iterations

    (a, steps), (b, _) = trained(7), trained(7)
    assert steps == 7
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))
    with pytest.raises(BudgetError, match="5 steps shows the head 5 of the 6 bank entries"):
        trained(5)
    argv = ["map", "--dataset", "x", "--encoder", "e.pth", "--out", "o.onnx", "--minutes", "1", "--iterations", "9"]
    assert main(argv) == 2
    assert "--minutes and --iterations are two ways to say how long to train: give one" in capsys.readouterr().err


def test_the_schedule_follows_the_spent_share_of_the_budget():
    assert budget_lr(0.0, 60.0, 1e-3) == 1e-3
    assert budget_lr(19.9, 60.0, 1e-3) == 1e-3
    assert budget_lr(20.1, 60.0, 1e-3) == 5e-4
    assert budget_lr(59.9, 60.0, 1e-3) == pytest.approx(6.25e-5)


def test_a_time_budget_ends_the_training_once_spent(samples):
    encoder = AlikeCells(load_alike(ALIKE / "alike-t.pth"), 64, 96)
    bank = build_feature_bank(encoder, samples, draws=1, augment=AugmentConfig(), seed=0)
    head = CellHead(encoder.dim, get_head_preset("mlp"))
    head.scene_centre_xyz_m.copy_(torch.from_numpy(bank.scene_centre_xyz_m()).float())
    # One step shows the whole bank (batch = entries), so the one-pass check cannot refuse on a slow machine.
    result = train_head(head, bank, HeadTrainConfig(seconds=2.0, batch_size=bank.entries, lr=1e-3))
    assert result.iterations >= 1 and result.seconds >= 2.0


def test_a_trained_head_fits_its_bank_and_the_net_runs_the_encoder_inside(samples):
    encoder = AlikeCells(load_alike(ALIKE / "alike-t.pth"), 64, 96)
    bank = build_feature_bank(encoder, samples, draws=1, augment=AugmentConfig(), seed=0)
    head = CellHead(encoder.dim, get_head_preset("mlp"))
    head.scene_centre_xyz_m.copy_(torch.from_numpy(bank.scene_centre_xyz_m()).float())
    start = head.forward_cells(bank.features_enc.transpose(1, 2).float()).detach()
    # A step count, not a time budget: how far a budget gets depends on the machine and what else runs on it (this
    # asserted 10 steps in 8 s and failed beside another job's threads).
    result = train_head(head, bank, HeadTrainConfig(seconds=None, iterations=60, batch_size=3, lr=1e-3))
    error = lambda pred: torch.linalg.vector_norm(pred - bank.coords_e3n, dim=1)[bank.valid_en].median()  # noqa: E731
    with torch.no_grad():
        fitted = head.forward_cells(bank.features_enc.transpose(1, 2).float())
    assert result.iterations == 60
    assert error(fitted) < 0.5 * error(start)
    net = FrozenEncoderNet(encoder, head).eval()
    with torch.no_grad():
        coords = net(image_tensor(samples[0].image_hw))
    assert coords.shape == (1, 3, 8, 12)
    assert torch.allclose(coords.flatten(2)[0], fitted[0], atol=2e-2)  # the bank is float16


def _nothing_written(folder):
    return [p.name for p in folder.iterdir()] == []


def test_map_writes_a_checked_scene_with_its_held_out_accuracy(redkitchen, tmp_path, capsys):
    out = tmp_path / "scene.onnx"
    argv = ["map", "--dataset", str(redkitchen), "--frames", "0-59", "--holdout", "30-39", "--holdout-gap", "5"]
    argv += ["--encoder", str(ALIKE / "alike-t.pth"), "--out", str(out), "--height", "64", "--width", "96"]
    argv += ["--minutes", "0.75", "--draws", "2", "--min-accuracy", "0", "--json", str(tmp_path / "eval.json")]
    assert main(argv) == 0
    printed = capsys.readouterr()
    assert "held out (10 frames, held-out frames of this run): median" in printed.out
    assert "map: encoded 40/40 frames" in printed.err and "map: train" in printed.err
    contract = read_contract(out)
    assert contract["mode"] == "dense" and contract["method"] == "regression"
    assert contract["architecture"]["encoder"]["name"] == "ALIKE-t"
    assert contract["architecture"]["encoder"]["licence"] == "BSD-3-Clause"
    assert contract["architecture"]["head"]["name"] == "mlp"
    # Draws fall below --draws when the bank would take more than a third of the budget (a loaded machine).
    assert contract["training"]["frames"] == 40 and contract["training"]["draws"] in (1, 2)
    assert contract["training"]["holdout"] == {"spec": "30-39", "gap": 5, "frames": 10}
    # The mapping frames' cameras, not the held-out ones: 40 positions, none of frames 30-39.
    held_out = {
        tuple(round(float(c), 3) for c in f.world_from_camera[:3, 3])
        for f in select_frames(open_dataset(redkitchen), "30-39").frames
    }
    positions = contract["mapping_cameras"]["positions"]
    assert len(positions) == 40 and not held_out & {tuple(p) for p in positions}
    report = json.loads((tmp_path / "eval.json").read_text())
    assert contract["accuracy"]["pct_10cm_5deg"] == report["summary"]["pct_10cm_5deg"]
    assert "/" not in json.dumps(contract["training"]["dataset"])


def test_a_scene_under_the_minimum_accuracy_is_not_written(redkitchen, tmp_path):
    dataset = select_frames(open_dataset(redkitchen), "0-39")
    settings = RegressionSettings(height=64, width=96, minutes=0.5, draws=1, holdout="30-39", holdout_gap=5)
    settings.min_pct_10cm_5deg = 101.0
    with pytest.raises(Exception, match=r"not written: .* under the minimum of 101 %"):
        map_regression_scene(dataset, ALIKE / "alike-t.pth", tmp_path / "s.onnx", settings)
    assert _nothing_written(tmp_path)


def test_bad_inputs_to_map_write_nothing(redkitchen, tmp_path):
    dataset = select_frames(open_dataset(redkitchen), "0-39")
    settings = RegressionSettings(height=64, width=96, minutes=0.2, holdout="30-39", holdout_gap=5)
    with pytest.raises(EncoderError, match="does not exist"):
        map_regression_scene(dataset, tmp_path / "missing.pth", tmp_path / "s.onnx", settings)
    corrupt = tmp_path / "enc" / "alike-n.pth"
    corrupt.parent.mkdir()
    corrupt.write_bytes((ALIKE / "alike-n.pth").read_bytes()[:5000])  # a truncated download
    with pytest.raises(EncoderError, match="cannot read as a PyTorch state dict"):
        map_regression_scene(dataset, corrupt, tmp_path / "s.onnx", settings)
    corrupt.unlink()
    corrupt.parent.rmdir()
    settings.minutes = 0.001
    with pytest.raises(BudgetError, match="more than the budget"):
        map_regression_scene(dataset, ALIKE / "alike-t.pth", tmp_path / "s.onnx", settings)
    settings.height = 60
    with pytest.raises(Exception, match="multiples of 8"):
        map_regression_scene(dataset, ALIKE / "alike-t.pth", tmp_path / "s.onnx", settings)
    assert _nothing_written(tmp_path)


def test_accuracy_of_a_development_run_goes_only_with_holdout_none(redkitchen, tmp_path, capsys):
    argv = ["map", "--dataset", str(redkitchen), "--frames", "0-39", "--encoder", str(ALIKE / "alike-t.pth")]
    argv += ["--out", str(tmp_path / "s.onnx"), "--accuracy", str(tmp_path / "dev.json")]
    assert main(argv) == 2
    assert "it goes with --holdout none" in capsys.readouterr().err
    assert main(argv + ["--holdout", "none"]) == 2  # no such file: one line, not a traceback
    assert "dev.json: not an evaluate JSON" in capsys.readouterr().err
    assert _nothing_written(tmp_path)
