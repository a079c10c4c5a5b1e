"""Issue 12's GPU script (training/gpu/) run on the CPU with a few steps: the pack holds what the run reads and fits
the device's carry limit, and the run trains, exports and evaluates both recipes and writes its summary."""

import json
import os
import subprocess
import sys

from .conftest import REPO_ROOT, shared_root

GPU = REPO_ROOT / "training" / "gpu"
PACK_LIMIT_BYTES = 60 * 2**20  # the bound; the device carries 64 MiB with the checkout


def folder_bytes(path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def run_script(name: str, *args, **env) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "ASCORE_PYTHON": sys.executable, "ASCORE_SHARED": str(shared_root()), **env}
    return subprocess.run(
        ["bash", str(GPU / name), *map(str, args)], env=full_env, capture_output=True, text=True, timeout=900
    )


def test_the_default_pack_fits_the_carry_limit(redkitchen, tmp_path):
    done = run_script("pack.sh", tmp_path / "pack")
    assert done.returncode == 0, done.stderr
    pack = tmp_path / "pack"
    frames = pack / "redkitchen" / "frames"
    assert len(list(frames.glob("*.depth.png"))) == 200 and len(list(frames.glob("*.color.jpg"))) == 400
    assert not (frames / "frame-000060.depth.png").exists()  # held-out frames are only queried
    assert (pack / "encoder" / "alike-n.pth").is_file() and (pack / "encoder" / "LICENSE").is_file()
    assert (pack / "redkitchen" / "LICENSE-7scenes.rtf").is_file()
    size = folder_bytes(pack)
    print(f"default pack: {size / 2**20:.1f} MiB")
    assert size < PACK_LIMIT_BYTES


def test_the_gpu_run_on_the_cpu_with_a_few_steps(redkitchen, tmp_path):
    frames = dict(ASCORE_GPU_MAPPING="0-11", ASCORE_GPU_HELDOUT="40-44")
    assert run_script("pack.sh", tmp_path / "pack", **frames).returncode == 0
    settings = dict(
        ASCORE_GPU_DEVICE="cpu",
        ASCORE_GPU_ITERATIONS="8",
        ASCORE_GPU_LITE_SIZE="48x64",
        ASCORE_GPU_DRAWS="2",
        ASCORE_GPU_WORKERS="0",
        OMP_NUM_THREADS="1",
    )
    done = run_script("run.sh", tmp_path / "pack", tmp_path / "out", **settings)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    out = tmp_path / "out"
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"lite", "encoder"}
    assert summary["lite"]["iterations"] == 8 and all(r["frames"] == 5 for r in summary.values())
    assert (out / "lite.onnx").is_file() and (out / "encoder.onnx").is_file()
    lite = json.loads((out / "lite-eval.json").read_text())
    assert len(lite["frames"]) == 5 and lite["dataset"]["frames"] == 5
    assert "| lite | 5 |" in done.stdout and "| encoder | 5 |" in done.stdout
