"""docker/nginx.conf with a real nginx in front of a real server: slow clients
(half a request line, headers without their body, a silent connection) are closed
within the proxy's timeouts, the number of connections is bounded, the proxy's own
refusals are the JSON error object, and a well-behaved client keeps being served
throughout. The file is used as shipped, except the lines marked ``# test:``."""

import re
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients import protocol as P
from service.testing import RunningServer, free_port, make_test_pki, serve_subprocess
from training.synthetic_bundle import random_images, random_state, write_test_bundle

CONF = Path(__file__).resolve().parents[1] / "docker" / "nginx.conf"
TLS_CONF = CONF.with_name("nginx-tls.conf")
TOKEN = "proxy-token"
MSG = {"Content-Type": "application/msgpack", "Authorization": f"Bearer {TOKEN}"}
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
# scripts/setup.sh installs nginx-light where it runs as root with apt; elsewhere these
# tests cannot run and say so
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(NGINX is None, reason="nginx is not installed (apt-get install nginx-light)")]


def conf_seconds(name: str) -> float:
    return float(re.search(rf"^\s*{name} (\d+)s;", CONF.read_text(), re.M).group(1))


class Proxy:
    def __init__(self, tmp: Path, upstream_port: int | list[int], worker_connections: int | None = None,
                 pki: dict | None = None):
        self.port = free_port()
        self.tls_port = free_port()
        text = CONF.read_text()
        ports = [upstream_port] if isinstance(upstream_port, int) else list(upstream_port)
        line = re.search(r"server policy-server:8000([^;]*);", text)
        assert line, "the upstream line"
        swaps = {  # the shipped line's parameters stay; several replicas: one line each
            line.group(0): "\n        ".join(f"server 127.0.0.1:{p}{line.group(1)};" for p in ports),
            r"listen 8080;": f"listen 127.0.0.1:{self.port};",
            r"pid /tmp/nginx.pid;": f"pid {tmp}/nginx.pid;",
            r"include /etc/nginx/focuspool-tls*.conf;": f"include {tmp}/focuspool-tls*.conf;",
        }
        if pki is not None:  # the shipped TLS part, with the test's certificate and port
            tls = TLS_CONF.read_text()
            for old, new in {"listen 8443 ssl;": f"listen 127.0.0.1:{self.tls_port} ssl;",
                             "/etc/nginx/tls/server.pem": pki["cert"], "/etc/nginx/tls/server.key": pki["key"]}.items():
                assert tls.count(old) == 1, old
                tls = tls.replace(old, new)
            (tmp / "focuspool-tls.conf").write_text(tls)
        for old, new in swaps.items():
            assert text.count(old) == 1, old
            text = text.replace(old, new)
        text = re.sub(r"/tmp/nginx-(\w+);", lambda m: f"{tmp}/nginx-{m.group(1)};", text)
        if worker_connections is not None:
            text = text.replace("worker_connections 512;", f"worker_connections {worker_connections};")
        (tmp / "nginx.conf").write_text(text)
        self.proc = subprocess.Popen([NGINX, "-p", str(tmp), "-c", str(tmp / "nginx.conf"), "-g", "daemon off;"],
                                     stderr=subprocess.PIPE)
        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.time() + 20
        while True:
            assert self.proc.poll() is None, self.proc.stderr.read().decode()[-2000:]
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                break
            except OSError:
                assert time.time() < deadline
                time.sleep(0.05)

    def close(self):
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("proxy") / "bundle")


@pytest.fixture(scope="module")
def srv(tb):
    # max_age_s is widened because these tests are about the proxy's timeouts, not about
    # freshness. Once, on a loaded 2-core CI machine, one of these requests got a 422; the
    # body is valid and the same every time, so the only 422 it can get is "stale" (over
    # the default second between encoding and the server's check), which says nothing
    # about the proxy. Freshness has its own tests in test_service_core.py.
    with RunningServer(tb.path, token=TOKEN, zenoh_enabled=False, max_age_s=30.0) as s:
        yield s


@pytest.fixture()
def proxy(srv, tmp_path):
    p = Proxy(tmp_path, srv.http_port)
    yield p
    p.close()


def post_ok(c: httpx.Client, tb) -> float:
    """One well-behaved request through the proxy; its round trip in seconds."""
    t = time.perf_counter()
    r = c.post("/v1/act", content=good_body(tb), headers=MSG)
    took = time.perf_counter() - t
    assert r.status_code == 200, (r.status_code, r.text[:500], round(took, 3))
    return took


def good_body(tb):
    """A fresh request (its timestamp is now: the server refuses stale ones)."""
    rng = np.random.default_rng(2)
    return P.encode_request(P.ActRequest(session_id="behaved", images=random_images(tb, rng),
                                         state=random_state(tb, rng)), "msgpack")


def _closed_after(sock: socket.socket, limit: float) -> float | None:
    """Seconds until the peer closes (recv returns b'' or the connection resets)."""
    t0 = time.monotonic()
    sock.settimeout(limit)
    try:
        while sock.recv(4096):
            pass
    except (ConnectionResetError, BrokenPipeError):
        pass
    except socket.timeout:
        return None
    return time.monotonic() - t0


def test_slow_clients_are_closed_within_the_timeouts_while_others_are_served(proxy, tb):
    header_s, body_s = conf_seconds("client_header_timeout"), conf_seconds("client_body_timeout")
    with httpx.Client(base_url=proxy.url, timeout=10) as c:
        baseline = [post_ok(c, tb) for _ in range(10)]
        openings = {
            "half request line": b"POST /v1/act HT",
            "headers, no body": (f"POST /v1/act HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                                 "Content-Type: application/msgpack\r\nContent-Length: 5000\r\n\r\n").encode(),
            "silent": b"",
        }
        results: dict[str, list[float | None]] = {name: [] for name in openings}

        def slow(name, data):
            s = socket.create_connection(("127.0.0.1", proxy.port))
            if data:
                s.sendall(data)
            results[name].append(_closed_after(s, max(header_s, body_s) + 5))  # every connection is checked
            s.close()

        threads = [threading.Thread(target=slow, args=kv) for kv in openings.items() for _ in range(5)]
        for t in threads:
            t.start()
        during, t_end = [], time.monotonic() + max(header_s, body_s)
        while time.monotonic() < t_end:
            during.append(post_ok(c, tb))
        for t in threads:
            t.join()
    for name, times in results.items():
        limit = body_s if name == "headers, no body" else header_s
        assert len(times) == 5, (name, times)
        for took in times:
            assert took is not None and limit - 0.5 <= took <= limit + 1.5, (name, times)
    # the well-behaved client was served all along, at its usual speed
    assert len(during) >= 10
    # a proxy that stalled behind the slow clients would show whole seconds; the floor keeps
    # background noise on a shared machine from failing it
    assert np.median(during) <= max(3 * np.median(baseline), 0.25), (np.median(during), np.median(baseline),
                                                                      max(during))


def test_connections_beyond_the_bound_are_refused_and_service_resumes(srv, tb, tmp_path):
    proxy = Proxy(tmp_path, srv.http_port, worker_connections=12)
    held = []
    try:
        for _ in range(30):  # far more than the proxy will hold
            s = socket.create_connection(("127.0.0.1", proxy.port), timeout=2)
            held.append(s)
        time.sleep(0.5)
        alive = 0
        for s in held:
            s.setblocking(False)
            try:
                alive += s.recv(1) != b""
            except BlockingIOError:
                alive += 1  # still open, nothing to read
            except OSError:
                pass
        assert 4 <= alive <= 12, alive  # it holds connections, but no more than its bound
    finally:
        for s in held:
            s.close()
    time.sleep(0.5)
    try:
        with httpx.Client(base_url=proxy.url, timeout=10) as c:
            post_ok(c, tb)
    finally:
        proxy.close()


def test_the_proxys_own_refusals_are_the_json_error_object(proxy, tmp_path):
    with httpx.Client(base_url=proxy.url, timeout=10) as c:
        r = c.post("/v1/act", content=b"\0" * (3 * 1024 * 1024), headers=MSG)
        assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"
        r = c.get("/v1/model", headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200 and r.json()["model"]  # the server's own answers pass through
        r = c.post("/v1/act", content=b"{", headers={**MSG, "Content-Type": "application/json"})
        assert r.status_code == 400 and r.json()["error"]["code"] == "bad_request"
    (tmp_path / "dead").mkdir()
    dead = Proxy(tmp_path / "dead", free_port())  # nothing listens behind it
    try:
        r = httpx.get(dead.url + "/readyz", timeout=10)
        assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready" and r.headers["retry-after"] == "1"
    finally:
        dead.close()


def test_a_loopback_server_behind_the_proxy_answers_the_names_in_allowed_hosts(tb, tmp_path):
    # nginx passes the robot's Host on; the server's guard against DNS rebinding answers
    # loopback names and allowed_hosts only, with its JSON error passed through the proxy
    with RunningServer(tb.path, token=TOKEN, zenoh_enabled=False, allowed_hosts=["policy.lab"]) as s:
        proxy = Proxy(tmp_path, s.http_port)
        try:
            with httpx.Client(base_url=proxy.url, timeout=10) as c:
                r = c.post("/v1/act", content=good_body(tb), headers={**MSG, "Host": f"policy.lab:{proxy.port}"})
                assert r.status_code == 200, r.text[:300]
                r = c.post("/v1/act", content=good_body(tb), headers={**MSG, "Host": "other.lab"})
                assert r.status_code == 400 and r.json()["error"]["field"] == "host", r.text[:300]
                post_ok(c, tb)  # Host: 127.0.0.1:<port>
        finally:
            proxy.close()


def test_replicas_behind_the_proxy_keep_robots_served_when_one_is_killed(tb, srv, tmp_path):
    """Two servers as the upstreams of the shipped file; requests that carry their
    history are whole, so they may go to either. One server is killed with SIGKILL
    between requests and in the middle of them: every request still gets its chunk."""
    import os
    import signal
    import threading

    port = free_port()
    victim = serve_subprocess(port, free_port(), tb.path, TOKEN, "--max-age-s", "30", "--no-zenoh-enabled")
    proxy = Proxy(tmp_path, [srv.http_port, port])
    rng = np.random.default_rng(4)
    earlier = P.HistoryFrame(images=random_images(tb, rng), state=random_state(tb, rng))
    try:
        statuses: list[int] = []
        stop = threading.Event()

        def robot():
            with httpx.Client(base_url=proxy.url, timeout=10) as c:
                while not stop.is_set():
                    body = P.encode_request(P.ActRequest(session_id="fleet-arm", images=random_images(tb, rng),
                                                         state=random_state(tb, rng), history=[earlier]))
                    statuses.append(c.post("/v1/act", content=body, headers=MSG).status_code)

        threads = [threading.Thread(target=robot) for _ in range(3)]
        for t in threads:
            t.start()
        time.sleep(1.5)
        served_before = len(statuses)
        os.killpg(victim.pid, signal.SIGKILL)
        time.sleep(2.0)
        stop.set()
        for t in threads:
            t.join(20)
        assert served_before > 5 and len(statuses) > served_before + 5
        assert set(statuses) == {200}, {s: statuses.count(s) for s in set(statuses)}
    finally:
        proxy.close()
        if victim.poll() is None:
            os.killpg(victim.pid, signal.SIGKILL)
        victim.wait()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make the test's certificates")
def test_https_at_the_proxy_with_the_shipped_tls_part(tb, srv, tmp_path):
    """docker/nginx-tls.conf included as compose.tls.yaml mounts it: robots that trust the
    CA are served over HTTPS, the token inside TLS; one that trusts another CA is
    refused in the handshake; the plain port keeps working beside it."""
    import ssl

    pki = make_test_pki(tmp_path)
    (tmp_path / "nginx").mkdir()
    proxy = Proxy(tmp_path / "nginx", srv.http_port, pki=pki)
    try:
        url = f"https://127.0.0.1:{proxy.tls_port}"
        with httpx.Client(base_url=url, timeout=10, verify=ssl.create_default_context(cafile=pki["ca"])) as c:
            post_ok(c, tb)
            assert c.post("/v1/act", content=good_body(tb), headers={**MSG, "Authorization": "Bearer no"}
                          ).status_code == 401
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            with httpx.Client(base_url=url, timeout=10,
                              verify=ssl.create_default_context(cafile=pki["other_ca"])) as c:
                c.get("/healthz")
        with httpx.Client(base_url=proxy.url, timeout=10) as c:
            post_ok(c, tb)
    finally:
        proxy.close()
