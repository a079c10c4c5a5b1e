"""A real `ascore serve` on loopback for the test command's Python checks (prometheus_check.py, browser_check.py,
grpc_check.py, container_check.py): start it, send it requests with the standard library only, report checks."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FRAMES = ROOT.parent / "shared/data/7scenes-redkitchen/frames"


def start_server(binary: Path, scenes: Path, env: dict[str, str]) -> tuple[subprocess.Popen, str]:
    """`ascore serve` on 127.0.0.1 and a free port, serving `scenes`, with `env` (ASCORE_* settings) and nothing
    else from this environment; returns the process and its ADDR:PORT, read from its log."""
    server = subprocess.Popen(
        [str(binary), "serve", "--listen", "127.0.0.1:0", "--scenes", str(scenes)],
        env={"ASCORE_LOG": "info", "PATH": "/usr/bin:/bin", **env},
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    for line in server.stderr:
        # The HTTP listener's line; with ASCORE_GRPC_LISTEN the gRPC one ("serving gRPC") may come first.
        if "address=" in line and "serving gRPC" not in line:
            rest = line.split("address=")[1]
            address = "".join(c for c in rest.split()[0] if c.isdigit() or c in ".:")
            # Keep reading its log, so that a full pipe never blocks the server.
            threading.Thread(target=lambda: [None for _ in server.stderr], daemon=True).start()
            return server, address
        if time.monotonic() > deadline:
            break
    server.kill()
    raise SystemExit("ascore serve printed no address")


def stop(processes: list[subprocess.Popen]) -> None:
    """SIGTERM each, then SIGKILL what has not exited after 20 s."""
    for process in processes:
        process.terminate()
    for process in processes:
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def multipart(fields: dict[str, str], image: bytes) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    parts = [
        f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
        for name, value in fields.items()
    ]
    parts.append(
        f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="photo.jpg"\r\n'
        "Content-Type: image/jpeg\r\n\r\n".encode()
        + image
        + b"\r\n"
    )
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


def fetch(url: str, method: str = "GET", body: bytes | None = None, headers: dict | None = None) -> tuple[int, str]:
    """The response's status code and body; an HTTP error status is an answer, a connection error raises."""
    req = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=120) as response:
            return response.status, response.read().decode(errors="replace")
    except urllib.error.HTTPError as error:
        return error.code, error.read().decode(errors="replace")


def request(url: str, method: str = "GET", body: bytes | None = None, headers: dict | None = None) -> int:
    """The response's status code."""
    return fetch(url, method, body, headers)[0]


def localize(server: str, scene: str, image: bytes, fx: str = "525", headers: dict[str, str] | None = None) -> int:
    """POSTs a photo with the Kinect colour intrinsics (f = 525, centre 320, 240); returns the status code."""
    body, content_type = multipart({"fx": fx, "fy": "525", "cx": "320", "cy": "240"}, image)
    headers = {"Content-Type": content_type, **(headers or {})}
    return request(f"http://{server}/v1/scenes/{scene}/localize", "POST", body, headers)


def frame_jpeg(number: int) -> bytes:
    """A shared RedKitchen colour frame."""
    return (FRAMES / f"frame-{number:06d}.color.jpg").read_bytes()


def demo_scenes(folder: Path) -> Path:
    """`folder` holding both bundled demo scenes (a scenes folder for `start_server`)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("redkitchen", "redkitchen-sparse"):
        shutil.copy(ROOT / f"models/{name}.onnx", folder / f"{name}.onnx")
    return folder


class Checks:
    """Named checks, each printed as it is made; `verdict` is the script's exit status."""

    def __init__(self) -> None:
        self.failed: list[str] = []

    def check(self, ok: bool, what: str) -> bool:
        print(f"{'ok' if ok else 'FAILED':>6}  {what}", flush=True)
        if not ok:
            self.failed.append(what)
        return ok

    def verdict(self, subject: str, success: str) -> int:
        """1 with a count of the failed `subject` checks on stderr, else 0 with `success`."""
        if self.failed:
            print(f"{len(self.failed)} {subject} checks failed", file=sys.stderr)
            return 1
        print(success)
        return 0
