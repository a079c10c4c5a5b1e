"""The Grafana dashboard checked against a real Prometheus (issue 14): every panel's PromQL must return series.

Starts `ascore serve` on loopback with the bundled dense demo, a real Prometheus scraping its /metrics every second,
and a bounded load of real RedKitchen frames (plus one blank photo that does not localize, one bad request, a burst
that overflows the compute queue, and a scene registered and deleted), then evaluates each target of
dashboards/ascore.json through Prometheus' HTTP API with Grafana's variables substituted. Fails (exit 1) when an
expression errors or returns no series, or when the dashboard's scene variable lists no scene.

    python tests/prometheus_check.py --ascore target/release/ascore --prometheus /usr/bin/prometheus
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

from loopback import ROOT, frame_jpeg, free_port, request, start_server, stop
from loopback import localize as localize_in
from PIL import Image

ADMIN_TOKEN = "prometheus-check-admin-token"
# Grafana's variables, as Grafana would fill them: every scene, and a rate window of several scrapes (1 s apart).
VARIABLES = {"$__rate_interval": "30s", "$scene": ".*"}
# The load: held-out demo frames (the README's example frame among them), queried one after another.
FRAME_NUMBERS = [60 + 2 * i for i in range(10)] + [460 + 2 * i for i in range(10)]
BURST = 8  # concurrent queries against workers = 1 and queue_depth = 1: some must be answered 503


def start_prometheus(binary: Path, work: Path, target: str) -> tuple[subprocess.Popen, str]:
    config = work / "prometheus.yml"
    config.write_text(
        "global:\n  scrape_interval: 1s\n  evaluation_interval: 1s\n"
        f"scrape_configs:\n  - job_name: ascore\n    static_configs:\n      - targets: ['{target}']\n"
    )
    port = free_port()
    prometheus = subprocess.Popen(
        [
            str(binary),
            f"--config.file={config}",
            f"--storage.tsdb.path={work / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{port}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=open(work / "prometheus.log", "w"),  # noqa: SIM115 (lives as long as the process)
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/-/ready", timeout=2) as response:
                if response.status == 200:
                    return prometheus, url
        except OSError:
            time.sleep(0.5)
    prometheus.kill()
    raise SystemExit(f"Prometheus did not get ready:\n{(work / 'prometheus.log').read_text()[-3000:]}")


def localize(server: str, image: bytes, fx: str = "525") -> int:
    return localize_in(server, "redkitchen", image, fx)


def load(server: str) -> dict[int, int]:
    """Sends the bounded load; returns the count of each status code."""
    statuses: dict[int, int] = {}

    def count(status: int) -> None:
        statuses[status] = statuses.get(status, 0) + 1

    frames = [frame_jpeg(n) for n in FRAME_NUMBERS]
    for jpeg in frames:
        count(localize(server, jpeg))
    blank = io.BytesIO()
    Image.new("RGB", (640, 480), (128, 128, 128)).save(blank, format="JPEG")
    count(localize(server, blank.getvalue()))  # a photo with nothing to match: answered without a pose
    count(localize(server, frames[0], fx="-1"))  # invalid intrinsics: a problem response
    results: list[int] = []
    threads = [threading.Thread(target=lambda j=j: results.append(localize(server, j))) for j in frames[:BURST]]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for status in results:
        count(status)
    model = (ROOT / "models/redkitchen.onnx").read_bytes()
    auth = {"Authorization": f"Bearer {ADMIN_TOKEN}", "Content-Type": "application/octet-stream"}
    count(request(f"http://{server}/v1/scenes/redkitchen-copy", "PUT", model, auth))
    count(request(f"http://{server}/v1/scenes/redkitchen-copy", "DELETE", None, auth))
    return statuses


def query(prometheus: str, expr: str) -> list:
    url = f"{prometheus}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    try:
        with urllib.request.urlopen(url, timeout=30) as response:
            answer = json.load(response)
    except urllib.error.HTTPError as error:
        raise ValueError(json.load(error).get("error", str(error))) from None
    if answer.get("status") != "success":
        raise ValueError(answer.get("error", "no status"))
    return answer["data"]["result"]


def wait_for_scrapes(prometheus: str, after: float, scrapes: int = 3) -> None:
    """Until Prometheus holds `scrapes` samples taken after `after` (so rates span the load)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        window = max(int(time.time() - after), 1)
        result = query(prometheus, f"count_over_time(ascore_scenes_loaded[{window}s])")
        if result and float(result[0]["value"][1]) >= scrapes:
            return
        time.sleep(1)
    raise SystemExit("Prometheus did not scrape the server")


def substitute(expr: str) -> str:
    for name, value in VARIABLES.items():
        expr = expr.replace(name, value)
    return expr


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ascore", type=Path, required=True)
    parser.add_argument("--prometheus", type=Path, required=True)
    parser.add_argument("--dashboard", type=Path, default=ROOT / "dashboards/ascore.json")
    args = parser.parse_args()
    dashboard = json.loads(args.dashboard.read_text())
    work = Path(tempfile.mkdtemp(prefix="ascore-prometheus-"))
    processes = []
    try:
        scenes = work / "scenes"
        scenes.mkdir()
        shutil.copy(ROOT / "models/redkitchen.onnx", scenes / "redkitchen.onnx")
        env = {"ASCORE_ADMIN_TOKEN": ADMIN_TOKEN, "ASCORE_WORKERS": "1", "ASCORE_QUEUE_DEPTH": "1"}
        server, address = start_server(args.ascore, scenes, env)
        processes.append(server)
        prometheus, url = start_prometheus(args.prometheus, work, address)
        processes.append(prometheus)
        wait_for_scrapes(url, time.time() - 5, scrapes=2)
        started = time.time()
        statuses = load(address)
        print(f"load: {sum(statuses.values())} requests, status codes {dict(sorted(statuses.items()))}")
        if 503 not in statuses:
            print("the burst got no 503: the saturation panel's 503 series cannot be checked", file=sys.stderr)
            return 1
        wait_for_scrapes(url, started)
        failures = 0
        for panel in dashboard["panels"]:
            for target in panel["targets"]:
                expr = substitute(target["expr"])
                try:
                    series = len(query(url, expr))
                    verdict = "ok" if series else "NO SERIES"
                except ValueError as error:
                    series, verdict = 0, f"ERROR {error}"
                failures += verdict != "ok"
                print(f"{verdict:>9}  {series:2d} series  {panel['title']} [{target['refId']}]: {expr}")
        variable = next(v for v in dashboard["templating"]["list"] if v["name"] == "scene")
        metric = variable["definition"].split("(")[1].split(",")[0]
        values_url = f"{url}/api/v1/label/scene/values?" + urllib.parse.urlencode({"match[]": metric})
        with urllib.request.urlopen(values_url, timeout=30) as response:
            scenes_listed = json.load(response)["data"]
        print(f"scene variable ({variable['definition']}): {scenes_listed}")
        failures += "redkitchen" not in scenes_listed
        if failures:
            print(f"{failures} dashboard queries failed", file=sys.stderr)
            return 1
        print("every panel's query returns series")
        return 0
    finally:
        stop(processes)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
