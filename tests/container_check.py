"""The container image, built and run (issue 19): the Dockerfile's drift check, then its `prebuilt` stage built with
buildah from the release binary and run as `docker run` would run it.

1. Drift: every file the release build reads (cargo's dep-info of the binary, the manifest and the lock file, and
   the target paths Cargo.toml names) must be under a COPY source of the Dockerfile's build stage, and every COPY
   source of the other stages must exist. This needs no container tool.
2. Base image: no container registry is reachable here, so `debian:bookworm-slim` is made with `debootstrap
   --variant=minbase bookworm` from the apt mirror, trimmed as Debian's slim images are (no docs, man pages,
   locales, apt lists), and kept as a tarball in --cache (outside the clone; made once).
3. Build: `buildah bud --isolation chroot --pull=never --target prebuilt` on a context holding the Dockerfile, the
   models and the stripped release binary; the image's size is printed.
4. Run, in a network namespace of its own (its 127.0.0.1:8080 is not the host's): the image's entrypoint and
   command as the image's user, with an admin token. Checks: it runs as a non-root user, answers /readyz with the
   bundled scenes and gRPC health on port 50051, localizes a real RedKitchen frame, registers a scene into /scenes and deletes it (the user
   can write the volume), the image's HEALTHCHECK command succeeds (and fails once the server is gone), and
   SIGTERM to the server (docker stop's signal to PID 1) while a query is in flight lets the query finish and
   exits 0. The start-up time (process start to /readyz 200) is printed.

    python tests/container_check.py --ascore target/release/ascore --cache ~/.cache/ascore/container

Exit 0: all checks passed; 1: a check failed; 3: buildah or debootstrap cannot run here (the drift check still ran
and passed), with the reason printed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from loopback import ROOT, Checks, fetch, frame_jpeg, multipart

ADMIN_TOKEN = "container-check-admin-token"
IMAGE = "localhost/ascore:container-check"
BASE_IMAGE = "docker.io/library/debian:bookworm-slim"
SKIPPED = 3


# ---- 1. drift


def dockerfile_stages(text: str) -> list[tuple[str, list[tuple[list[str], bool]]]]:
    """(stage name, [(COPY sources, copied from another stage)]) per FROM, in order; line continuations joined."""
    stages: list[tuple[str, list[tuple[list[str], bool]]]] = []
    for line in re.sub(r"\\\n", " ", text).splitlines():
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if words[0].upper() == "FROM":
            name = words[3] if len(words) >= 4 and words[2].upper() == "AS" else words[1]
            stages.append((name, []))
        elif words[0].upper() in ("COPY", "ADD") and stages:
            args = [w for w in words[1:] if not w.startswith("--")]
            from_stage = any(w.startswith("--from=") for w in words[1:])
            stages[-1][1].append((args[:-1], from_stage))
    return stages


def build_inputs(depinfo: Path) -> set[str]:
    """Repository-relative paths the release build reads: dep-info entries under the checkout that built it (found
    from the binary's entry point), the manifest and lock file, and every target path the manifest names."""
    manifest = tomllib.loads((ROOT / "Cargo.toml").read_text())
    entries = depinfo.read_text().split(":", 1)[1].split()
    main = next(e for e in entries if e.endswith("/src/main.rs"))
    checkout = main[: -len("src/main.rs")]
    # Generated files (the build script's OUT_DIR under target/) are made by the build, not copied into it; the
    # build script and its inputs (build.rs, proto/) are in the list as cargo records them.
    inputs = {
        e[len(checkout) :]
        for e in entries
        if e.startswith(checkout) and not e[len(checkout) :].startswith("target/") and "/build/" not in e
    }
    inputs |= {"Cargo.toml", "Cargo.lock"}
    # Targets the manifest names must exist for cargo to read it, even those the release build does not build.
    folders = {"bin": "src/bin", "bench": "benches", "test": "tests", "example": "examples"}
    for section in ("lib", "bin", "bench", "test", "example"):
        targets = manifest.get(section, [])
        for target in targets if isinstance(targets, list) else [targets]:
            if "path" in target:
                inputs.add(target["path"])
            elif section in folders:
                inputs.add(f"{folders[section]}/{target['name']}.rs")
    return inputs


def drift(depinfo: Path, checks: Checks) -> None:
    stages = dockerfile_stages((ROOT / "Dockerfile").read_text())
    names = [name for name, _ in stages]
    checks.check("build" in names and "prebuilt" in names, f"the Dockerfile has build and prebuilt stages: {names}")
    build = dict(stages).get("build", [])
    sources = [s.rstrip("/") for srcs, from_stage in build if not from_stage for s in srcs]
    missing = sorted(p for p in build_inputs(depinfo) if not any(p == s or p.startswith(s + "/") for s in sources))
    checks.check(not missing, f"the build stage copies every file the release build reads (missing: {missing})")
    for name, copies in stages:
        for srcs, from_stage in copies:
            if from_stage or name == "prebuilt":
                continue  # prebuilt's binary comes from the build, not the repository
            absent = [s for s in srcs if not (ROOT / s).exists()]
            checks.check(not absent, f"stage {name}: COPY sources {srcs} exist")


# ---- 2. base image, 3. build


def buildah_command(storage: Path, *args: str) -> list[str]:
    """buildah on the check's own image store (under --cache), never the machine's."""
    driver = os.environ.get("ASCORE_BUILDAH_DRIVER", "overlay")
    command = ["buildah", "--root", str(storage / "root"), "--runroot", str(storage / "run")]
    return [*command, "--storage-driver", driver, *args]


def buildah(storage: Path, *args: str, check: bool = False) -> subprocess.CompletedProcess:
    return subprocess.run(buildah_command(storage, *args), check=check, text=True, capture_output=True)


def apt_mirror() -> str:
    """The Debian mirror apt uses here (a package registry is the one network CI has)."""
    for path in [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob("*"))]:
        try:
            text = path.read_text()
        except OSError:
            continue
        for match in re.finditer(r"(?:^deb\s+(?:\[[^\]]*\]\s+)?|^URIs:\s*)(\S+/debian)/?\s", text, re.MULTILINE):
            return match.group(1)
    return "http://deb.debian.org/debian"


def base_tarball(cache: Path) -> Path:
    """debian:bookworm-slim's equivalent, made once with debootstrap and kept in `cache`."""
    tarball = cache / "debian-bookworm-minbase-slim.tar"
    if tarball.is_file():
        return tarball
    rootfs = cache / "rootfs.partial"
    shutil.rmtree(rootfs, ignore_errors=True)
    started = time.monotonic()
    subprocess.run(
        ["debootstrap", "--variant=minbase", "bookworm", str(rootfs), apt_mirror()],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    # What Debian's slim images leave out.
    for pattern in ("usr/share/doc/*", "usr/share/man/*", "usr/share/locale/*", "var/lib/apt/lists/*"):
        for path in rootfs.glob(pattern):
            shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    for path in (rootfs / "var/cache/apt/archives").glob("*.deb"):
        path.unlink()
    partial = tarball.with_suffix(".tar.partial")
    subprocess.run(["tar", "-C", str(rootfs), "--numeric-owner", "-cf", str(partial), "."], check=True)
    partial.rename(tarball)
    shutil.rmtree(rootfs)
    print(f"base image made with debootstrap in {time.monotonic() - started:.0f} s: {tarball}")
    return tarball


def import_base(storage: Path, tarball: Path) -> None:
    if buildah(storage, "inspect", "--type", "image", BASE_IMAGE).returncode == 0:
        return
    container = buildah(storage, "from", "scratch", check=True).stdout.strip()
    buildah(storage, "add", container, str(tarball), "/", check=True)
    buildah(storage, "commit", "--format", "docker", "-q", container, BASE_IMAGE, check=True)
    buildah(storage, "rm", container, check=True)


def build_image(storage: Path, binary: Path, work: Path, checks: Checks) -> bool:
    context = work / "context"
    (context / "target/release").mkdir(parents=True)
    shutil.copy(ROOT / "Dockerfile", context)
    shutil.copy(ROOT / ".dockerignore", context)
    shutil.copytree(ROOT / "models", context / "models")
    # As the Dockerfile's build stage does, and as its comment tells a user of `prebuilt`: no debug sections.
    subprocess.run(["objcopy", "--strip-debug", str(binary), str(context / "target/release/ascore")], check=True)
    started = time.monotonic()
    built = buildah(
        storage,
        "bud",
        "--isolation",
        "chroot",
        "--pull=never",
        "--format",
        "docker",
        "--target",
        "prebuilt",
        "-t",
        IMAGE,
        str(context),
    )
    if not checks.check(built.returncode == 0, f"buildah bud --target prebuilt ({time.monotonic() - started:.1f} s)"):
        print(built.stdout[-3000:], built.stderr[-3000:])
        return False
    size = buildah(storage, "images", "--format", "{{.Size}}", IMAGE).stdout.strip()
    print(f"image {IMAGE}: {size}")
    return True


# ---- 4. run (inside the network namespace)


def descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        current = todo.pop()
        for task in Path(f"/proc/{current}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
            found += children
            todo += children
    return found


def server_pid(root: int) -> int | None:
    """The `ascore` process under `root` (buildah run, then its chroot helper)."""
    for pid in descendants(root):
        try:
            if Path(f"/proc/{pid}/comm").read_text().strip() == "ascore":
                return pid
        except OSError:
            continue
    return None


def slow_query(body: bytes, content_type: str, pid: int) -> int:
    """A localize request whose body is half sent when the server gets SIGTERM: in flight, so the drain must let
    it finish. Returns the answer's status code (0 when the connection was closed without one)."""
    head = (
        "POST /v1/scenes/redkitchen/localize HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n"
        f"Content-Type: {content_type}\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", 8080), timeout=30) as connection:
        connection.sendall(head + body[: len(body) // 2])
        time.sleep(0.3)  # the handler is waiting for the rest of the body
        os.kill(pid, signal.SIGTERM)
        time.sleep(0.3)
        connection.sendall(body[len(body) // 2 :])
        answer = b""
        while chunk := connection.recv(65536):
            answer += chunk
    match = re.match(rb"HTTP/1\.1 (\d{3})", answer)
    return int(match.group(1)) if match else 0


def grpc_serving(address: str) -> bool:
    """The standard gRPC health check of the server as a whole (grpcio, installed by the test command)."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    import grpc

    with grpc.insecure_channel(address) as channel:
        try:
            answer = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        except grpc.RpcError:
            return False
    return answer.status == health_pb2.HealthCheckResponse.SERVING


def uid_of(pid: int) -> int:
    line = next(x for x in Path(f"/proc/{pid}/status").read_text().splitlines() if x.startswith("Uid:"))
    return int(line.split()[1])


def run_image(storage: Path, checks: Checks) -> None:
    config = json.loads(buildah(storage, "inspect", "--type", "image", IMAGE, check=True).stdout)["Docker"]["config"]
    user, command = config.get("User") or "root", config["Entrypoint"] + config["Cmd"]
    health = config["Healthcheck"]["Test"]
    checks.check(health[0] == "CMD", f"HEALTHCHECK is an exec-form command: {health}")
    container = buildah(storage, "from", IMAGE, check=True).stdout.strip()
    # The health check runs in a second container of the image: a second `buildah run` in the same working container
    # unmounts it under the first when it ends (buildah 1.28).
    probe = buildah(storage, "from", IMAGE, check=True).stdout.strip()
    run_prefix = buildah_command(storage, "run", "--isolation", "chroot", "--user", user)
    with tempfile.TemporaryFile(mode="w+") as log:
        serve_image(run_prefix, container, probe, command, health, log, checks)
    buildah(storage, "rm", container, probe)


def serve_image(run_prefix, container, probe, command, health, log, checks: Checks) -> None:
    started = time.monotonic()
    server = subprocess.Popen(
        [*run_prefix, "--env", f"ASCORE_ADMIN_TOKEN={ADMIN_TOKEN}", container, "--", *command],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        ready = None
        while time.monotonic() - started < 60 and server.poll() is None:
            try:
                status, text = fetch("http://127.0.0.1:8080/readyz")
            except OSError:
                time.sleep(0.05)
                continue
            ready = json.loads(text) if status == 200 else None
            if ready:
                break
        startup_s = time.monotonic() - started
        if not checks.check(ready is not None, f"/readyz answers 200 after {startup_s:.2f} s: {ready}"):
            return
        checks.check(ready["scenes"] == 2, "the bundled scenes are served from the image's /scenes")
        pid = server_pid(server.pid)
        uid = uid_of(pid) if pid else 0
        if not checks.check(pid is not None and uid != 0, f"the server runs as the image's user (uid {uid}), not root"):
            return
        body, content_type = multipart({"fx": "525", "fy": "525", "cx": "320", "cy": "240"}, frame_jpeg(460))
        url = "http://127.0.0.1:8080/v1/scenes/redkitchen/localize"
        status, answer = fetch(url, "POST", body, {"Content-Type": content_type})
        checks.check(status == 200 and json.loads(answer)["localized"], "a real frame is localized")
        admin = {"Authorization": f"Bearer {ADMIN_TOKEN}", "Content-Type": "application/octet-stream"}
        model = (ROOT / "models/redkitchen.onnx").read_bytes()
        status, detail = fetch("http://127.0.0.1:8080/v1/scenes/copy", "PUT", model, admin)
        checks.check(status == 201, f"the image's user registers a scene into /scenes ({status} {detail[:300]})")
        status, _ = fetch("http://127.0.0.1:8080/v1/scenes/copy", "DELETE", None, admin)
        checks.check(status == 204, "and deletes it")
        checks.check(grpc_serving("127.0.0.1:50051"), "gRPC on the image's port 50051: health SERVING")
        healthy = subprocess.run([*run_prefix, probe, "--", *health[1:]], check=False, capture_output=True, text=True)
        checks.check(healthy.returncode == 0, f"the HEALTHCHECK command succeeds {healthy.stderr.strip()[-200:]}")
        in_flight = slow_query(body, content_type, pid)
        checks.check(in_flight == 200, f"a query in flight at SIGTERM is answered: {in_flight}")
        code = server.wait(timeout=30)
        checks.check(code == 0, f"after SIGTERM the server drains and exits with {code}")
        unhealthy = subprocess.run([*run_prefix, probe, "--", *health[1:]], check=False, capture_output=True, text=True)
        checks.check(unhealthy.returncode != 0, "the HEALTHCHECK command fails once the server is gone")
        print(f"start-up: {startup_s:.2f} s from process start to /readyz 200")
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
        if checks.failed:
            log.seek(0)
            print(log.read()[-4000:])


def ports_free(*ports: int) -> bool:
    for port in ports:
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ascore", type=Path, required=True, help="the release binary (its .d file beside it)")
    parser.add_argument("--cache", type=Path, required=True, help="base image and image store, outside the clone")
    parser.add_argument("--run-in-namespace", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--storage", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    storage = args.storage or args.cache / "storage"
    checks = Checks()
    if args.run_in_namespace:
        run_image(storage, checks)
        return 1 if checks.failed else 0

    drift(args.ascore.with_suffix(".d"), checks)
    if checks.failed:
        return 1
    missing = [tool for tool in ("buildah", "debootstrap", "objcopy", "ip") if not shutil.which(tool)]
    if missing or os.geteuid() != 0:
        print(f"container image not built: {'missing ' + ', '.join(missing) if missing else 'needs root'}")
        return SKIPPED
    args.cache.mkdir(parents=True, exist_ok=True)
    try:
        tarball = base_tarball(args.cache)
    except subprocess.CalledProcessError as error:
        print(f"container image not built: debootstrap could not make the base image ({error})")
        return SKIPPED
    try:
        import_base(storage, tarball)
    except subprocess.CalledProcessError:
        # A kernel or file system without overlay mounts for buildah: its vfs driver copies layers instead.
        os.environ["ASCORE_BUILDAH_DRIVER"] = "vfs"
        storage = args.cache / "storage-vfs"
        print("buildah: the overlay driver does not work here; using vfs")
        import_base(storage, tarball)
    work = Path(tempfile.mkdtemp(prefix="ascore-container-"))
    namespace = f"ascore-container-{os.getpid()}"
    try:
        if not build_image(storage, args.ascore, work, checks):
            return 1
        itself = [sys.executable, __file__, "--run-in-namespace", "--ascore", str(args.ascore)]
        itself += ["--cache", str(args.cache), "--storage", str(storage)]
        made = subprocess.run(["ip", "netns", "add", namespace], check=False, capture_output=True, text=True)
        if made.returncode == 0:
            subprocess.run(["ip", "-n", namespace, "link", "set", "lo", "up"], check=True)
            ran = subprocess.run(["ip", "netns", "exec", namespace, *itself], check=False)
        elif ports_free(8080, 50051):
            # No network namespaces here: the image's ports on the host's loopback, free at the moment.
            print(f"no network namespace ({made.stderr.strip()}): running on the host's ports 8080 and 50051")
            ran = subprocess.run(itself, check=False)
        else:
            print(f"container image not run: no network namespace ({made.stderr.strip()}) and 8080 or 50051 taken")
            return SKIPPED
        if ran.returncode != 0:
            return 1
    finally:
        subprocess.run(["ip", "netns", "del", namespace], check=False, stderr=subprocess.DEVNULL)
        buildah(storage, "rmi", IMAGE)
        shutil.rmtree(work, ignore_errors=True)
    if checks.failed:
        return 1
    print("the image builds, serves, writes its volume, passes its health check and stops cleanly")
    return 0


if __name__ == "__main__":
    sys.exit(main())
