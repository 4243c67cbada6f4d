"""Real servers for tests and benchmarks: a PolicyServer in this process (uvicorn on
127.0.0.1 and a Zenoh peer on loopback) or ``focuspool-serve`` in a subprocess, free ports,
a robot-side Zenoh session, and reading samples out of ``/metrics``. Torch-free; httpx (a dev
dependency) is imported only by the helpers that poll over HTTP."""

from __future__ import annotations

import os
import subprocess
import sys
import time


def free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RunningServer:
    """A real PolicyServer (uvicorn on 127.0.0.1 + a Zenoh peer on loopback tcp) in this process."""

    def __init__(self, bundle_path, **overrides):
        self._fixed_http_port = overrides.pop("http_port", None)
        self._fixed_zenoh = overrides.pop("zenoh_listen", None)
        self._bundle, self._overrides = bundle_path, overrides
        self._build()

    def _build(self) -> None:
        from service.config import load_settings
        from service.server import PolicyServer

        self.http_port = self._fixed_http_port or free_port()
        if self._fixed_zenoh:
            self.zenoh_endpoint = self._fixed_zenoh[0]
            self.zenoh_port = int(self.zenoh_endpoint.rsplit(":", 1)[1])
        else:
            self.zenoh_port = free_port()
            self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        settings = dict(bundle=str(self._bundle), http_host="127.0.0.1", http_port=self.http_port,
                        zenoh_listen=self._fixed_zenoh or [self.zenoh_endpoint], zenoh_multicast_scouting=False,
                        log_level="warning", warmup_runs=1, namespace="test")
        settings.update(self._overrides)
        self.settings = load_settings(settings, config_file=None)
        self.server = PolicyServer(self.settings)
        self.url = f"http://127.0.0.1:{self.http_port}"

    def __enter__(self):
        from service.server import StartupError

        for attempt in range(3):
            try:
                self.server.start_background()
                return self
            except StartupError as exc:
                # A port free_port() found free can be taken before the server binds it (an
                # outgoing connection's ephemeral port, on a busy machine): try fresh ones;
                # a port the test fixed is kept, and its own failure is the test's to see.
                fixed = {"http": self._fixed_http_port, "zenoh": self._fixed_zenoh}.get(exc.transport)
                if attempt == 2 or fixed:
                    raise
                self._build()
        raise AssertionError("unreachable")

    def __exit__(self, *exc):
        self.server.stop()


def zenoh_router(endpoint: str):
    """A Zenoh router session listening on ``endpoint`` (``focuspool-router``'s config)."""
    import zenoh

    from service.zenoh_router import router_config

    return zenoh.open(router_config([endpoint]))


def zenoh_peer(endpoint: str):
    """A robot-side Zenoh session: peer mode, connects to the server, multicast scouting off."""
    import zenoh

    from clients.zenoh_client import zenoh_client_config

    return zenoh.open(zenoh_client_config([endpoint]))


def serve_subprocess(http_port, zenoh_port, bundle, token, *extra: str):
    """``focuspool-serve`` in its own process group (so a test can kill -9 it), ready;
    ``extra``: more command-line settings (``--zenoh-connect``, ``--server-id``)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("FOCUSPOOL_")}
    cmd = [sys.executable, "-m", "service.cli", "--bundle", str(bundle), "--http-port", str(http_port),
           "--http-host", "127.0.0.1",
           "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}", "--no-zenoh-multicast-scouting", "--token", token,
           "--namespace", "test", "--log-level", "warning", *extra]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    import httpx

    deadline = time.time() + 90
    while True:
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        try:
            if httpx.get(f"http://127.0.0.1:{http_port}/readyz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        assert time.time() < deadline, "server did not come up"
        time.sleep(0.2)


def served_ok(http_port) -> int:
    """Act requests the server has answered with a chunk (from /metrics)."""
    import httpx

    text = httpx.get(f"http://127.0.0.1:{http_port}/metrics", timeout=10).text
    return int(sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
                   if line.startswith("focuspool_requests_total{") and 'outcome="ok"' in line))


def metric_value(text: str, sample: str, **labels: str) -> float | None:
    """The value of one sample of a /metrics text (labels matched exactly, in any order), or
    None when the server did not export it; parsed with prometheus-client's own parser."""
    from prometheus_client.parser import text_string_to_metric_families

    for family in text_string_to_metric_families(text):
        for s in family.samples:
            if s.name == sample and s.labels == labels:
                return float(s.value)
    return None


def make_test_pki(directory) -> dict[str, str]:
    """A throwaway CA and a certificate it signed for 127.0.0.1 / localhost, plus a second,
    unrelated CA (openssl on the PATH): paths ``ca``, ``cert``, ``key``, ``other_ca``."""
    from pathlib import Path

    d = Path(directory)

    def run(*args):
        subprocess.run(["openssl", *map(str, args)], check=True, capture_output=True)

    def ca(name):
        key, cert = d / f"{name}-ca.key", d / f"{name}-ca.pem"
        run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", key,
            "-out", cert, "-days", "2", "-subj", f"/CN={name} test CA")
        return key, cert

    ca_key, ca_cert = ca("lab")
    _, other = ca("other")
    key, csr, cert, ext = d / "server.key", d / "server.csr", d / "server.pem", d / "server.ext"
    run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", key, "-out", csr,
        "-subj", "/CN=localhost")
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n")
    run("x509", "-req", "-in", csr, "-CA", ca_cert, "-CAkey", ca_key, "-CAcreateserial", "-out", cert, "-days", "2",
        "-extfile", ext)
    return {"ca": str(ca_cert), "cert": str(cert), "key": str(key), "other_ca": str(other)}
