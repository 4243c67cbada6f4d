"""`docker compose up policy-server` for real: build the image from this checkout, bring the
service up with the compose file as a user would (from docker/, token required, no bundle
directory: the image's own default bundle), then talk to it from the host over HTTP and
Zenoh, reload it with SIGHUP, and check that it is locked down.

Needs a Docker engine, compose (v2 plugin or Debian's docker-compose 1.29), a base image and,
offline, a wheelhouse of the server's dependencies: the fixture runs
`scripts/container_prereqs.sh`, which provides them on a machine without a container registry
(cached: seconds after the first run). Where they cannot be had the tests skip and say why."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients import protocol as P
from clients.http_client import HttpPolicyClient
from clients.zenoh_client import ZenohPolicyClient
from service.config import DEFAULT_BUNDLE_DIR
from service.testing import free_port

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
IMAGE = "focuspool/policy-server:0.1.0"
LOCAL_BASE = "focuspool/base:bookworm"
TOKEN = "container-test-token"
IMAGE_SIZE_TARGET_MB = 400


def _run(cmd: list[str], timeout: float = 60, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)


def _compose_command() -> list[str] | None:
    if shutil.which("docker") and _run(["docker", "compose", "version"]).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def _why_no_engine() -> str | None:
    if not shutil.which("docker"):
        return "no docker CLI (scripts/container_prereqs.sh installs Debian's docker.io)"
    info = _run(["docker", "info", "--format", "{{.ServerVersion}}"], timeout=30)
    if info.returncode != 0:
        return ("the Docker engine is not reachable (`docker info`: "
                f"{(info.stderr or info.stdout).strip().splitlines()[-1:]}); scripts/container_prereqs.sh starts it")
    if _compose_command() is None:
        return "neither `docker compose` nor `docker-compose` is installed (scripts/container_prereqs.sh)"
    return None


def _base_image() -> str | None:
    """The base to build on: FOCUSPOOL_BASE_IMAGE, else the local debootstrap base, else a
    python:3.11-slim that is already present (nothing can be pulled here)."""
    if os.environ.get("FOCUSPOOL_BASE_IMAGE"):
        return os.environ["FOCUSPOOL_BASE_IMAGE"]
    for name in (LOCAL_BASE, "python:3.11-slim"):
        if _run(["docker", "image", "inspect", name]).returncode == 0:
            return name
    return None


class Deployment:
    def __init__(self, compose: list[str], env: dict, http_port: int, zenoh_port: int, container: str):
        self.compose, self.env, self.container = compose, env, container
        self.url = f"http://127.0.0.1:{http_port}"
        self.zenoh = f"tcp/127.0.0.1:{zenoh_port}"

    def compose_run(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        return _run([*self.compose, *args], timeout=timeout, cwd=DOCKER, env=self.env)

    def inspect(self) -> dict:
        out = _run(["docker", "inspect", self.container])
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)[0]

    def exec(self, *cmd: str) -> subprocess.CompletedProcess:
        return _run(["docker", "exec", self.container, *cmd])

    def logs(self) -> str:
        return self.compose_run("logs", "--tail", "40", "policy-server").stdout[-4000:]


def _prerequisites() -> str | None:
    """Run scripts/container_prereqs.sh (engine, compose, local base, wheelhouse; each step is
    skipped when done, so this takes seconds after the first time). None when ready, else why not."""
    try:
        out = _run(["bash", str(ROOT / "scripts" / "container_prereqs.sh")], timeout=1800, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return "scripts/container_prereqs.sh did not finish in 30 min"
    if out.returncode != 0:
        lines = [line for line in out.stderr.splitlines() if line.startswith("container-prereqs:")]
        return "; ".join(lines[-2:]) or f"scripts/container_prereqs.sh exited {out.returncode}"
    return None


@pytest.fixture(scope="module")
def deployment():
    why = _prerequisites() or _why_no_engine()
    if why:
        pytest.skip(why)
    base = _base_image()
    if base is None:
        pytest.skip(f"no base image: {LOCAL_BASE} is missing and python:3.11-slim cannot be pulled here "
                    "(scripts/container_prereqs.sh builds the local one)")
    compose = _compose_command()
    http_port, zenoh_port = free_port(), free_port()
    # The user's shell, as `cd docker && FOCUSPOOL_TOKEN=... docker compose up policy-server` sees it;
    # a project of its own so a user's running deployment is left alone.
    env = {k: v for k, v in os.environ.items() if not k.startswith(("FOCUSPOOL_", "COMPOSE_"))}
    env.update(FOCUSPOOL_TOKEN=TOKEN, FOCUSPOOL_BASE_IMAGE=base, COMPOSE_PROJECT_NAME=f"focuspooltest{os.getpid()}",
               FOCUSPOOL_HTTP_HOST_PORT=str(http_port), FOCUSPOOL_ZENOH_HOST_PORT=str(zenoh_port),
               FOCUSPOOL_INTRA_OP_THREADS="1")
    build = _run([*compose, "build", "policy-server"], timeout=1200, cwd=DOCKER, env=env)
    assert build.returncode == 0, (build.stdout + build.stderr)[-4000:]
    up = _run([*compose, "up", "-d", "policy-server"], timeout=300, cwd=DOCKER, env=env)
    try:
        assert up.returncode == 0, (up.stdout + up.stderr)[-4000:]
        cid = _run([*compose, "ps", "-q", "policy-server"], cwd=DOCKER, env=env).stdout.strip()
        assert cid, "compose started no policy-server container"
        dep = Deployment(compose, env, http_port, zenoh_port, cid)
        # the image's HEALTHCHECK (GET /healthz inside the container) must report healthy
        deadline = time.monotonic() + 120
        while True:
            state = dep.inspect()["State"]
            health = state.get("Health", {}).get("Status")
            if health == "healthy":
                break
            assert state["Running"], f"the container exited: {state}\n{dep.logs()}"
            assert time.monotonic() < deadline, f"not healthy after 120 s (health {health})\n{dep.logs()}"
            time.sleep(1)
        yield dep
    finally:
        _run([*compose, "down", "--timeout", "10"], timeout=120, cwd=DOCKER, env=env)


def _request(session: str, rng: np.random.Generator) -> P.ActRequest:
    """An observation shaped as the default bundle asks (read from the host's copy of it)."""
    m = json.loads((DEFAULT_BUNDLE_DIR / "manifest.json").read_text())
    images = {c["name"]: rng.integers(0, 256, (*c["image_hw"], 3), dtype=np.uint8) for c in m["cameras"]}
    state = {s["key"]: rng.normal(0, 0.3, s["dim"]).astype(np.float32) for s in m["state"]}
    return P.ActRequest(session, images, state)


def _reloads(url: str) -> float:
    text = httpx.get(url + "/metrics", timeout=5).text
    return sum(float(v) for v in re.findall(r'^focuspool_reloads_total\{outcome="ok"\} (\S+)$', text, re.M))


def test_serves_the_image_default_bundle_over_http_and_zenoh_with_the_token(deployment):
    assert httpx.get(deployment.url + "/readyz", timeout=5).status_code == 200
    assert httpx.get(deployment.url + "/ui", timeout=5).status_code == 404  # the operator page is off here
    rng = np.random.default_rng(0)
    http = HttpPolicyClient(deployment.url, token=TOKEN)
    try:
        resp = http.act(_request("container-http", rng))
        manifest = json.loads((DEFAULT_BUNDLE_DIR / "manifest.json").read_text())
        assert resp.action.shape == (manifest["horizon"], 10) and np.isfinite(resp.action).all()
        assert resp.model["name"] == manifest["name"] and resp.model["trained"] is True
        with pytest.raises(Exception) as exc:
            HttpPolicyClient(deployment.url).act(_request("container-http", rng))
        assert getattr(exc.value, "code", None) == "unauthorized"
    finally:
        http.close()
    z = ZenohPolicyClient([deployment.zenoh], namespace="default", token=TOKEN, timeout=10)
    try:
        resp = z.act(_request("container-zenoh", rng))
        assert resp.action.shape[1] == 10 and np.isfinite(resp.action).all()
    finally:
        z.close()
    metrics = httpx.get(deployment.url + "/metrics", timeout=5).text
    assert re.search(r'^focuspool_requests_total\{[^}]*transport="zenoh_query"[^}]*\} [1-9]', metrics, re.M), \
        metrics[:2000]


def test_sighup_reloads_the_bundle(deployment):
    before = _reloads(deployment.url)
    out = deployment.compose_run("kill", "-s", "SIGHUP", "policy-server")
    assert out.returncode == 0, out.stderr
    deadline = time.monotonic() + 60
    while _reloads(deployment.url) < before + 1:
        assert time.monotonic() < deadline, f"no reload after SIGHUP\n{deployment.logs()}"
        time.sleep(0.5)
    assert httpx.get(deployment.url + "/readyz", timeout=5).status_code == 200


def test_runs_unprivileged_read_only_without_capabilities_or_torch(deployment):
    info = deployment.inspect()
    assert info["Config"]["User"] == "10001:10001"
    host = info["HostConfig"]
    assert host["ReadonlyRootfs"] is True and "ALL" in host["CapDrop"]
    assert "no-new-privileges:true" in host["SecurityOpt"]
    assert deployment.exec("id", "-u").stdout.strip() == "10001"
    # the server process holds no capability at all
    status = deployment.exec("cat", "/proc/1/status").stdout
    assert re.search(r"^CapEff:\s+0+$", status, re.M) and re.search(r"^CapPrm:\s+0+$", status, re.M), status
    wrote = deployment.exec("python", "-c", "open('/opt/focuspool/x', 'w')")
    assert wrote.returncode != 0 and "Read-only file system" in wrote.stderr
    torch = deployment.exec("python", "-c", "import importlib.util; print(importlib.util.find_spec('torch'))")
    assert torch.returncode == 0 and torch.stdout.strip() == "None"


def test_image_size_is_reported(deployment, capsys):
    size = int(_run(["docker", "image", "inspect", "--format", "{{.Size}}", IMAGE]).stdout.strip())
    base = deployment.env["FOCUSPOOL_BASE_IMAGE"]
    with capsys.disabled():
        print(f"\nimage {IMAGE} on {base}: {size / 1e6:.0f} MB (target <= {IMAGE_SIZE_TARGET_MB} MB: "
              f"{'met' if size <= IMAGE_SIZE_TARGET_MB * 1e6 else 'MISSED'})")
    assert size > 50e6  # a real image with the server in it, not an empty one
