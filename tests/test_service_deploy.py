"""Settings, the focuspool-serve CLI (the image's entry command), docker files, and
the torch-free import guarantee."""

import contextlib
import fnmatch
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from clients import protocol as P
from clients.http_client import HttpPolicyClient
from service.config import DEFAULT_BUNDLE_DIR, XARM7_BUNDLE_DIR, SettingsError, load_settings
from service.testing import free_port
from training.synthetic_bundle import random_images, random_state, write_test_bundle

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


def cli_command() -> list[str]:
    """The image's ENTRYPOINT is `focuspool-serve`; use it when installed, else the module."""
    exe = shutil.which("focuspool-serve") or (
        str(Path(sys.executable).parent / "focuspool-serve")
        if (Path(sys.executable).parent / "focuspool-serve").exists() else None)
    return [exe] if exe else [sys.executable, "-m", "service.cli"]


def clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FOCUSPOOL_")}
    env.update(extra)
    return env


# --------------------------------------------------------------------------------- settings


def test_precedence_flag_env_file_default(tmp_path, monkeypatch):
    cfg = tmp_path / "serve.yaml"
    cfg.write_text("http_port: 9001\nmax_batch: 4\nbatch_window_ms: 5\nzenoh_listen: [tcp/127.0.0.1:7999]\n")
    for k in list(os.environ):
        if k.startswith("FOCUSPOOL_"):
            monkeypatch.delenv(k)
    monkeypatch.setenv("FOCUSPOOL_MAX_BATCH", "6")
    monkeypatch.setenv("FOCUSPOOL_ZENOH_CONNECT", "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447")
    s = load_settings({"http_port": 9002}, cfg)
    assert s.http_port == 9002                      # flag beats file
    assert s.max_batch == 6                         # env beats file
    assert s.batch_window_ms == 5                   # file beats default
    assert s.max_age_s == 1.0                       # default
    assert s.zenoh_listen == ["tcp/127.0.0.1:7999"]
    assert s.zenoh_connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    monkeypatch.setenv("FOCUSPOOL_ZENOH_CONNECT", '["tcp/10.0.0.3:7447"]')
    monkeypatch.setenv("FOCUSPOOL_CONFIG", str(cfg))
    s = load_settings({})
    assert s.zenoh_connect == ["tcp/10.0.0.3:7447"] and s.http_port == 9001
    js = tmp_path / "serve.json"
    js.write_text(json.dumps({"http_port": 9100, "token": "abc-def"}))
    s = load_settings({}, js)
    assert s.http_port == 9100 and s.token_value == "abc-def" and s.public_dict()["token"] == "***"
    assert s.bundle_dir == DEFAULT_BUNDLE_DIR


@pytest.mark.parametrize("overrides,field", [
    ({"http_port": 70000}, "http_port"),
    ({"max_batch": 0}, "max_batch"),
    ({"batch_window_ms": "fast"}, "batch_window_ms"),
    ({"zenoh_listen": ["localhost"]}, "zenoh_listen"),
    ({"thread_pool": "shared"}, "thread_pool"),
    ({"namespace": "a/b"}, "namespace"),
    ({"token": "has space"}, "token"),
    ({"token": "caf\u00e9-token"}, "token"),  # HTTP headers are latin-1: a UTF-8 client could never match it
    ({"seed": -1}, "seed"),
    ({"http_enabled": False, "zenoh_enabled": False}, "nothing would be served"),
])
def test_bad_settings_name_the_field(overrides, field):
    with pytest.raises(SettingsError) as exc:
        load_settings(overrides, config_file=None)
    assert field in str(exc.value)
    assert "has space" not in str(exc.value)  # secrets are not echoed


def test_bad_config_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("bogus_key: 1\n")
    with pytest.raises(SettingsError, match="bogus_key"):
        load_settings({}, bad)
    with pytest.raises(SettingsError, match="does not exist"):
        load_settings({}, tmp_path / "none.yaml")
    bad.write_text("on: 1\n")  # YAML 1.1 reads `on` as true: a clear error, not a traceback
    with pytest.raises(SettingsError, match="setting names must be strings"):
        load_settings({}, bad)


def test_cli_fails_at_start_naming_the_field(tmp_path):
    out = subprocess.run([*cli_command(), "--http-port", "99999"], capture_output=True, text=True, timeout=60,
                         env=clean_env())
    assert out.returncode == 2 and "http_port" in out.stderr
    out = subprocess.run([*cli_command(), "--check"], capture_output=True, text=True, timeout=60,
                         env=clean_env(FOCUSPOOL_MAX_AGE_S="-1"))
    assert out.returncode == 2 and "max_age_s" in out.stderr


@contextlib.contextmanager
def taken_port():
    """A loopback TCP port held by a listening socket for the block."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        yield taken.getsockname()[1]


@pytest.mark.slow  # a subprocess start of about 2 s: out of the fast subset
def test_cli_reports_a_taken_port(tmp_path):
    tb = write_test_bundle(tmp_path / "b")
    with taken_port() as port:
        for flags in (["--http-port", str(port), "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"],
                      ["--http-port", str(free_port()), "--zenoh-listen", f"tcp/127.0.0.1:{port}"]):
            out = subprocess.run([*cli_command(), "--bundle", str(tb.path), "--log-level", "error", *flags],
                                 capture_output=True, text=True, timeout=60, env=clean_env())
            assert out.returncode == 2 and str(port) in out.stderr, out.stderr  # the user's to fix
            assert "Traceback" not in out.stderr


def test_a_startup_failure_names_its_transport_and_a_fixed_http_port_is_not_swapped(tmp_path):
    import pickle

    from service.server import StartupError
    from service.testing import RunningServer

    tb = write_test_bundle(tmp_path / "b")
    with taken_port() as port:
        server = RunningServer(tb.path, http_port=port)
        with pytest.raises(StartupError) as http_failure:
            server.__enter__()
        assert http_failure.value.transport == "http" and server.http_port == port  # kept: the test asked for it
        assert f"could not start on 127.0.0.1:{port} (exit" in str(http_failure.value)
        again = pickle.loads(pickle.dumps(http_failure.value))  # kept whole across processes too
        assert (type(again), str(again), again.transport) == (StartupError, str(http_failure.value), "http")
        server = RunningServer(tb.path, zenoh_listen=[f"tcp/127.0.0.1:{port}"])
        with pytest.raises(StartupError) as zenoh_failure:  # a fixed Zenoh endpoint is kept too
            server.__enter__()
        assert zenoh_failure.value.transport == "zenoh" and str(port) in str(zenoh_failure.value)
        assert server.zenoh_port == port


def test_cli_without_bundle_explains_the_default(tmp_path):
    """An installation whose default bundle is missing (a slim build, a deleted
    directory): the real CLI, with the default location pointed at a directory that
    does not exist, says so and how to give one."""
    missing = tmp_path / "default_bundle"
    code = ("import sys, pathlib, service.config as c; c.DEFAULT_BUNDLE_DIR = pathlib.Path(sys.argv[1]); "
            "import service.server as s; s.DEFAULT_BUNDLE_DIR = c.DEFAULT_BUNDLE_DIR; "
            "from service.cli import main; sys.exit(main(['--check']))")
    out = subprocess.run([sys.executable, "-c", code, str(missing)], capture_output=True, text=True, timeout=60,
                         env=clean_env(), cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 2, out.stderr
    assert "no --bundle given and the default bundle is absent" in out.stderr and str(missing) in out.stderr
    assert "--bundle" in out.stderr


@pytest.mark.slow  # over a second: out of the fast subset
def test_the_shipped_default_bundle_loads():
    assert DEFAULT_BUNDLE_DIR.is_dir(), "the trained default bundle ships in service/default_bundle/"
    out = subprocess.run([*cli_command(), "--check"], capture_output=True, text=True, timeout=300, env=clean_env())
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["path"] == str(DEFAULT_BUNDLE_DIR) and isinstance(info["trained"], bool)


@pytest.mark.parametrize("name,steps", [("xarm7_bundle", 2), ("xarm7_bundle_ddim5", 5)])
def test_the_shipped_xarm7_bundles_load_name_their_arm_and_carry_their_closed_loop_record(name, steps):
    """The xArm7 default (the 2-step student) and the DDIM-5 teacher it was distilled from,
    kept beside it: each verifies, is for the arm's base frame, and carries its 50-episode
    record on the twin."""
    from service.bundle import verify_bundle

    path = XARM7_BUNDLE_DIR.with_name(name)
    m = verify_bundle(path)
    assert (m.action.robot, m.action.frame, m.action.rate_hz) == ("XArm7", "base", 10.0) and m.trained
    assert m.sampler.kind == "ddim" and m.sampler.steps == steps
    assert ("distilled" in m.provenance) == (steps == 2)  # the student says what it was distilled from
    size = sum(p.stat().st_size for p in path.iterdir())
    assert size < 40 * 2**20  # the design card's bundle budget
    record = m.provenance["closed_loop"]
    assert record["kind"] == "xarm_run" and record["episodes"] == 50 and record["stopped"] == 0
    assert record["successes"] == round(record["success_rate"] * 50) and record["duration_s"] == 30.0


@pytest.mark.slow  # a subprocess start of about 2 s: out of the fast subset
def test_cli_check_refuses_a_tampered_bundle(tmp_path):
    tb = write_test_bundle(tmp_path / "b")
    out = subprocess.run([*cli_command(), "--bundle", str(tb.path), "--check"], capture_output=True, text=True,
                         timeout=60, env=clean_env())
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["ok"] and info["trained"] is False and info["horizon"] == 16
    (tb.path / "encoder.onnx").write_bytes(b"x")
    out = subprocess.run([*cli_command(), "--bundle", str(tb.path), "--check"], capture_output=True, text=True,
                         timeout=60, env=clean_env())
    assert out.returncode == 2 and "encoder.onnx" in out.stderr


# --------------------------------------------------------------------------------- docker


def compose_env(environment: dict, values: dict) -> dict:
    """Resolve ${VAR:?msg} / ${VAR:-default} the way compose does; a key without a value is
    passed through from ``values`` (the shell) when set there, and left out otherwise."""
    out = {}
    for k, v in environment.items():
        if v is None:
            if values.get(k):
                out[k] = values[k]
            continue

        def sub(m):
            name, op, arg = m.group(1), m.group(2), m.group(3)
            if op == ":?":
                if not values.get(name):
                    raise KeyError(f"{name} is required: {arg}")
                return values[name]
            return values.get(name) or arg
        out[k] = re.sub(r"\$\{(\w+)(:[?-])([^}]*)\}", sub, str(v))
    return out


def test_compose_file():
    doc = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    assert "name" not in doc  # docker-compose 1.29 refuses the top-level key; docker/.env names the project
    assert "COMPOSE_PROJECT_NAME=focuspool" in (DOCKER / ".env").read_text().splitlines()
    svc = doc["services"]["policy-server"]
    env = svc["environment"]
    assert re.fullmatch(r"\$\{FOCUSPOOL_TOKEN:\?.+\}", env["FOCUSPOOL_TOKEN"])  # compose refuses to start without it
    with pytest.raises(KeyError, match="FOCUSPOOL_TOKEN"):
        compose_env(env, {})
    assert int(env["FOCUSPOOL_MAX_PAYLOAD_BYTES"]) > 0
    assert env["FOCUSPOOL_ZENOH_LISTEN"].startswith("tcp/0.0.0.0:")
    ports = {compose_env({"p": p}, {})["p"].split("/")[0] for p in svc["ports"]}
    assert ports == {"127.0.0.1:8000:8000", "7447:7447"}  # HTTP from the network goes through the proxy
    assert env["FOCUSPOOL_HTTP_PORT"] == "8000" and env["FOCUSPOOL_ZENOH_LISTEN"].endswith(":7447")
    # no bundle directory by default: the server serves the default bundle inside the image
    assert "FOCUSPOOL_BUNDLE" not in env and not svc.get("volumes")
    assert svc["build"]["dockerfile"] == "docker/Dockerfile"
    assert compose_env(svc["build"]["args"], {}) == {"BASE_IMAGE": "python:3.11-slim",
                                                     "WHEELHOUSE": "docker/wheelhouse"}
    # the environment is acceptable to the server's settings; the admin token passes through when set
    resolved = compose_env(env, {"FOCUSPOOL_TOKEN": "t0ken"})
    assert "FOCUSPOOL_ADMIN_TOKEN" not in resolved
    assert compose_env(env, {"FOCUSPOOL_TOKEN": "t0ken", "FOCUSPOOL_ADMIN_TOKEN": "adm1n"})[
        "FOCUSPOOL_ADMIN_TOKEN"] == "adm1n"
    out = subprocess.run([*cli_command(), "--print-settings"], capture_output=True, text=True, timeout=60,
                         env=clean_env(**resolved))
    assert out.returncode == 0, out.stderr
    eff = json.loads(out.stdout)
    assert eff["token"] == "***" and eff["http_host"] == "0.0.0.0" and eff["max_payload_bytes"] == 1048576
    assert eff["zenoh_listen"] == ["tcp/0.0.0.0:7447"] and eff["bundle"] is None


def test_compose_bundle_override_mounts_a_host_bundle_read_only():
    doc = yaml.safe_load((DOCKER / "compose.bundle.yaml").read_text())
    svc = doc["services"]["policy-server"]
    vol = svc["volumes"][0]
    assert vol["type"] == "bind" and vol["read_only"] is True
    assert vol["target"] == svc["environment"]["FOCUSPOOL_BUNDLE"] == "/bundle"
    assert svc["environment"]["FOCUSPOOL_BUNDLE_ROOTS"] == "/bundle"  # a reload may not read elsewhere
    # the wheelhouse directory is in git (its README), so COPY in the Dockerfile works from a fresh clone
    if (ROOT / ".git").exists():
        tracked = subprocess.run(["git", "ls-files", "docker/wheelhouse"], cwd=ROOT, capture_output=True, text=True)
        assert "docker/wheelhouse/README.md" in tracked.stdout.split()
    else:
        assert (ROOT / "docker" / "wheelhouse" / "README.md").is_file()
    with pytest.raises(KeyError, match="FOCUSPOOL_BUNDLE_DIR"):
        compose_env({"source": vol["source"]}, {})


def test_compose_proxy_fronts_the_server_with_the_tested_nginx_conf():
    doc = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    proxy, server = doc["services"]["proxy"], doc["services"]["policy-server"]
    vol = proxy["volumes"][0]
    assert (DOCKER / vol["source"]).resolve() == (DOCKER / "nginx.conf").resolve() and vol["read_only"] is True
    assert vol["target"] == "/etc/nginx/nginx.conf" and "8080:8080/tcp" in proxy["ports"]
    conf = (DOCKER / "nginx.conf").read_text()
    assert re.search(rf"server policy-server:{server['environment']['FOCUSPOOL_HTTP_PORT']}[ ;]", conf)
    assert "listen 8080;" in conf
    size = re.search(r"client_max_body_size (\d+)m;", conf).group(1)
    assert int(size) * 1024 * 1024 == int(server["environment"]["FOCUSPOOL_MAX_PAYLOAD_BYTES"])


def test_dockerfile():
    text = (DOCKER / "Dockerfile").read_text()
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
    assert lines[0] == "ARG BASE_IMAGE=python:3.11-slim"  # the default base for users
    assert [line for line in lines if line.startswith("FROM")] == ["FROM ${BASE_IMAGE} AS build", "FROM ${BASE_IMAGE}"]
    installs = [line for line in lines if "pip install" in line]
    assert installs and all("[" not in line and "torch" not in line for line in installs)  # base package only
    users = [line for line in lines if line.startswith("USER ")]
    assert users and not users[-1].split()[1].startswith(("root", "0"))
    hc = [line for line in lines if line.startswith("HEALTHCHECK")]
    assert hc and "/healthz" in text
    assert lines[-1] == 'ENTRYPOINT ["focuspool-serve"]'
    # at the context root: docker-compose 1.29 and the classic builder read only <context>/.dockerignore
    ignore = (ROOT / ".dockerignore").read_text().splitlines()
    assert ignore[ignore.index("*") + 1:].count("!service/") == 1  # everything else stays out of the context
    assert "!clients/" in ignore and "!docker/wheelhouse/" in ignore  # the server imports the wire codec from clients/


@pytest.mark.slow  # a subprocess start of about 2 s: out of the fast subset
def test_entry_command_serves_reloads_and_stops(tmp_path):
    """Run what the container runs (env from compose + Dockerfile), talk to it, SIGHUP, SIGTERM."""
    tb = write_test_bundle(tmp_path / "bundle")
    doc = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    hp, zp = free_port(), free_port()
    env = compose_env(doc["services"]["policy-server"]["environment"], {"FOCUSPOOL_TOKEN": "entry-token"})
    env.update(FOCUSPOOL_BUNDLE=str(tb.path), FOCUSPOOL_HTTP_HOST="127.0.0.1", FOCUSPOOL_HTTP_PORT=str(hp),
               FOCUSPOOL_ZENOH_LISTEN=f"tcp/127.0.0.1:{zp}", FOCUSPOOL_INTRA_OP_THREADS="1",
               FOCUSPOOL_LOG_LEVEL="warning")
    proc = subprocess.Popen(cli_command(), env=clean_env(**env), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        url = f"http://127.0.0.1:{hp}"
        deadline = time.time() + 30
        while True:
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None, proc.communicate()[1]
            assert time.time() < deadline, "server did not come up"
            time.sleep(0.1)
        assert httpx.get(url + "/readyz").status_code == 200
        rng = np.random.default_rng(0)
        c = HttpPolicyClient(url, token="entry-token")
        resp = c.act(P.ActRequest("entry", random_images(tb, rng), random_state(tb, rng)))
        assert resp.action.shape == (16, 10)
        with pytest.raises(Exception) as exc:
            HttpPolicyClient(url).act(P.ActRequest("entry", random_images(tb, rng), random_state(tb, rng)))
        assert getattr(exc.value, "code", None) == "unauthorized"
        # replace the bundle on disk, SIGHUP: the server reloads it
        write_test_bundle(tb.path, name="after_sighup")
        proc.send_signal(signal.SIGHUP)
        deadline = time.time() + 20
        while c.model()["model"]["name"] != "after_sighup":
            assert time.time() < deadline, "SIGHUP did not reload"
            time.sleep(0.1)
        assert c.act(P.ActRequest("entry", random_images(tb, rng), random_state(tb, rng))).model["name"] == \
            "after_sighup"
        c.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# --------------------------------------------------------------------------------- imports


def test_service_imports_no_torch():
    """`import service` and building the server app pull in neither torch nor our
    training/model packages (a blocker makes any such import fail loudly too)."""
    code = textwrap.dedent("""
        import sys, importlib.abc
        BLOCK = ("torch", "model", "training", "torchvision", "onnx")
        class Blocker(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCK:
                    raise ImportError("blocked import of " + name)
        sys.meta_path.insert(0, Blocker())
        import service
        assert not [m for m in sys.modules if m.split(".")[0] in BLOCK]
        from service import bundle, runtime, server, zenoh_transport, cli, config, core, local_policy
        from clients import protocol, rotation, errors
        from service.config import load_settings
        srv = server.PolicyServer(load_settings({"bundle": sys.argv[1]}, config_file=None))
        srv.load()
        assert srv.app.openapi()["paths"]["/v1/act"]
        bad = sorted(m for m in sys.modules if m.split(".")[0] in BLOCK)
        assert not bad, bad
        print("clean")
    """)
    tb_dir = Path(os.environ.get("TMPDIR", "/tmp")) / f"focuspool-import-{os.getpid()}"
    tb = write_test_bundle(tb_dir)
    try:
        out = subprocess.run([sys.executable, "-c", code, str(tb.path)], capture_output=True, text=True,
                             timeout=120, cwd=ROOT, env=clean_env())
        assert out.returncode == 0 and out.stdout.strip() == "clean", out.stderr
    finally:
        shutil.rmtree(tb_dir, ignore_errors=True)


def test_the_fleet_compose_file_runs_a_router_replicas_and_the_tested_proxy():
    doc = yaml.safe_load((DOCKER / "compose.fleet.yaml").read_text())
    router, replica, proxy = (doc["services"][k] for k in ("router", "policy-server", "proxy"))
    assert router["entrypoint"] == ["focuspool-router"] and "tcp/0.0.0.0:7447" in router["command"]
    assert router["healthcheck"]["disable"] is True  # the image's check is the server's HTTP probe
    env = replica["environment"]
    assert env["FOCUSPOOL_ZENOH_CONNECT"] == "tcp/router:7447" and env["FOCUSPOOL_REQUIRE_HISTORY"] == "true"
    assert "ports" not in replica  # scaled: robots reach it through the router and the proxy only
    assert env["FOCUSPOOL_TOKEN"].startswith("${FOCUSPOOL_TOKEN:?")
    conf = (DOCKER / "nginx.conf").read_text()
    assert re.search(rf"server policy-server:{env['FOCUSPOOL_HTTP_PORT']}[ ;]", conf)  # every replica an upstream
    assert "non_idempotent" in conf  # a request goes on to the next replica when one fails
    vol = proxy["volumes"][0]
    assert (DOCKER / vol["source"]).resolve() == (DOCKER / "nginx.conf").resolve()
    size = re.search(r"client_max_body_size (\d+)m;", conf).group(1)
    assert int(size) * 1024 * 1024 == int(env["FOCUSPOOL_MAX_PAYLOAD_BYTES"])
    # the TLS override: the proxy's part lands where nginx.conf includes it; Zenoh goes tls/
    tls = yaml.safe_load((DOCKER / "compose.tls.yaml").read_text())["services"]
    include = re.search(r"include (/etc/nginx/focuspool-tls\*\.conf);", conf).group(1)
    mount = next(v for v in tls["proxy"]["volumes"] if v["source"] == "./nginx-tls.conf")
    assert fnmatch.fnmatch(mount["target"], include) and "8443:8443/tcp" in tls["proxy"]["ports"]
    assert "listen 8443 ssl;" in (DOCKER / "nginx-tls.conf").read_text()
    assert "tls/0.0.0.0:7447" in tls["router"]["command"]
    assert tls["policy-server"]["environment"]["FOCUSPOOL_ZENOH_CONNECT"] == "tls/router:7447"
