"""Dataset readers for the three layouts, and the clear errors for bad input (also through the CLI)."""

import os
import shutil

import numpy as np
import pytest
from PIL import Image

from ascore_train.cli import main
from ascore_train.data import (
    SEVEN_SCENES_COLOR_FROM_DEPTH,
    load_color_depth_m,
    open_dataset,
    read_gray_image,
    select_frames,
)
from ascore_train.errors import DatasetError


def test_seven_scenes_layout_and_splits(stairs):
    everything = open_dataset(stairs)
    assert everything.layout == "7scenes" and len(everything.frames) == 12
    train = open_dataset(stairs, split="train")
    test = open_dataset(stairs, split="test")
    assert sorted({f.name.split("/")[0] for f in train.frames}) == ["seq-02", "seq-03"]
    assert sorted({f.name.split("/")[0] for f in test.frames}) == ["seq-01", "seq-04"]
    frame = test.frames[0]
    assert frame.name == "seq-01/frame-000000"
    assert frame.intrinsics.fx == 525 and frame.depth_intrinsics.fx == 585
    # pose.txt of seq-01 frame 0, in the original tab-separated scientific format
    assert frame.world_from_camera[0, 3] == pytest.approx(-1.4903377)
    assert load_color_depth_m(frame).shape == (480, 640)


def test_flat_layout(redkitchen):
    dataset = open_dataset(redkitchen)
    assert dataset.layout == "flat" and len(dataset.frames) == 500
    assert dataset.frames[0].depth_intrinsics.fx == 585  # from depth-camera-intrinsics.txt
    chosen = select_frames(dataset, "0-9,frame-000200")
    assert [f.index for f in chosen.frames] == [*range(10), 200]
    with pytest.raises(DatasetError, match="not in"):
        select_frames(dataset, "frame-000150")
    # Regression: a list longer than a file name may be (every 2nd of 300 frames) was taken for a path.
    every_second = ",".join(str(i) for i in range(0, 900, 2))
    assert len(select_frames(dataset, every_second).frames) == 250


def test_dsacstar_layout(tmp_path, redkitchen):
    # Registered depth in DSAC*/ACE layout; the colour image and depth here are symlinks to shared frames.
    source = redkitchen / "frames"
    for split, indices in (("train", [0, 1, 2]), ("test", [400])):
        folder = tmp_path / split
        for sub in ("rgb", "depth", "poses", "calibration"):
            (folder / sub).mkdir(parents=True)
        for i in indices:
            key = f"seq-01-frame-{i:06d}"
            os.symlink(source / f"frame-{i:06d}.color.jpg", folder / "rgb" / f"{key}.color.jpg")
            os.symlink(source / f"frame-{i:06d}.depth.png", folder / "depth" / f"{key}.depth.png")
            os.symlink(source / f"frame-{i:06d}.pose.txt", folder / "poses" / f"{key}.pose.txt")
            (folder / "calibration" / f"{key}.calibration.txt").write_text("525.0\n")
    dataset = open_dataset(tmp_path, split="train")
    assert dataset.layout == "dsacstar" and [f.name for f in dataset.frames][0] == "train/seq-01-frame-000000"
    frame = dataset.frames[0]
    assert (frame.intrinsics.fx, frame.intrinsics.cx, frame.intrinsics.cy) == (525.0, 320.0, 240.0)
    assert frame.depth_intrinsics is None  # already registered in this layout
    assert load_color_depth_m(frame).shape == (480, 640)
    assert len(open_dataset(tmp_path).frames) == 4
    (tmp_path / "test" / "calibration" / "seq-01-frame-000400.calibration.txt").write_text("1 2\n")
    with pytest.raises(DatasetError, match="calibration must be"):
        open_dataset(tmp_path, split="test")


@pytest.fixture
def small_flat(tmp_path, redkitchen):
    folder = tmp_path / "flat"
    folder.mkdir()
    for i in range(3):
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            # copyfile, not copy: shared/ is read-only and its permission bits must not come along
            shutil.copyfile(redkitchen / "frames" / f"frame-{i:06d}.{suffix}", folder / f"frame-{i:06d}.{suffix}")
    return folder


def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="not a dataset folder"):
        open_dataset(tmp_path)


def test_missing_split_sequence(tmp_path, stairs):
    for source in stairs.rglob("*"):
        if source.is_file():
            target = tmp_path / "stairs" / source.relative_to(stairs)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
    shutil.rmtree(tmp_path / "stairs" / "seq-04")
    with pytest.raises(DatasetError, match="seq-04: sequence folder"):
        open_dataset(tmp_path / "stairs", split="test")


def test_mismatched_counts(small_flat):
    (small_flat / "frame-000002.pose.txt").unlink()
    with pytest.raises(DatasetError, match="3 colour images but 2 poses.*frame-000002"):
        open_dataset(small_flat)


def test_unreadable_image(small_flat):
    (small_flat / "frame-000001.color.jpg").write_bytes(b"not a jpeg at all")
    frame = open_dataset(small_flat).frames[1]
    with pytest.raises(DatasetError, match="frame-000001.color.jpg: cannot read image"):
        read_gray_image(frame.color_path, expected=frame.intrinsics)


def test_wrong_image_size(small_flat):
    Image.new("RGB", (320, 240)).save(small_flat / "frame-000001.color.jpg")
    frame = open_dataset(small_flat).frames[1]
    with pytest.raises(DatasetError, match="image is 320x240"):
        read_gray_image(frame.color_path, expected=frame.intrinsics)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0 0 0 0\n0 0 0 0\n0 0 0 0\n0 0 0 1\n", "not invertible"),
        ("1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n", "not a rigid motion"),
        ("1 0 0\n0 1 0\n0 0 1\n", "4x4"),
        ("1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "non-finite"),
        ("one two\n", "cannot read pose"),
    ],
)
def test_bad_poses(small_flat, text, message):
    (small_flat / "frame-000001.pose.txt").write_text(text)
    with pytest.raises(DatasetError, match=message):
        open_dataset(small_flat)


def test_depth_of_the_wrong_size(small_flat):
    Image.fromarray(np.zeros((240, 320), dtype=np.uint16)).save(small_flat / "frame-000002.depth.png")
    frame = open_dataset(small_flat).frames[2]
    with pytest.raises(DatasetError, match="depth is 320x240, expected 640x480"):
        load_color_depth_m(frame)


def test_cli_prints_errors_without_traceback(tmp_path, small_flat, capsys):
    assert main(["prepare", "--dataset", str(tmp_path / "missing"), "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ascore-train: error: ") and "does not exist" in err and "Traceback" not in err
    Image.fromarray(np.zeros((240, 320), dtype=np.uint16)).save(small_flat / "frame-000002.depth.png")
    code = main(
        ["prepare", "--dataset", str(small_flat), "--cache", str(tmp_path / "c"), "--height", "48", "--width", "64"]
    )
    err = capsys.readouterr().err
    assert code == 2 and "depth is 320x240" in err and "Traceback" not in err


def test_poses_can_be_read_as_the_depth_camera(small_flat):
    as_color = open_dataset(small_flat).frames[0].world_from_camera
    as_depth = open_dataset(small_flat, poses_are_depth_camera=True).frames[0].world_from_camera
    assert np.allclose(as_depth, as_color @ np.linalg.inv(SEVEN_SCENES_COLOR_FROM_DEPTH))
    shift_cm = np.linalg.norm(as_depth[:3, 3] - as_color[:3, 3]) * 100
    assert 2.4 < shift_cm < 2.8  # the extrinsic's 2.56 cm baseline
