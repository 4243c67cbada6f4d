"""The HTTP API of the policy server (FastAPI): routes, bearer-token checks, error
bodies and the OpenAPI document. ``create_app(parts)`` builds it over what it uses of a
server (:class:`ServerParts`), whose inference core answers the requests.

Routes (docs/protocol.md): POST /v1/act, GET /v1/model, POST /v1/sessions/{id}/reset,
POST /v1/admin/reload, GET /healthz, /readyz, /metrics, and the OpenAPI docs at /docs
(schema at /openapi.json).
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Annotated, Any, Callable, Literal

from fastapi import FastAPI, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from clients import protocol as P
from clients.errors import (
    BadRequest,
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
from .config import ServeSettings
from .core import InferenceCore, ReloadError, ReloadInProgress
from .host_guard import HostGuard, HostPolicy
from .http_auth import Auth
from .live_view import LiveView
from .metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from .metrics import ServiceMetrics
from .ui_routes import add_ui_routes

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
    prefix: TensorJSON | None = Field(None, description="float32 (rows, action_dim): actions already committed for "
                                                        "the observation's tick and after (prefix-conditioned "
                                                        "sampling; model info says whether the model takes it)")
    prefix_steps: int | None = Field(None, ge=0, description="How many prefix rows execute before the new chunk "
                                                             "takes over (default: all)")
    prefix_schedule: Literal["hard", "soft"] | None = Field(None, description="hard: only those rows guide; soft "
                                                                             "(default): the rest too, decaying")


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


@dataclass(frozen=True)
class ServerParts:
    """What the HTTP routes use of a server: its settings, the inference core and the
    metrics it fills, the operator page's live view (None: the page is off), and three
    calls (the served model's description, an admin reload, the fleet's replicas).
    :class:`service.server.PolicyServer` hands its own over; a routing test can hand
    over a core alone."""

    settings: ServeSettings
    core: InferenceCore
    metrics: ServiceMetrics
    model_info: Callable[[], dict]
    reload: Callable[[str | None], dict]
    fleet: Callable[[], dict]
    live_view: LiveView | None = None


def install_error_handlers(app: FastAPI) -> None:
    """Every error leaves as the protocol's error object (docs/protocol.md), routing and
    validation errors of FastAPI included."""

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

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception):
        # a bug still answers in the protocol's form (Starlette logs the traceback after this)
        return _error_response(ServiceError(f"internal error: {type(exc).__name__}"))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        err = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid request"}
        return _error_response(InvalidField(err["msg"], ".".join(str(x) for x in err["loc"]) or None))


def add_act_route(app: FastAPI, parts: ServerParts, auth: Auth) -> None:
    settings, core = parts.settings, parts.core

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
            auth.robot(request)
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
        except ClientDisconnect:  # the robot went away mid-upload: nothing to answer, and not our bug
            raise
        except Exception as exc:  # a request the checks let through and the code could not take: a bug
            log.exception("http act request failed")
            err = ServiceError(f"internal error: {type(exc).__name__}")
            core.count_error("http", err)
            raise err from exc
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


def add_model_routes(app: FastAPI, parts: ServerParts, auth: Auth) -> None:
    """The served model, session resets and the admin reload."""
    core = parts.core

    # -- model / sessions / admin --------------------------------------------------------------------
    @app.get("/v1/model", summary="The manifest, the served model and the last reload", responses={401: _ERR})
    async def model(request: Request):
        auth.robot(request)
        return JSONResponse(parts.model_info())

    @app.post("/v1/sessions/{session_id}/reset", summary="Forget a session's observation history",
              responses={401: _ERR, 422: _ERR, 503: _ERR})
    async def reset(request: Request, session_id: str = PathParam(
            # the rule documented in the spec, checked in the handler after the token (a bad id
            # from a client without the token gets 401, as every other request does)
            json_schema_extra={"pattern": P.SESSION_ID_RE.pattern})):
        auth.robot(request)
        if not P.SESSION_ID_RE.fullmatch(session_id):
            raise InvalidField("session_id must be 1-128 characters of A-Z a-z 0-9 _ . : -", "session_id")
        # the runtime's lock is held for a whole batch: wait for it off the event loop
        return {"session_id": session_id, "existed": await run_in_threadpool(core.reset, session_id)}

    @app.post("/v1/admin/reload", summary="Hot reload: load + verify + warm a bundle, then swap",
              description="Needs the admin token (admin_token; the robot token gets 403, and without an "
                          "admin token the admin API is off). Body (optional JSON): {\"bundle\": "
                          "\"/abs/path\"} under a configured bundle root; default: the served bundle's "
                          "directory, re-read from disk. On failure the old model keeps serving; the reason "
                          "is in the response and in /v1/model (last_reload).",
              responses={401: _ERR, 403: _ERR, 409: _ERR, 422: _ERR})
    async def admin_reload(request: Request):
        auth.admin(request)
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
                try:
                    path = auth.reload_path(path)
                except InvalidField as exc:  # a reload that could not start: the reload reply's own shape
                    return JSONResponse({"ok": False, "error": str(exc), "serving": _serving(core)},
                                        status_code=422)
        try:
            result = await run_in_threadpool(parts.reload, path)
        except ReloadInProgress as exc:
            return JSONResponse({"ok": False, "error": str(exc), "serving": _serving(core)}, status_code=409)
        except ReloadError as exc:
            return JSONResponse({"ok": False, "error": str(exc), "serving": _serving(core)}, status_code=422)
        return {"ok": True, **result}


def add_fleet_route(app: FastAPI, parts: ServerParts, auth: Auth) -> None:
    @app.get("/v1/fleet", summary="Every live replica of this namespace: its model, HTTP address and load",
             responses={401: _ERR})
    async def fleet(request: Request):
        auth.robot(request)
        return await run_in_threadpool(parts.fleet)


def add_probe_routes(app: FastAPI, parts: ServerParts, auth: Auth) -> None:
    """Liveness, readiness and the Prometheus metrics."""
    settings, core = parts.settings, parts.core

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

    @app.get("/metrics", summary="Prometheus metrics (text exposition format)", response_class=PlainTextResponse)
    async def metrics(request: Request):
        if settings.metrics_require_token:
            auth.robot(request)
        rt = core.runtime
        parts.metrics.queue_depth.set(core.queue_depth())
        if rt is not None:
            parts.metrics.sessions.set(rt.session_count())
            parts.metrics.encoder_frames.set(rt.stats.encoder_frames)
        return Response(parts.metrics.render(), media_type=METRICS_CONTENT_TYPE)


def install_openapi(app: FastAPI) -> None:
    """The OpenAPI document, with the request schema that /v1/act parses by hand."""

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


def create_app(parts: ServerParts) -> FastAPI:
    """The HTTP API over ``parts`` (:class:`ServerParts`)."""
    app = FastAPI(
        title="focuspool policy server",
        version=__version__,
        description="Serves a FocusPool visuomotor diffusion policy bundle. The wire protocol (HTTP and Zenoh) "
                    "is specified in docs/protocol.md. POST /v1/act takes application/msgpack (robots) or "
                    "application/json (base64 tensors).",
    )
    auth = Auth(parts.settings)
    install_error_handlers(app)
    add_act_route(app, parts, auth)
    add_model_routes(app, parts, auth)
    add_fleet_route(app, parts, auth)
    add_probe_routes(app, parts, auth)
    add_ui_routes(app, settings=parts.settings, core=parts.core, metrics=parts.metrics, live_view=parts.live_view,
                  auth=auth)
    install_openapi(app)
    s = parts.settings
    hosts = HostPolicy.from_settings(s.allowed_hosts, s.http_host)
    if hosts.open and s.token is None and s.http_enabled:
        log.warning("HTTP on %s answers any Host and needs no token: anything that reaches it, a web page "
                    "through DNS rebinding included, can read /ui/events and post requests; set a token "
                    "(or allowed_hosts)", s.http_host)
    app.add_middleware(HostGuard, policy=hosts)
    return app


def _serving(core: InferenceCore) -> dict | None:
    rt = core.runtime
    return None if rt is None else {"name": rt.name, "version": rt.version}
