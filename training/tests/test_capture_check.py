"""What the server's capture jobs run (issue 17): `ascore-train check` (no torch, exit 2 with the reason on a capture
that cannot be mapped) and `map --method lookup` with held-out frames, the accuracy gate and `--progress-jsonl`."""

import json
import shutil
import subprocess
import sys

import pytest

from ascore_train.cli import main
from ascore_train.contract import read_contract

from .conftest import shared_root

FRAMES = shared_root() / "data" / "7scenes-redkitchen" / "frames"
ALIKE_N = shared_root() / "pretrained" / "alike" / "alike-n.pth"


def _capture(folder, indices):
    folder.mkdir()
    for index in indices:
        for path in FRAMES.glob(f"frame-{index:06d}.*"):
            shutil.copy(path, folder / path.name)
    return folder


def test_check_summarises_a_capture_without_importing_torch(tmp_path):
    capture = _capture(tmp_path / "capture", range(0, 100, 2))
    report = tmp_path / "check.json"
    code = (
        "import sys; from ascore_train.cli import main; "
        f"rc = main(['check', '--dataset', {str(capture)!r}, '--holdout-gap', '2', '--json', {str(report)!r}]); "
        "assert 'torch' not in sys.modules, 'check imported torch'; sys.exit(rc)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
    summary = json.loads(report.read_text())
    assert summary | {"image_sizes": None} == {
        "layout": "flat",
        "method": "lookup",
        "frames": 50,
        "mapping_frames": 31,
        "heldout_frames": 10,
        "image_sizes": None,
    }
    assert summary["image_sizes"] == [[640, 480]]


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda c: (c / "frame-000004.pose.txt").unlink(), "without poses: frame-000004"),
        (lambda c: (c / "frame-000004.pose.txt").write_text("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"), "non-finite"),
        (lambda c: (c / "frame-000006.depth.png").write_bytes(b"not a png"), "not a readable depth map"),
        (lambda c: (c / "frame-000008.color.jpg").write_bytes(b"not a jpeg"), "not a readable colour image"),
    ],
)
def test_check_refuses_a_capture_that_cannot_map(tmp_path, capsys, damage, message):
    capture = _capture(tmp_path / "capture", range(0, 100, 2))
    damage(capture)
    assert main(["check", "--dataset", str(capture), "--holdout-gap", "2"]) == 2
    assert message in capsys.readouterr().err


def test_check_refuses_too_few_frames_for_a_measurement(tmp_path, capsys):
    capture = _capture(tmp_path / "capture", range(0, 20, 2))
    assert main(["check", "--dataset", str(capture), "--holdout-gap", "2"]) == 2
    assert "to hold out" in capsys.readouterr().err


def test_lookup_map_holds_out_frames_gates_on_them_and_logs_progress(tmp_path, capsys):
    capture = _capture(tmp_path / "capture", range(0, 100, 2))
    out, progress, heldout = tmp_path / "scene.onnx", tmp_path / "progress.jsonl", tmp_path / "heldout.json"
    args = ["map", "--method", "lookup", "--dataset", str(capture), "--encoder", str(ALIKE_N), "--threads", "2"]
    args += ["--holdout", "auto", "--holdout-gap", "2", "--out", str(out)]
    assert main(args + ["--min-accuracy", "101"]) == 2
    assert "under the minimum of 101 %" in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.glob(".scene.onnx*")) == []
    assert main(args + ["--min-accuracy", "50", "--progress-jsonl", str(progress), "--json", str(heldout)]) == 0
    accuracy = read_contract(out)["accuracy"]
    assert accuracy["source"] == "held-out frames of this run"
    assert accuracy["holdout"] == {"spec": "auto", "gap": 2, "frames": 10}
    assert accuracy["pct_10cm_5deg"] >= 80.0  # 100 % on 2026-12-17 (median 1.3 cm / 0.32 deg)
    assert json.loads(heldout.read_text())["summary"]["frames"] == 10
    lines = [json.loads(line) for line in progress.read_text().splitlines()]
    assert [line["done"] for line in lines] == list(range(1, 32))
    assert {line["stage"] for line in lines} == {"encode"} and {line["total"] for line in lines} == {31}
    assert all(b["t_s"] >= a["t_s"] for a, b in zip(lines, lines[1:], strict=False))
