"""The Kubernetes manifests of deploy/kubernetes (issue 15, part 4), checked against the schemas and against the
real server.

1. Schemas: each core resource against the Kubernetes OpenAPI schemas bundled by `kubernetes-validate` (PyPI), strict
   (unknown fields rejected), for the oldest and the newest Kubernetes version it bundles; the ServiceMonitor
   against prometheus-operator's schema (`@kubernetes-models/prometheus-operator`, npm, generated from the
   operator's Go types; it checks types and formats, not unknown fields). A broken copy of a Deployment and of the
   ServiceMonitor must fail, so a validator that checks nothing cannot pass.
2. Consistency: the kustomization lists every manifest; selectors match the pod template's labels; every port a
   Service, probe or ServiceMonitor names is a container port, and the container ports are the ones the server's
   environment listens on; every `ASCORE_*` variable is one the server reads; the grace period is longer than the
   preStop hook plus the drain; the user is the image's (Dockerfile).
3. The container, run: the init container's command seeds a scenes folder from models/ (the image's /scenes, per
   the Dockerfile), then `ascore serve` runs with the container's args and environment (the Secret's keys filled
   with fresh tokens, optional ones absent as Kubernetes leaves them, listen addresses moved to free loopback
   ports). Checks: the startup probe passes within its window and the liveness and readiness probes answer 200;
   the ServiceMonitor's scrape (path, port, bearer token from the Secret) gets metrics and the scrape without the
   token is refused; a real frame localizes; under the worst case the memory comment names (two photos at the pixel
   bound decoding while the other body reads hold nearly 32 MiB each) the peak resident memory stays under the
   container's memory limit; and termination as the kubelet does it (preStop, then SIGTERM) with a query in flight
   answers that query, serves a new one during the hook, and exits 0 within the grace period.

    python tests/kubernetes_check.py --ascore target/release/ascore --node-modules ~/.cache/ascore/npm/node_modules
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import kubernetes_validate
import yaml
from loopback import ROOT, Checks, fetch, frame_jpeg, free_port, multipart
from PIL import Image

MANIFESTS = ROOT / "deploy/kubernetes"
# The oldest and newest schema sets of kubernetes-validate 1.37.0 that this deployment supports.
KUBERNETES_VERSIONS = ("1.29.0", "1.37.0")
SERVICEMONITOR_VALIDATOR = """
const [module, document] = process.argv.slice(1);
const { ServiceMonitor } = await import(module);
try {
  new ServiceMonitor(JSON.parse(document)).validate();
} catch (error) {
  console.log(error.message);
  process.exitCode = 1;
}
"""


def load_manifests() -> tuple[dict, dict[str, dict]]:
    """The kustomization and {kind: resource} of the files it lists."""
    kustomization = yaml.safe_load((MANIFESTS / "kustomization.yaml").read_text())
    resources = {}
    for name in kustomization["resources"]:
        document = yaml.safe_load((MANIFESTS / name).read_text())
        resources[document["kind"]] = document
    return kustomization, resources


# ---- 1. schemas


def schema_errors(resource: dict, version: str) -> str | None:
    try:
        kubernetes_validate.validate(resource, version, strict=True)
    except kubernetes_validate.ValidationError as error:
        return f"{'.'.join(str(p) for p in error.path)}: {error.message}"
    return None


def servicemonitor_errors(resource: dict, node_modules: Path) -> str | None:
    module = node_modules / "@kubernetes-models/prometheus-operator/monitoring.coreos.com/v1/ServiceMonitor.js"
    run = subprocess.run(
        ["node", "--input-type=module", "-e", SERVICEMONITOR_VALIDATOR, module.as_uri(), json.dumps(resource)],
        check=False,
        capture_output=True,
        text=True,
        timeout=60,
    )
    return None if run.returncode == 0 else (run.stdout + run.stderr).strip()


def check_schemas(resources: dict[str, dict], node_modules: Path, checks: Checks) -> None:
    for kind, resource in resources.items():
        if kind == "ServiceMonitor":
            error = servicemonitor_errors(resource, node_modules)
            checks.check(error is None, f"ServiceMonitor valid against prometheus-operator's schema ({error or 'ok'})")
            continue
        for version in KUBERNETES_VERSIONS:
            error = schema_errors(resource, version)
            checks.check(error is None, f"{kind} valid against Kubernetes {version}, strict ({error or 'ok'})")
    # The validators must be able to fail: a misspelt field and a malformed duration.
    broken = copy.deepcopy(resources["Deployment"])
    broken["spec"]["template"]["spec"]["containers"][0]["readinessProbes"] = {}
    checks.check(schema_errors(broken, KUBERNETES_VERSIONS[-1]) is not None, "a misspelt Deployment field is rejected")
    broken = copy.deepcopy(resources["ServiceMonitor"])
    broken["spec"]["endpoints"][0]["interval"] = "15 seconds"
    checks.check(servicemonitor_errors(broken, node_modules) is not None, "a malformed scrape interval is rejected")


# ---- 2. consistency


def matches(selector: dict[str, str], labels: dict[str, str]) -> bool:
    return bool(selector) and all(labels.get(k) == v for k, v in selector.items())


def container(deployment: dict) -> dict:
    return deployment["spec"]["template"]["spec"]["containers"][0]


def listen_port(env: dict, name: str) -> int:
    return int(env[name]["value"].rsplit(":", 1)[1])


def check_consistency(kustomization: dict, resources: dict[str, dict], checks: Checks) -> None:
    listed = set(kustomization["resources"])
    present = {p.name for p in MANIFESTS.glob("*.yaml")} - {"kustomization.yaml"}
    checks.check(listed == present, f"the kustomization lists every manifest ({sorted(present - listed)} missing)")
    deployment, service, monitor = resources["Deployment"], resources["Service"], resources["ServiceMonitor"]
    pod = deployment["spec"]["template"]
    labels = pod["metadata"]["labels"]
    checks.check(matches(deployment["spec"]["selector"]["matchLabels"], labels), "the Deployment selects its pods")
    checks.check(matches(service["spec"]["selector"], labels), "the Service selects the pods")
    checks.check(
        matches(resources["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"], labels),
        "the PodDisruptionBudget selects the pods",
    )
    checks.check(
        matches(monitor["spec"]["selector"]["matchLabels"], service["metadata"]["labels"]),
        "the ServiceMonitor selects the Service",
    )
    hpa = resources["HorizontalPodAutoscaler"]
    target = hpa["spec"]["scaleTargetRef"]
    checks.check(
        (target["kind"], target["name"]) == ("Deployment", deployment["metadata"]["name"]),
        "the autoscaler scales the Deployment",
    )
    checks.check(
        hpa["spec"]["minReplicas"] > resources["PodDisruptionBudget"]["spec"]["maxUnavailable"],
        "a voluntary disruption leaves a replica serving (minReplicas > maxUnavailable)",
    )

    main = container(deployment)
    ports = {p["name"]: p["containerPort"] for p in main["ports"]}
    env = {e["name"]: e for e in main["env"]}
    checks.check(
        ports.get("http") == listen_port(env, "ASCORE_LISTEN")
        and ports.get("grpc") == listen_port(env, "ASCORE_GRPC_LISTEN"),
        f"the container ports are the ones the server listens on ({ports})",
    )
    service_ports = {p["name"]: p["targetPort"] for p in service["spec"]["ports"]}
    checks.check(all(t in ports for t in service_ports.values()), "the Service's target ports are container ports")
    probe_ports = {main[p]["httpGet"]["port"] for p in ("startupProbe", "livenessProbe", "readinessProbe")}
    checks.check(probe_ports <= set(ports), "the probes' ports are container ports")
    checks.check(
        all(e["port"] in service_ports for e in monitor["spec"]["endpoints"]), "the scrape port is a Service port"
    )
    config_source = (ROOT / "src/config.rs").read_text()
    unknown = [name for name in env if f'"{name}"' not in config_source]
    checks.check(not unknown, f"every ASCORE_* variable is one the server reads ({unknown or 'all'})")

    # One Secret holds the tokens; the kustomization's `kubectl create secret` line makes every required key.
    refs = [e["valueFrom"]["secretKeyRef"] for e in main["env"] if "valueFrom" in e]
    credentials = [e["authorization"]["credentials"] for e in monitor["spec"]["endpoints"]]
    names = {r["name"] for r in refs + credentials}
    create_line = (MANIFESTS / "kustomization.yaml").read_text()
    required = [r["key"] for r in refs if not r.get("optional")]
    checks.check(
        len(names) == 1 and all(f"--from-literal={key}=" in create_line for key in required),
        f"the tokens come from one Secret whose required keys the kustomization's command creates ({sorted(required)})",
    )

    spec = pod["spec"]
    hook = main["lifecycle"]["preStop"]["exec"]["command"]
    hook_s = float(hook[1]) if hook[0] == "sleep" else float("inf")
    drain_s = int(env["ASCORE_DRAIN_TIMEOUT_MS"]["value"]) / 1000
    checks.check(
        spec["terminationGracePeriodSeconds"] > hook_s + drain_s + 1,
        f"the grace period ({spec['terminationGracePeriodSeconds']} s) outlasts preStop ({hook_s} s) plus the drain"
        f" ({drain_s} s) plus the runtime's exit",
    )
    uid = re.search(r"useradd [^\n]*--uid (\d+)", (ROOT / "Dockerfile").read_text())
    checks.check(
        uid is not None and spec["securityContext"]["runAsUser"] == int(uid.group(1)),
        "the pod runs as the image's user",
    )
    images = {i["name"] for i in kustomization["images"]}
    checks.check(
        all(c["image"] in images for c in spec["containers"] + spec["initContainers"]),
        "the kustomization sets every container's image",
    )


# ---- 3. the container, run


def memory_limit_bytes(quantity: str) -> int:
    units = {"Ki": 1 << 10, "Mi": 1 << 20, "Gi": 1 << 30}
    return int(quantity[:-2]) * units[quantity[-2:]] if quantity[-2:] in units else int(quantity)


def peak_rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise SystemExit("no VmHWM in /proc")


def container_env(main: dict, scenes: Path, tokens: dict[str, str], addresses: dict[str, str]) -> dict[str, str]:
    """The container's environment as Kubernetes would set it, the listen addresses and scenes folder moved here."""
    env = {"PATH": "/usr/bin:/bin"}
    for entry in main["env"]:
        name = entry["name"]
        if "value" in entry:
            env[name] = entry["value"]
        else:
            ref = entry["valueFrom"]["secretKeyRef"]
            if ref["key"] in tokens:
                env[name] = tokens[ref["key"]]
            elif not ref.get("optional"):
                raise SystemExit(f"{name}: the Secret has no {ref['key']}")
    env.update(addresses)
    env["ASCORE_SCENES"] = str(scenes)
    return env


def seed_scenes(deployment: dict, scenes: Path) -> None:
    """The init container's command, its paths mapped: the image's /scenes is models/ (the Dockerfile's COPY)."""
    assert "COPY --chown=ascore models/ /scenes/" in (ROOT / "Dockerfile").read_text()
    init = deployment["spec"]["template"]["spec"]["initContainers"][0]
    mount = init["volumeMounts"][0]["mountPath"]
    command = [
        str(scenes) + arg[len(mount) :] if arg.startswith(mount) else arg.replace("/scenes/", f"{ROOT}/models/")
        for arg in init["command"]
    ]
    subprocess.run(command, check=True)


def large_photo(pixels: int) -> tuple[bytes, float]:
    """A real frame enlarged to just under `pixels` (4:3), as a phone's full-resolution photo, and its scale."""
    width = int((pixels * 4 / 3) ** 0.5) // 16 * 16
    image = Image.open(io.BytesIO(frame_jpeg(60))).resize((width, width * 3 // 4), Image.BILINEAR)
    out = io.BytesIO()
    image.save(out, "JPEG", quality=90)
    return out.getvalue(), width / 640


def localize(address: str, photo: bytes, results: list, scale: float = 1.0) -> None:
    """POSTs `photo` with the Kinect colour intrinsics scaled by `scale` (an enlarged frame keeps its field of view)."""
    fields = {"fx": 525 * scale, "fy": 525 * scale, "cx": 320 * scale, "cy": 240 * scale}
    body, content_type = multipart({k: f"{v:.3f}" for k, v in fields.items()}, photo)
    results.append(
        fetch(f"http://{address}/v1/scenes/redkitchen/localize", "POST", body, {"Content-Type": content_type})
    )


def hold_body(address: str, size: int, stop: threading.Event) -> None:
    """A slow client: a JSON localize body of `size` bytes (buffered whole by the server) sent but for its last
    byte, held until `stop`."""
    host, port = address.rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=30) as s:
        s.sendall(
            f"POST /v1/scenes/redkitchen/localize HTTP/1.1\r\nHost: {address}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {size}\r\n\r\n".encode()
        )
        chunk, remaining = b" " * (1 << 20), size - 1
        while remaining:
            s.sendall(chunk[: min(len(chunk), remaining)])
            remaining -= min(len(chunk), remaining)
        stop.wait(30)


def run_container(args: argparse.Namespace, resources: dict[str, dict], work: Path, checks: Checks) -> None:
    deployment, monitor = resources["Deployment"], resources["ServiceMonitor"]
    main = container(deployment)
    scenes = work / "scenes"
    scenes.mkdir()
    seed_scenes(deployment, scenes)
    checks.check({p.name for p in scenes.iterdir()} >= {"redkitchen.onnx"}, "the init container seeds the scenes")
    tokens = {"admin-token": secrets.token_hex(24), "metrics-token": secrets.token_hex(24)}
    http, grpc = f"127.0.0.1:{free_port()}", f"127.0.0.1:{free_port()}"
    env = container_env(main, scenes, tokens, {"ASCORE_LISTEN": http, "ASCORE_GRPC_LISTEN": grpc})
    local = {"http": http, "grpc": grpc}
    log = open(work / "server.log", "w")  # noqa: SIM115 (lives as long as the process)
    started = time.monotonic()
    server = subprocess.Popen([str(args.ascore), *main["args"]], env=env, stderr=log)
    try:

        def probe(name: str) -> int:
            get = main[name]["httpGet"]
            try:
                return fetch(f"http://{local[get['port']]}{get['path']}")[0]
            except OSError:
                return 0

        startup = main["startupProbe"]
        window = startup["periodSeconds"] * startup["failureThreshold"]
        while probe("startupProbe") != 200 and time.monotonic() - started < window and server.poll() is None:
            time.sleep(0.2)
        checks.check(
            probe("startupProbe") == 200,
            f"the startup probe passes within its {window} s window ({time.monotonic() - started:.2f} s)",
        )
        checks.check(probe("livenessProbe") == 200, "the liveness probe answers 200")
        checks.check(probe("readinessProbe") == 200, "the readiness probe answers 200")

        endpoint = monitor["spec"]["endpoints"][0]
        service_port = next(p for p in resources["Service"]["spec"]["ports"] if p["name"] == endpoint["port"])
        scrape = f"http://{local[service_port['targetPort']]}{endpoint['path']}"
        token = tokens[endpoint["authorization"]["credentials"]["key"]]
        status, text = fetch(scrape, headers={"Authorization": f"Bearer {token}"})
        checks.check(
            status == 200 and "ascore_scenes_registered" in text, f"the ServiceMonitor's scrape gets metrics ({status})"
        )
        checks.check(fetch(scrape)[0] == 401, "a scrape without the metrics token is refused")

        answers: list = []
        localize(http, frame_jpeg(60), answers)
        status, body = answers[0]
        checks.check(status == 200 and json.loads(body).get("localized") is True, f"a real frame localizes ({status})")

        # The memory comment's worst case: both workers decoding a photo at the pixel bound while the other body
        # reads each hold 32 MiB less a byte.
        env_values = {e["name"]: e.get("value") for e in main["env"]}
        pixels = int(env_values["ASCORE_MAX_IMAGE_PIXELS"])
        photo, scale = large_photo(pixels)
        stop = threading.Event()
        holders = [
            threading.Thread(target=hold_body, args=(http, (32 << 20) - 1024, stop), daemon=True)
            for _ in range(int(env_values["ASCORE_MAX_BODY_READS"]) - int(env_values["ASCORE_WORKERS"]))
        ]
        for holder in holders:
            holder.start()
        time.sleep(3)
        big: list = []
        queries = [
            threading.Thread(target=localize, args=(http, photo, big, scale))
            for _ in range(int(env_values["ASCORE_WORKERS"]))
        ]
        for query in queries:
            query.start()
        for query in queries:
            query.join()
        peak = peak_rss_bytes(server.pid)
        stop.set()
        limit = memory_limit_bytes(main["resources"]["limits"]["memory"])
        checks.check(
            all(status == 200 for status, _ in big) and peak < limit,
            f"{len(big)} photos of {pixels / 1e6:.0f} MP ({len(photo) / 1e6:.1f} MB) beside {len(holders)} held 32 MiB"
            f" bodies: answered {[s for s, _ in big]}, peak resident memory {peak / 2**20:.0f} MiB under the"
            f" limit {limit / 2**20:.0f} MiB",
        )

        # Termination as the kubelet does it: the preStop hook runs (the server still serving), then SIGTERM, with
        # a query of the large photo sent just before it (it is still being answered when the signal comes).
        during_hook: list = []
        hook_started = time.monotonic()
        hook = threading.Thread(target=subprocess.run, args=(main["lifecycle"]["preStop"]["exec"]["command"],))
        hook.start()
        localize(http, frame_jpeg(62), during_hook)
        hook.join()
        in_flight: list = []
        sent = time.monotonic()
        flight = threading.Thread(target=localize, args=(http, photo, in_flight, scale))
        flight.start()
        time.sleep(0.2)
        signalled = time.monotonic()
        server.send_signal(signal.SIGTERM)
        grace = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
        code = server.wait(timeout=grace)
        elapsed = time.monotonic() - hook_started
        flight.join(timeout=30)
        answered = time.monotonic()
        checks.check(bool(during_hook) and during_hook[0][0] == 200, "a query during the preStop hook is answered")
        checks.check(
            bool(in_flight) and in_flight[0][0] == 200 and answered > signalled,
            f"the query in flight at SIGTERM is answered ({1000 * (signalled - sent):.0f} ms after it was sent,"
            f" answered {1000 * (answered - signalled):.0f} ms after the signal)",
        )
        checks.check(
            code == 0 and elapsed < grace, f"exits {code} {elapsed:.1f} s after the hook began (grace {grace} s)"
        )
    finally:
        if server.poll() is None:
            server.kill()
        log.close()
        if checks.failed:
            print((work / "server.log").read_text()[-3000:], file=sys.stderr)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ascore", type=Path, required=True)
    parser.add_argument("--node-modules", type=Path, required=True, help="where @kubernetes-models/* is installed")
    args = parser.parse_args()
    checks = Checks()
    kustomization, resources = load_manifests()
    check_schemas(resources, args.node_modules, checks)
    check_consistency(kustomization, resources, checks)
    work = Path(tempfile.mkdtemp(prefix="ascore-kubernetes-"))
    try:
        run_container(args, resources, work, checks)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return checks.verdict("Kubernetes", "the manifests are valid and run the server as they say")


if __name__ == "__main__":
    sys.exit(main())
