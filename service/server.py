"""The policy server: one process, one inference core, HTTP (FastAPI + uvicorn) and Zenoh.

    server = PolicyServer(load_settings({"bundle": "bundles/lift"}))
    server.run()                 # blocking; SIGHUP hot-reloads, SIGINT/SIGTERM stop
    # or, e.g. in tests:
    server.start_background(); ...; server.stop()

HTTP routes (docs/protocol.md): POST /v1/act, GET /v1/model,
POST /v1/sessions/{id}/reset, POST /v1/admin/reload, GET /healthz, /readyz,
/metrics, and the OpenAPI docs at /docs (schema at /openapi.json).
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from clients import protocol as P
from clients.errors import (
    BadRequest,
    Forbidden,
    InvalidField,
    MethodNotAllowed,
    NotFound,
    NotReady,
    PayloadTooLarge,
    ServiceError,
    Timeout,
    Unauthorized,
    UnsupportedMediaType,
)

from . import PROTOCOL_VERSION, __version__
from .bundle import BundleError
from .config import DEFAULT_BUNDLE_DIR, ServeSettings
from .core import InferenceCore, ReloadError, ReloadInProgress
from .metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from .metrics import ServiceMetrics
from .runtime import PolicyRuntime

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# JSON shapes, for the OpenAPI document only (the handlers parse bodies themselves so
# that msgpack and JSON share one code path)
# ---------------------------------------------------------------------------------------


class _Strict(BaseModel):
    """The schema states what the server enforces: unknown keys are refused."""

    model_config = ConfigDict(extra="forbid")


class TensorJSON(_Strict):
    dtype: Literal["uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float16", "float32", "float64",
                   "bool"]
    shape: list[Annotated[int, Field(ge=0)]] = Field(max_length=8)
    data: str = Field(description="The array's bytes, C order, little-endian, standard base64 (msgpack: bin)")


class ImageFileJSON(_Strict):
    format: Literal["png", "jpeg"]
    data: str = Field(description="The PNG/JPEG file, base64 (msgpack: bin); RGB after decoding")


class ActRequestJSON(_Strict):
    v: Literal[1] = Field(PROTOCOL_VERSION, description="Protocol version")
    session_id: str = Field(description="Session (robot/episode) whose observation history this extends",
                            pattern=P.SESSION_ID_RE.pattern)
    timestamp: float = Field(description="Client wall clock when the observation was taken, unix seconds")
    frame_id: int | None = Field(None, ge=-(2**63), le=2**63 - 1,
                                 description="Camera frame counter; a repeat of the last one is not "
                                             "re-encoded and does not advance the history")
    reset: bool = Field(False, description="Start the session's history afresh with this frame")
    images: dict[str, TensorJSON | ImageFileJSON] = Field(min_length=1,
                                                          description="camera -> uint8 (H, W, 3) RGB image")
    state: dict[str, list[float]] | list[float] = Field(description="state key -> values (manifest order), "
                                                                    "or the flat vector")
    noise: TensorJSON | None = Field(None, description="float32 (horizon, action_dim) initial sample")
    attention: bool = Field(True, description="Return attention maps")
    sim7: bool = Field(True, description="Return the 7-d simulator form of the chunk")


class TimingJSON(BaseModel):
    received: float
    queue_ms: float
    preprocess_ms: float
    encode_ms: float
    sample_ms: float
    postprocess_ms: float
    inference_ms: float
    batch_size: int
    server_ms: float


class ModelRefJSON(BaseModel):
    name: str
    version: str
    trained: bool


class ActResponseJSON(BaseModel):
    v: int
    session_id: str
    frame_id: int | None
    timestamp: float
    model: ModelRefJSON
    action: TensorJSON
    action_sim7: TensorJSON | None = None
    attention: dict[str, TensorJSON] | None = None
    n_action_steps: int
    action_start: int
    encoded: bool
    history_started: bool
    timing: TimingJSON


class ErrorBodyJSON(BaseModel):
    code: str
    message: str
    field: str | None
    details: dict[str, Any] | None = None


class ErrorJSON(BaseModel):
    v: int
    error: ErrorBodyJSON


_ERR = {"model": ErrorJSON}
_DOC_MODELS = (ActRequestJSON,)


# ---------------------------------------------------------------------------------------
# server
# ---------------------------------------------------------------------------------------


class PolicyServer:
    def __init__(self, settings: ServeSettings):
        self.settings = settings
        self.metrics = ServiceMetrics()
        self.core = InferenceCore(
            None, self._make_runtime,
            batch_window_ms=settings.batch_window_ms, max_batch=settings.max_batch, max_queue=settings.max_queue,
            max_age_s=settings.max_age_s, metrics=self.metrics,
        )
        self.zenoh = None
        self.app = create_app(self)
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
                               "error": P.error_key(s.namespace, "<robot_id>")},
                "max_payload_bytes": s.max_payload_bytes, "max_age_s": s.max_age_s,
                "batch_window_ms": s.batch_window_ms, "max_batch": s.max_batch,
                "auth": s.token is not None,
            },
        }
        return info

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

            transport = ZenohTransport(self.core, self.settings, self.model_info)
            try:
                transport.start()
            except Exception as exc:  # zenoh.ZError: endpoint taken, bad config file, ...
                transport.stop()
                self.core.stop()
                raise RuntimeError(f"cannot start Zenoh (listen {self.settings.zenoh_listen}): {exc}") from None
            self.zenoh = transport

    def drain(self) -> bool:
        """The shutdown sequence's first half: ``/readyz`` turns 503 and new requests are
        refused (``not_ready``), then the requests in flight finish, for at most
        ``shutdown_timeout_s``. True if all of them finished."""
        self.metrics.ready.set(0)
        done = self.core.drain(self.settings.shutdown_timeout_s)
        if not done:
            log.warning("shutdown: requests still in flight after %.1f s; stopping anyway",
                        self.settings.shutdown_timeout_s)
        return done

    def _uvicorn_server(self):
        import uvicorn

        s = self.settings
        cfg = uvicorn.Config(self.app, host=s.http_host, port=s.http_port, log_level=s.log_level,
                             access_log=False, lifespan="off", server_header=False, timeout_keep_alive=30)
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
        def on_stop(*_):  # Zenoh only (uvicorn handles the signals while HTTP runs)
            threading.Thread(target=lambda: (self.drain(), stop.set()), daemon=True).start()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_stop)
        try:
            if self.settings.http_enabled:
                self._uvicorn = self._uvicorn_server()
                try:
                    self._uvicorn.run()
                except SystemExit as exc:  # uvicorn exits like this when it cannot bind
                    raise RuntimeError(f"the HTTP server could not start on {self.settings.http_host}:"
                                       f"{self.settings.http_port} (exit {exc.code}; see the log above)") from None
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
            self._http_thread = threading.Thread(target=self._uvicorn.run, name="focuspool-http", daemon=True)
            self._http_thread.start()
            t0 = time.time()
            while not self._uvicorn.started:
                if not self._http_thread.is_alive() or time.time() - t0 > timeout:
                    self.stop()
                    raise RuntimeError("the HTTP server did not start")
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


# ---------------------------------------------------------------------------------------
# HTTP app
# ---------------------------------------------------------------------------------------


def _error_response(exc: ServiceError, headers: dict | None = None) -> JSONResponse:
    return JSONResponse(P.error_dict(exc), status_code=exc.http_status, headers=headers)


async def _read_body(request: Request, limit: int) -> bytes:
    cl = request.headers.get("content-length")
    if cl is not None:
        try:
            n = int(cl)
        except ValueError:
            raise BadRequest("invalid Content-Length") from None
        if n > limit:
            raise PayloadTooLarge(f"body is {n} bytes (max_payload_bytes {limit})", "body", limit=limit)
    chunks, n = [], 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > limit:
            raise PayloadTooLarge(f"body exceeds max_payload_bytes {limit}", "body", limit=limit)
        chunks.append(chunk)
    return b"".join(chunks)


def create_app(server: PolicyServer) -> FastAPI:
    settings = server.settings
    core = server.core
    token = settings.token_value
    admin_token = settings.admin_token_value

    app = FastAPI(
        title="focuspool policy server",
        version=__version__,
        description="Serves a FocusPool visuomotor diffusion policy bundle. The wire protocol (HTTP and Zenoh) "
                    "is specified in docs/protocol.md. POST /v1/act takes application/msgpack (robots) or "
                    "application/json (base64 tensors).",
    )

    def authorize(request: Request) -> None:
        if token is None:
            return
        h = request.headers.get("authorization", "")
        scheme, _, value = h.partition(" ")
        if not h:
            raise Unauthorized("a bearer token is required (Authorization: Bearer <token>)")
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), token.encode()):
            raise Unauthorized("invalid token")

    def authorize_admin(request: Request) -> None:
        """The admin API takes the admin token only; without one configured it is off."""
        if admin_token is None:
            raise Forbidden("the admin API is off (no admin_token configured); SIGHUP reloads the bundle from disk")
        h = request.headers.get("authorization", "")
        scheme, _, value = h.partition(" ")
        if not h:
            raise Unauthorized("the admin token is required (Authorization: Bearer <admin token>)")
        given = value.strip().encode()
        if scheme.lower() != "bearer" or not hmac.compare_digest(given, admin_token.encode()):
            if token is not None and scheme.lower() == "bearer" and hmac.compare_digest(given, token.encode()):
                raise Forbidden("this token may not use the admin API")
            raise Unauthorized("invalid admin token")

    def reload_path(raw: str) -> Path:
        """A reload target under the configured bundle roots, decided on the path alone,
        so the answer says nothing about what exists elsewhere on disk."""
        path = Path(raw)
        if not path.is_absolute():
            raise InvalidField("bundle must be an absolute path", "bundle")
        resolved = Path(os.path.normpath(path))
        if not any(resolved == r or r in resolved.parents for r in settings.reload_roots):
            raise Forbidden("bundle is not under a configured bundle root (bundle_roots)", "bundle")
        return resolved

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError):
        headers = {"WWW-Authenticate": "Bearer"} if isinstance(exc, Unauthorized) else None
        if exc.http_status == 503:
            headers = {"Retry-After": "1"}
        return _error_response(exc, headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        # routing errors get the protocol's error object too, not FastAPI's {"detail": ...}
        if exc.status_code == 404:
            err: ServiceError = NotFound(f"no route {request.url.path}", "path")
        elif exc.status_code == 405:
            err = MethodNotAllowed(f"{request.method} is not allowed on {request.url.path}", "method")
        else:
            err = ServiceError(str(exc.detail))
            err.code, err.http_status = "http_error", exc.status_code
        return _error_response(err, dict(exc.headers or {}) or None)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        err = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        return _error_response(InvalidField(err["msg"], ".".join(str(x) for x in err["loc"]) or None))

    # -- act ----------------------------------------------------------------------------------
    @app.post(
        "/v1/act",
        summary="One observation in, one action chunk out",
        openapi_extra={"requestBody": {"required": True, "content": {
            "application/msgpack": {"schema": {"$ref": "#/components/schemas/ActRequestJSON"}},
            "application/json": {"schema": {"$ref": "#/components/schemas/ActRequestJSON"}},
        }}},
        responses={200: {"model": ActResponseJSON, "content": {"application/msgpack": {}}},
                   400: _ERR, 401: _ERR, 413: _ERR, 415: _ERR, 422: _ERR, 500: _ERR, 503: _ERR, 504: _ERR},
    )
    async def act(request: Request):
        try:
            authorize(request)
            fmt = P.media_type(request.headers.get("content-type"))
            if fmt is None:
                raise UnsupportedMediaType("Content-Type must be application/msgpack or application/json",
                                           "content-type")
            body = await _read_body(request, settings.max_payload_bytes)
            t_recv, t_wall = time.perf_counter(), time.time()
            rt = core.runtime
            image_hw = None if rt is None else rt.image_hw
            # PNG/JPEG files are sized from their headers here and decoded on a worker
            # thread, so no image ever stalls the event loop the other clients share
            req = P.decode_request(body, fmt, image_hw=image_hw, decode_files=False)
            if P.has_image_files(req):
                req = await run_in_threadpool(P.decode_image_files, req, image_hw)
            loop = asyncio.get_running_loop()
            fut = loop.create_future()

            def resolve(job, result, error):
                if not fut.done():
                    fut.set_result((job, result, error))

            def done(job, result, error):
                try:
                    loop.call_soon_threadsafe(resolve, job, result, error)
                except RuntimeError:  # the event loop is gone (shutting down)
                    pass

            job = core.submit(req, "http", done, received=t_recv, received_wall=t_wall)
        except ServiceError as exc:
            core.count_error("http", exc)
            raise
        try:
            job, result, error = await asyncio.wait_for(fut, settings.request_timeout_s)
        except asyncio.TimeoutError:
            job.cancelled = True
            exc = Timeout(f"no result within request_timeout_s {settings.request_timeout_s}")
            core.count_error("http", exc)
            raise exc from None
        if error is not None:
            raise error
        out_fmt = P.media_type(request.headers.get("accept")) or fmt
        resp = core.response(job, result)
        return Response(P.encode_response(resp, out_fmt), media_type=P.MSGPACK if out_fmt == "msgpack" else P.JSON)

    # -- model / sessions / admin --------------------------------------------------------------------
    @app.get("/v1/model", summary="The manifest, the served model and the last reload", responses={401: _ERR})
    async def model(request: Request):
        authorize(request)
        return JSONResponse(server.model_info())

    @app.post("/v1/sessions/{session_id}/reset", summary="Forget a session's observation history",
              responses={401: _ERR, 422: _ERR, 503: _ERR})
    async def reset(session_id: str, request: Request):
        authorize(request)
        if not P.SESSION_ID_RE.fullmatch(session_id):
            raise InvalidField("session_id must be 1-128 characters of A-Z a-z 0-9 _ . : -", "session_id")
        return {"session_id": session_id, "existed": core.reset(session_id)}

    @app.post("/v1/admin/reload", summary="Hot reload: load + verify + warm a bundle, then swap",
              description="Needs the admin token (admin_token; the robot token gets 403, and without an "
                          "admin token the admin API is off). Body (optional JSON): {\"bundle\": "
                          "\"/abs/path\"} under a configured bundle root; default: the served bundle's "
                          "directory, re-read from disk. On failure the old model keeps serving; the reason "
                          "is in the response and in /v1/model (last_reload).",
              responses={401: _ERR, 403: _ERR, 409: _ERR, 422: _ERR})
    async def admin_reload(request: Request):
        authorize_admin(request)
        body = await _read_body(request, 64 * 1024)
        path = None
        if body.strip():
            try:
                import json

                obj = json.loads(body)
            except Exception:
                raise BadRequest("body must be JSON {\"bundle\": \"/path\"}") from None
            if not isinstance(obj, dict) or not isinstance(obj.get("bundle", ""), str):
                raise InvalidField("bundle must be a path string", "bundle")
            path = obj.get("bundle") or None
            if path is not None:
                path = reload_path(path)
        try:
            result = await run_in_threadpool(server.reload, path)
        except ReloadInProgress as exc:
            return JSONResponse({"ok": False, "error": str(exc), "serving": _serving(core)}, status_code=409)
        except ReloadError as exc:
            return JSONResponse({"ok": False, "error": str(exc), "serving": _serving(core)}, status_code=422)
        return {"ok": True, **result}

    # -- probes / metrics --------------------------------------------------------------------------
    @app.get("/healthz", summary="Liveness: the process answers")
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz", summary="Readiness: a model is loaded and warmed", responses={503: _ERR})
    async def readyz():
        if core.draining:
            raise NotReady("shutting down")
        if not core.ready:
            raise NotReady("model not loaded or not warmed yet")
        rt = core.runtime
        return {"status": "ready", "model": rt.name, "version": rt.version, "trained": rt.trained}

    @app.get("/metrics", summary="Prometheus metrics (text format 0.0.4)", response_class=PlainTextResponse)
    async def metrics(request: Request):
        if settings.metrics_require_token:
            authorize(request)
        rt = core.runtime
        server.metrics.queue_depth.set(core.queue_depth())
        if rt is not None:
            server.metrics.sessions.set(len(rt.sessions()))
            server.metrics.encoder_frames.set(rt.stats.encoder_frames)
        return Response(server.metrics.render(), media_type=METRICS_CONTENT_TYPE)

    # -- OpenAPI: register the request schema used by /v1/act --------------------------------------
    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        from fastapi.openapi.utils import get_openapi

        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        for model_cls in _DOC_MODELS:
            js = model_cls.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in js.pop("$defs", {}).items():
                comps.setdefault(name, sub)
            comps[model_cls.__name__] = js
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def _serving(core: InferenceCore) -> dict | None:
    rt = core.runtime
    return None if rt is None else {"name": rt.name, "version": rt.version}
