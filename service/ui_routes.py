"""The operator page: ``GET /ui`` (static files shipped in ``service/ui``) and its
server-sent event stream ``GET /ui/events`` (docs/serving.md, "The operator page").

The page itself is a static shell with no data in it; every byte of data comes from
the event stream, which needs the robot token when one is set (``Authorization:
Bearer``, which the page sends from the token given in its URL fragment,
``/ui#token=...``: a fragment never leaves the browser, so the token is in no URL
the server or a proxy logs). With ``ui`` off (the compose file's default) neither
route exists.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, StreamingResponse
from starlette.concurrency import run_in_threadpool

from clients.errors import NotFound

from .config import ServeSettings
from .core import InferenceCore
from .http_auth import Auth
from .live_view import LiveView
from .metrics import ServiceMetrics

log = logging.getLogger(__name__)

UI_DIR = Path(__file__).resolve().parent / "ui"


class EventStream(StreamingResponse):
    """Server-sent events (so that the OpenAPI document names the content type)."""

    media_type = "text/event-stream"

_FILES = {"app.js": "text/javascript", "style.css": "text/css"}
#: one server-sent event: its data field holds the JSON snapshot (service/live_view.py)
_EVENT_SCHEMA = {"type": "object", "required": ["data"],
                 "properties": {"data": {"type": "string"}, "event": {"type": "string"}}}


def add_ui_routes(app: FastAPI, *, settings: ServeSettings, core: InferenceCore, metrics: ServiceMetrics,
                  live_view: LiveView | None, auth: Auth) -> None:
    view = live_view
    if view is None:
        return

    @app.get("/ui", summary="The operator page (static; its data comes from /ui/events)", include_in_schema=False)
    async def page():
        return FileResponse(UI_DIR / "index.html", media_type="text/html",
                            headers={"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"})

    cache: dict = {"at": 0.0, "data": None}
    cache_lock = asyncio.Lock()

    async def update() -> str | None:
        """One snapshot per period, shared by every viewer (so viewers do not multiply the
        JPEG encoding); None when it failed (logged, and the stream goes on)."""
        async with cache_lock:
            now = time.monotonic()
            if cache["data"] is None or now - cache["at"] >= 0.5 / settings.ui_rate_hz:
                try:
                    snap = await run_in_threadpool(view.snapshot, core.runtime, metrics, core.queue_depth())
                    cache["data"] = json.dumps(snap, separators=(",", ":"), allow_nan=False)
                except Exception:
                    log.exception("operator page: snapshot failed")
                    return None
                cache["at"] = now
            return cache["data"]

    @app.get("/ui/events", summary="Server-sent events of the operator page (needs the robot token)",
             response_class=EventStream,
             responses={200: {"description": "`data: {json}` events, one every 1 / ui_rate_hz s",
                              "content": {"text/event-stream": {"schema": _EVENT_SCHEMA}}},
                        401: {"description": "no or a wrong token"}})
    async def events(request: Request):
        auth.robot(request)
        period = 1.0 / settings.ui_rate_hz

        async def stream():
            view.viewers += 1
            try:
                while not await request.is_disconnected():
                    # the snapshot encodes frames and reads the metrics: in a worker thread,
                    # never on the event loop and never on the inference worker
                    data = await update()
                    if data is not None:
                        yield f"data: {data}\n\n"
                    await asyncio.sleep(period)
            finally:
                view.viewers -= 1

        return EventStream(stream(), headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    # after /ui/events, so that the event stream is not taken for a file
    @app.get("/ui/{name}", include_in_schema=False)
    async def asset(name: str):
        if name not in _FILES:  # a fixed list: no path from the request reaches the filesystem
            raise NotFound(f"no such file /ui/{name}")
        return FileResponse(UI_DIR / name, media_type=_FILES[name], headers={"Cache-Control": "no-store"})
