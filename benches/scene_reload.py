"""Issue 15's reload latency: the same release `ascore serve` queried over HTTP on loopback, alternating between two
copies of a scene, once with every scene loaded (no budget: the peer) and once with room for one
(`ASCORE_MAX_LOADED_SCENES=1`: every query reloads its scene and evicts the other). Prints the end-to-end query
times, the server's own load time (`ascore_scene_load_seconds`) and the ratio.

    python3 benches/scene_reload.py [--binary target/release/ascore] [--scene models/redkitchen.onnx] [--queries 40]
"""

from __future__ import annotations

import argparse
import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from loopback import ROOT, fetch, frame_jpeg, localize, start_server, stop

FRAMES = [60, 260, 460, 660, 860]


def run(binary: Path, scene: Path, queries: int, env: dict[str, str]) -> tuple[list[float], float | None]:
    with tempfile.TemporaryDirectory() as folder:
        for name in ("scene-a", "scene-b"):
            shutil.copy(scene, Path(folder) / f"{name}.onnx")
        server, address = start_server(binary, Path(folder), {"ASCORE_WORKERS": "1", **env})
        try:
            images = [frame_jpeg(n) for n in FRAMES]
            for name in ("scene-a", "scene-b"):  # the first query of each is not timed
                assert localize(address, name, images[0]) == 200
            times_ms = []
            for i in range(queries):
                started = time.perf_counter()
                status = localize(address, ("scene-a", "scene-b")[i % 2], images[i % len(images)])
                times_ms.append((time.perf_counter() - started) * 1e3)
                assert status == 200, status
            _, metrics = fetch(f"http://{address}/metrics")
            sums = [
                float(v)
                for v in re.findall(r'^ascore_scene_load_seconds_sum\{scene="scene-."\} (\S+)', metrics, re.MULTILINE)
            ]
            counts = [
                float(v)
                for v in re.findall(r'^ascore_scene_load_seconds_count\{scene="scene-."\} (\S+)', metrics, re.MULTILINE)
            ]
            load_ms = 1e3 * sum(sums) / sum(counts) if counts and sum(counts) else None
            return times_ms, load_ms
        finally:
            stop([server])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--binary", type=Path, default=ROOT / "target/release/ascore")
    parser.add_argument("--scene", type=Path, default=ROOT / "models/redkitchen.onnx")
    parser.add_argument("--queries", type=int, default=40)
    args = parser.parse_args()
    loaded, _ = run(args.binary, args.scene, args.queries, {})
    reloading, load_ms = run(args.binary, args.scene, args.queries, {"ASCORE_MAX_LOADED_SCENES": "1"})
    median_loaded, median_reloading = statistics.median(loaded), statistics.median(reloading)
    print(f"scene {args.scene.name} ({args.scene.stat().st_size / 1e6:.1f} MB), {args.queries} queries each, 1 worker")
    print(f"every scene loaded (peer): median {median_loaded:.1f} ms per query")
    print(
        f"room for one, each query reloads: median {median_reloading:.1f} ms per query; the server's load "
        f"{load_ms:.1f} ms mean"
    )
    print(f"ratio {median_reloading / median_loaded:.2f}x; a reload adds {median_reloading - median_loaded:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
