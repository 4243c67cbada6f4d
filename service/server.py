"""The policy server: one process, one inference core, HTTP (FastAPI + uvicorn) and Zenoh.

    server = PolicyServer(load_settings({"bundle": "bundles/lift"}))
    server.run()                 # blocking; SIGHUP hot-reloads, SIGINT/SIGTERM stop
    # or, e.g. in tests:
    server.start_background(); ...; server.stop()

The HTTP API (routes, tokens, error bodies, the OpenAPI document) is built by
``service/http_app.py``; the Zenoh transport is ``service/zenoh_transport.py``.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any

from clients import protocol as P

from . import PROTOCOL_VERSION, __version__
from .bundle import BundleError
from .config import DEFAULT_BUNDLE_DIR, ServeSettings
from .core import InferenceCore, ReloadError
from .http_app import ServerParts, create_app
from .live_view import LiveView
from .metrics import ServiceMetrics
from .runtime import PolicyRuntime

log = logging.getLogger(__name__)


class StartupError(OSError):
    """The server cannot start its transports (a port or endpoint taken, a bad Zenoh
    config): the user's to fix, so the CLI reports it in one line (exit 2). ``transport``
    says which one failed: "zenoh" or "http"."""

    def __init__(self, message: str, transport: str) -> None:
        super().__init__(message)
        self.transport = transport

    def __reduce__(self):  # pickled and copied with its transport (OSError's would drop it)
        return type(self), (str(self), self.transport)


# ---------------------------------------------------------------------------------------
# server
# ---------------------------------------------------------------------------------------


class PolicyServer:
    def __init__(self, settings: ServeSettings):
        self.settings = settings
        self.metrics = ServiceMetrics()
        self.live_view = LiveView(settings.ui_sessions) if settings.ui else None
        self.core = InferenceCore(
            None, self._make_runtime,
            batch_window_ms=settings.batch_window_ms, max_batch=settings.max_batch, max_queue=settings.max_queue,
            max_age_s=settings.max_age_s, metrics=self.metrics, live_view=self.live_view,
            require_history=settings.require_history,
        )
        self.zenoh = None
        self.app = create_app(ServerParts(settings=settings, core=self.core, metrics=self.metrics,
                                          model_info=self.model_info, reload=self.reload, fleet=self.fleet,
                                          live_view=self.live_view))
        self._uvicorn = None
        self._http_thread: threading.Thread | None = None
        self.started_at = time.time()

    # -- model --------------------------------------------------------------------------------
    def _make_runtime(self, path: Path) -> PolicyRuntime:
        s = self.settings
        path = Path(path)
        if not path.exists() and path.resolve() == DEFAULT_BUNDLE_DIR:
            raise BundleError(
                f"no --bundle given and the default bundle is absent ({DEFAULT_BUNDLE_DIR} does not exist). "
                "Pass --bundle DIR / FOCUSPOOL_BUNDLE, or export one there with focuspool-export.")
        rt = PolicyRuntime(
            path, intra_op_threads=s.intra_op_threads, inter_op_threads=s.inter_op_threads,
            allow_spinning=s.allow_spinning, thread_pool=s.thread_pool, max_sessions=s.max_sessions,
            session_ttl_s=s.session_ttl_s or None, max_batch=s.max_batch, seed=s.seed,
        )
        if s.warmup_runs:
            rt.warmup(s.warmup_runs)
        else:
            rt.warmed = True  # nothing asked for; ready as loaded
        return rt

    def load(self) -> PolicyRuntime:
        """Load, verify and warm the configured bundle (raises ``BundleError``)."""
        rt = self._make_runtime(self.settings.bundle_dir)
        self.core.install(rt)
        return rt

    def reload(self, bundle_dir: str | Path | None = None) -> dict:
        return self.core.reload(bundle_dir)

    def model_info(self) -> dict:
        rt = self.core.runtime
        s = self.settings
        info: dict[str, Any] = {
            "trained": None if rt is None else rt.trained,
            "model": None if rt is None else rt.info(),
            "manifest": None if rt is None else rt.manifest.model_dump(mode="json"),
            "last_reload": self.core.last_reload,
            "server": {
                "version": __version__, "protocol_version": PROTOCOL_VERSION, "server_id": s.server_id,
                "namespace": s.namespace, "started_at": self.started_at,
                "http": s.http_enabled, "zenoh": s.zenoh_enabled,
                "zenoh_keys": {"act": P.act_key(s.namespace), "model": P.model_key(s.namespace),
                               "obs": P.obs_key(s.namespace, "<robot_id>"),
                               "action": P.action_key(s.namespace, "<robot_id>"),
                               "error": P.error_key(s.namespace, "<robot_id>"),
                               "replica": P.replica_act_key(s.namespace, s.server_id)},
                "max_payload_bytes": s.max_payload_bytes, "max_age_s": s.max_age_s,
                "batch_window_ms": s.batch_window_ms, "max_batch": s.max_batch,
                "auth": s.token is not None,
            },
        }
        return info

    def status(self) -> dict:
        """This replica at a glance, for the fleet view (``GET /v1/fleet``): identity,
        model, where its HTTP API listens, and its load."""
        s, rt = self.settings, self.core.runtime
        return {
            "server_id": s.server_id, "started_at": self.started_at, "ready": rt is not None and not self.core.draining,
            "model": None if rt is None else {"name": rt.name, "version": rt.version},
            "http": {"host": s.http_host, "port": s.http_port} if s.http_enabled else None,
            "requests_ok": self.metrics.served_ok(), "queue_depth": self.core.queue_depth(),
            "batches": self.core.batches,
            "sessions": 0 if rt is None else rt.session_count(),
            "encoder_frames": 0 if rt is None else rt.stats.encoder_frames,
            "cached_frames": 0 if rt is None else rt.stats.cached_frames,
        }

    def fleet(self, timeout: float = 1.0) -> dict:
        """Every live replica's status (this one's included), gathered over Zenoh."""
        replicas = [] if self.zenoh is None else self.zenoh.gather_status(timeout)
        if not any(r.get("server_id") == self.settings.server_id for r in replicas):
            replicas.append(self.status())  # Zenoh off, or this replica's own reply was late
        return {"this": self.settings.server_id, "namespace": self.settings.namespace,
                "replicas": sorted(replicas, key=lambda r: str(r.get("server_id")))}

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        """Load the model and start the core and Zenoh (HTTP is ``run``'s or
        ``start_background``'s). Raises ``BundleError`` if the bundle is refused."""
        if self.core.runtime is None:
            self.load()
        self.core.start()
        self.metrics.ready.set(1)
        if self.settings.zenoh_enabled and self.zenoh is None:
            from .zenoh_transport import ZenohTransport

            transport = ZenohTransport(self.core, self.settings, self.model_info, self.status)
            try:
                transport.start()
            except Exception as exc:  # zenoh.ZError: endpoint taken, bad config file, ...
                transport.stop()
                self.core.stop()
                raise StartupError(f"cannot start Zenoh (listen {self.settings.zenoh_listen}): {exc}",
                                   "zenoh") from None
            self.zenoh = transport

    def drain(self) -> bool:
        """The shutdown sequence's first half: ``/readyz`` turns 503 and new requests are
        refused (``not_ready``), then the requests in flight finish, for at most
        ``shutdown_timeout_s``. True if all of them finished."""
        self.metrics.ready.set(0)
        if self.zenoh is not None:  # robots move to the other replicas first
            self.zenoh.withdraw()
        done = self.core.drain(self.settings.shutdown_timeout_s)
        if not done:
            log.warning("shutdown: requests still in flight after %.1f s; stopping anyway",
                        self.settings.shutdown_timeout_s)
        return done

    def _uvicorn_server(self):
        import uvicorn

        s = self.settings
        from .http_guard import guarded_protocol

        self.http_protocol = guarded_protocol(s.http_request_deadline_s)
        cfg = uvicorn.Config(self.app, host=s.http_host, port=s.http_port, log_level=s.log_level,
                             access_log=False, lifespan="off", server_header=False, timeout_keep_alive=30,
                             http=self.http_protocol, limit_concurrency=s.http_max_connections)
        return _DrainingServer(cfg, self)

    def run(self) -> None:
        """Serve until SIGINT/SIGTERM; SIGHUP reloads the bundle from disk."""
        self.start()
        if hasattr(signal, "SIGHUP"):
            signal.signal(signal.SIGHUP, lambda *_: threading.Thread(target=self._reload_logged, daemon=True).start())
        stop = threading.Event()
        # uvicorn installs its own SIGINT/SIGTERM handlers while serving and, once shut
        # down, restores these and re-raises the signal: with these in place the process
        # then returns here and closes Zenoh and the core instead of dying on the signal.
        signalled: list[int] = []

        def on_stop(*_):  # Zenoh only (uvicorn handles the signals while HTTP runs)
            if signalled:  # a second signal stops at once, as uvicorn does
                stop.set()
                return
            signalled.append(1)
            threading.Thread(target=lambda: (self.drain(), stop.set()), daemon=True).start()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_stop)
        try:
            if self.settings.http_enabled:
                self._uvicorn = self._uvicorn_server()
                try:
                    self._uvicorn.run()
                except SystemExit as exc:  # uvicorn exits like this when it cannot bind
                    raise StartupError(f"the HTTP server could not start on {self.settings.http_host}:"
                                       f"{self.settings.http_port} (exit {exc.code}; see the log above)",
                                       "http") from None
            else:
                while not stop.wait(0.5):
                    pass
        finally:
            self.stop()

    def _reload_logged(self) -> None:
        try:
            self.reload()
        except ReloadError as exc:
            log.error("SIGHUP reload failed: %s", exc)

    def start_background(self, timeout: float = 30.0) -> None:
        """Start everything, HTTP on a thread; return once HTTP accepts connections."""
        self.start()
        if self.settings.http_enabled:
            self._uvicorn = self._uvicorn_server()
            exits: list[object] = []

            def serve() -> None:
                try:
                    self._uvicorn.run()
                except SystemExit as exc:  # uvicorn exits like this when it cannot bind
                    exits.append(exc.code)

            self._http_thread = threading.Thread(target=serve, name="focuspool-http", daemon=True)
            self._http_thread.start()
            t0 = time.time()
            while not self._uvicorn.started:
                alive = self._http_thread.is_alive()
                if not alive or time.time() - t0 > timeout:
                    why = f"exit {exits[0]}" if exits else "not started in time" if alive else "stopped"
                    self.stop()
                    raise StartupError(f"the HTTP server could not start on {self.settings.http_host}:"
                                       f"{self.settings.http_port} ({why}; see the log above)", "http")
                time.sleep(0.01)

    @property
    def http_port(self) -> int | None:
        srv = self._uvicorn
        if srv is None or not getattr(srv, "servers", None):
            return None
        return srv.servers[0].sockets[0].getsockname()[1]

    def stop(self) -> None:
        self.metrics.ready.set(0)
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
            if self._http_thread is not None:
                self._http_thread.join(10)
                self._http_thread = None
        if self.zenoh is not None:
            self.zenoh.stop()
            self.zenoh = None
        self.core.stop()


class _DrainingServer:
    """uvicorn's server with the shutdown sequence in front of its own: on the first
    SIGTERM/SIGINT the policy server drains (readyz 503, new requests refused, those in
    flight finish, bounded), then uvicorn closes its connections and exits. A second
    signal stops at once."""

    def __new__(cls, config, policy_server: "PolicyServer"):
        import uvicorn

        class Server(uvicorn.Server):
            _drain_started = False

            def handle_exit(self, sig, frame):
                if self._drain_started or self.should_exit:
                    self.force_exit = True
                    return super().handle_exit(sig, frame)
                self._drain_started = True

                def drain_then_exit():
                    policy_server.drain()
                    uvicorn.Server.handle_exit(self, sig, frame)

                threading.Thread(target=drain_then_exit, name="focuspool-drain", daemon=True).start()

        return Server(config)


