"""Lookup scenes (issue 22): the ALIKE encoder read from its state dict, the map, the exported graph, and the
refusals that must leave nothing written."""

import json
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ascore_train.cli import main
from ascore_train.contract import read_contract
from ascore_train.data import open_dataset, select_frames
from ascore_train.evaluate import evaluate
from ascore_train.lookup.build import MapError, fit_projection, keep_cells
from ascore_train.lookup.encoder import AlikeCells, EncoderError, bilinear_rows, load_alike
from ascore_train.lookup.export import LookupSettings, map_lookup_scene
from ascore_train.lookup.graph import quantise_descriptors

from .conftest import shared_root
from .helpers import write_frame

ALIKE = shared_root() / "pretrained" / "alike"


def _full_resolution_reference(encoder: AlikeCells, image_b1hw: torch.Tensor) -> torch.Tensor:
    """ALIKE's own dataflow: every level upsampled to full resolution, the head on the whole map, then the
    cell-centre pixels read out."""
    ph, pw = encoder.padded_hw
    rgb = F.pad(((image_b1hw + 1) / 2).expand(-1, 3, -1, -1), (0, pw - encoder.width, 0, ph - encoder.height))
    x1 = encoder.block1(rgb)
    x2 = encoder.block2(F.max_pool2d(x1, 2))
    x3 = encoder.block3(F.max_pool2d(x2, 4))
    x4 = encoder.block4(F.max_pool2d(x3, 4))
    levels = [F.relu(conv(x)) for conv, x in zip(encoder.reduce, (x1, x2, x3, x4), strict=True)]
    up = [levels[0]] + [F.interpolate(x, size=(ph, pw), mode="bilinear", align_corners=True) for x in levels[1:]]
    x = torch.cat(up, dim=1)
    if encoder.head_hidden is not None:
        x = F.relu(encoder.head_hidden(x))
    full = F.normalize(encoder.head(x)[:, : encoder.dim], dim=1)
    return full[:, :, 4 : encoder.height : 8, 4 : encoder.width : 8]


@pytest.mark.parametrize("size", ["t", "n", "l"])
def test_cell_descriptors_equal_alikes_full_resolution_map_at_the_cell_centres(size):
    encoder = AlikeCells(load_alike(ALIKE / f"alike-{size}.pth"), 72, 104)  # not multiples of 32: padding
    image_b1hw = torch.rand(1, 1, 72, 104) * 2 - 1
    with torch.no_grad():
        ours = encoder(image_b1hw)
        reference = _full_resolution_reference(encoder, image_b1hw)
    assert ours.shape == (1, encoder.dim, 9, 13)
    assert (ours - reference).abs().max().item() < 1e-5
    assert torch.allclose(ours.norm(dim=1), torch.ones(1, 9, 13), atol=1e-5)


def test_encoder_stays_frozen_inside_a_module_in_training_mode():
    # Regression: torch.onnx.export put the wrapper back in training mode, and with it the batch norms, so the
    # parity check compared ONNX against batch statistics (2 m apart).
    encoder = AlikeCells(load_alike(ALIKE / "alike-n.pth"), 32, 32)
    wrapper = torch.nn.Sequential(encoder)
    wrapper.train()
    assert not encoder.training and not any(m.training for m in encoder.modules())


def test_bilinear_rows_match_align_corners_upsampling():
    level = torch.rand(1, 1, 5, 1)
    full = F.interpolate(level, size=(40, 1), mode="bilinear", align_corners=True)[0, 0, :, 0]
    centres = np.arange(5) * 8 + 4
    weights = torch.from_numpy(bilinear_rows(40, 5, centres))
    assert torch.allclose(weights @ level[0, 0, :, 0], full[centres], atol=1e-6)


def test_bad_encoder_files_are_refused(tmp_path):
    with pytest.raises(EncoderError, match="does not exist"):
        load_alike(tmp_path / "missing.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a state dict")
    with pytest.raises(EncoderError, match="cannot read"):
        load_alike(tmp_path / "junk.pth")
    state = load_alike(ALIKE / "alike-n.pth")
    broken = {k: v for k, v in state.items() if not k.startswith("block3.")}
    with pytest.raises(EncoderError, match="missing 'block3"):
        AlikeCells(broken, 32, 32)
    resized = dict(state, **{"conv2.weight": torch.zeros(32, 7, 1, 1)})
    with pytest.raises(EncoderError, match="do not fit"):
        AlikeCells(resized, 32, 32)


def test_projection_and_quantisation():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 16)) @ np.diag([8.0, 6.0, 4.0, 2.0] + [0.1] * 12)
    projection = fit_projection(x.astype(np.float32), 4)
    assert projection.shape == (16, 4)
    assert np.allclose(projection.T @ projection, np.eye(4), atol=1e-5)
    # The leading directions of this spread span the first four axes.
    assert np.linalg.norm(projection[:4], axis=0).min() > 0.999
    assert np.array_equal(fit_projection(x.astype(np.float32), 16), np.eye(16, dtype=np.float32))
    codes = quantise_descriptors(np.array([[1.0, -1.0, 0.5, 0.0]]))
    assert codes.dtype == np.int8 and codes.tolist() == [[127, -127, 64, 0]]


def test_kept_cells_are_valid_first_and_spread_over_the_frame():
    valid = np.zeros(20, dtype=bool)
    valid[[1, 3, 5, 7, 9, 11, 13, 15]] = True
    spread = keep_cells(valid, 4)
    assert spread.tolist() == [1, 5, 11, 15]  # evenly over the valid ones, both ends kept
    padded = keep_cells(valid, 10)
    assert valid[padded[:8]].all() and not valid[padded[8:]].any() and len(set(padded.tolist())) == 10


@pytest.fixture(scope="module")
def small_scene(redkitchen, tmp_path_factory):
    """A lookup scene of 12 RedKitchen frames at 120x160 (seconds to build)."""
    out = tmp_path_factory.mktemp("lookup") / "kitchen-lookup.onnx"
    dataset = select_frames(open_dataset(redkitchen), "0-11")
    settings = LookupSettings(height=120, width=160, retrieve_frames=4)
    contract, report = map_lookup_scene(dataset, ALIKE / "alike-n.pth", out, settings)
    assert report is None  # holdout "none": every frame maps
    return out, contract


def test_lookup_scene_is_a_dense_scene_that_localizes_its_frames(small_scene, redkitchen):
    out, contract = small_scene
    assert read_contract(out) == contract
    assert contract["mode"] == "dense" and contract["method"] == "lookup"
    assert contract["output"]["shape"] == [1, 3, 15, 20]
    encoder = contract["architecture"]["encoder"]
    assert encoder["name"] == "ALIKE-n" and encoder["licence"] == "BSD-3-Clause"
    assert "Redistribution and use in source and binary forms" in encoder["licence_text"]
    assert contract["map"]["frames"] == 12 and contract["map"]["cells_per_frame"] == 300
    assert contract["map"]["descriptor_dim"] == 64
    assert contract["training"]["dataset"]["name"] == "7scenes-redkitchen"
    assert "/" not in json.dumps(contract["training"]["dataset"])
    # Frames that are in the map localize to within the depth registration's error.
    report = evaluate(out, select_frames(open_dataset(redkitchen), "2,9"), threads=1, progress=False)
    assert report["summary"]["localized"] == 2
    assert all(f["translation_cm"] < 5 and f["rotation_deg"] < 2 for f in report["frames"])


def test_map_cli_writes_the_file_and_reports(redkitchen, tmp_path, capsys):
    out = tmp_path / "scene.onnx"
    argv = ["map", "--method", "lookup", "--dataset", str(redkitchen), "--frames", "0-3", "--split", "all"]
    argv += ["--encoder", str(ALIKE / "alike-t.pth"), "--out", str(out), "--height", "64", "--width", "96"]
    assert main(argv) == 0
    printed = capsys.readouterr()
    assert "4 frames (0 skipped without depth)" in printed.out and out.is_file()
    # Not a terminal: progress as lines, one per tenth (here every frame).
    assert "map: 4/4 frames\n" in printed.err
    contract = read_contract(out)
    assert contract["architecture"]["encoder"]["name"] == "ALIKE-t"
    # Where the mapped frames were taken, for the server's view from above: their pose files' camera centres.
    frames = select_frames(open_dataset(redkitchen), "0-3").frames
    centres = [[round(float(c), 3) for c in f.world_from_camera[:3, 3]] for f in frames]
    assert contract["mapping_cameras"]["positions"] == centres


def test_mapping_cameras_are_the_centres_evenly_thinned_with_the_mean_up(redkitchen, tmp_path, capsys):
    from ascore_train.contract import MAX_MAPPING_CAMERAS, mapping_cameras

    # Cameras on a line along x, each looking along +z with OpenCV's y axis pointing down the world's -y: up +y.
    poses = []
    for i in range(5000):
        pose = np.diag([1.0, -1.0, -1.0, 1.0])
        pose[:3, 3] = [i * 1e-3, 1.5, 0.0]
        poses.append(pose)
    cameras = mapping_cameras(poses)
    assert (cameras["frame"], cameras["units"], cameras["up"]) == ("world", "m", [0.0, 1.0, 0.0])
    assert len(cameras["positions"]) == MAX_MAPPING_CAMERAS
    assert cameras["positions"][0] == [0.0, 1.5, 0.0] and cameras["positions"][-1] == [4.999, 1.5, 0.0]
    # annotate writes the same into an existing file, in place; the graph is untouched.
    scene = tmp_path / "scene.onnx"
    argv = ["map", "--method", "lookup", "--dataset", str(redkitchen), "--frames", "0-1", "--split", "all"]
    argv += ["--encoder", str(ALIKE / "alike-t.pth"), "--out", str(scene), "--height", "64", "--width", "96"]
    assert main(argv) == 0
    contract = read_contract(scene)
    del contract["mapping_cameras"]
    from ascore_train.contract import write_contract

    write_contract(scene, contract)
    argv = ["annotate", "--model", str(scene), "--dataset", str(redkitchen), "--split", "all", "--frames", "5-7"]
    assert main(argv) == 0
    assert f"{scene}: 3 mapping camera positions" in capsys.readouterr().out
    frames = select_frames(open_dataset(redkitchen), "5-7").frames
    assert read_contract(scene)["mapping_cameras"] == mapping_cameras([f.world_from_camera for f in frames])
    assert {k: v for k, v in read_contract(scene).items() if k != "mapping_cameras"} == contract


def _assert_nothing_written(folder):
    assert [p.name for p in folder.iterdir()] == []


def test_frames_without_depth_are_refused_and_nothing_is_written(tmp_path):
    frames = tmp_path / "data"
    rng = np.random.default_rng(0)
    for i in range(3):
        gray = rng.integers(0, 255, size=(480, 640))
        write_frame(frames, f"frame-{i:06d}", gray, np.zeros((480, 640), np.uint16), np.eye(4))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    with pytest.raises(MapError, match="none of the 3 frames has 16 or more cells with valid depth"):
        map_lookup_scene(open_dataset(frames), ALIKE / "alike-t.pth", out_dir / "s.onnx", LookupSettings(64, 96))
    _assert_nothing_written(out_dir)


def test_a_map_over_the_size_limit_is_refused_before_encoding(redkitchen, tmp_path):
    dataset = select_frames(open_dataset(redkitchen), "0-99")
    settings = LookupSettings(max_file_mb=3.0)
    with pytest.raises(MapError, match=r"100 frames at 320x240 takes 4\.6 MB, over the limit of 3 MB; use at most 64"):
        map_lookup_scene(dataset, ALIKE / "alike-n.pth", tmp_path / "s.onnx", settings)
    _assert_nothing_written(tmp_path)


def test_an_encoder_without_its_licence_is_refused(redkitchen, tmp_path):
    copy = tmp_path / "enc" / "alike-t.pth"
    copy.parent.mkdir()
    shutil.copy(ALIKE / "alike-t.pth", copy)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    dataset = select_frames(open_dataset(redkitchen), "0-1")
    with pytest.raises(EncoderError, match="no LICENSE beside the encoder"):
        map_lookup_scene(dataset, copy, out_dir / "s.onnx", LookupSettings(64, 96))
    _assert_nothing_written(out_dir)
