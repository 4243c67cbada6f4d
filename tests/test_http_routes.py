"""The HTTP routes over what they use (``service.http_app.ServerParts``), without a
server process: a real inference core on a synthetic bundle, requests through the ASGI
app in this process. The served behaviour over real uvicorn is test_service_http.py's."""

import asyncio

import httpx
import msgpack
import numpy as np
import pytest

from clients import protocol as P
from service.config import load_settings
from service.core import InferenceCore
from service.http_app import ServerParts, create_app
from service.live_view import LiveView
from service.metrics import ServiceMetrics
from service.runtime import PolicyRuntime
from training.synthetic_bundle import random_images, random_state, write_test_bundle

TOKEN = "routes-token"


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("routes") / "bundle")


def parts(tb, *, ui: bool) -> ServerParts:
    settings = load_settings({"bundle": str(tb.path), "token": TOKEN, "ui": ui}, config_file=None)
    metrics = ServiceMetrics()
    core = InferenceCore(PolicyRuntime(tb.path), lambda p: PolicyRuntime(p), metrics=metrics)
    return ServerParts(settings=settings, core=core, metrics=metrics,
                       model_info=lambda: {"name": "from-model-info"},
                       reload=lambda path=None: {"reloaded": path},
                       fleet=lambda: {"replicas": ["only-this-one"]},
                       live_view=LiveView(4) if ui else None)


def client(app) -> httpx.AsyncClient:
    # a loopback Host, as the host guard wants it
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://127.0.0.1")


def test_the_routes_answer_from_the_parts_they_are_given(tb):
    p = parts(tb, ui=True)
    rng = np.random.default_rng(0)
    req = P.ActRequest(session_id="routes", images=random_images(tb, rng), state=random_state(tb, rng))
    auth = {"Authorization": f"Bearer {TOKEN}"}

    async def run():
        async with client(create_app(p)) as http:
            assert (await http.get("/v1/model")).status_code == 401  # the settings' token guards the routes
            assert (await http.get("/v1/model", headers=auth)).json() == {"name": "from-model-info"}
            assert (await http.get("/v1/fleet", headers=auth)).json() == {"replicas": ["only-this-one"]}
            got = await http.post("/v1/act", content=P.encode_request(req, "msgpack"),
                                  headers={**auth, "Content-Type": P.MSGPACK})
            assert got.status_code == 200
            assert P.decode_response(got.content, "msgpack").action.shape == (tb.horizon, tb.action_dim)
            bad = await http.post("/v1/act", content=msgpack.packb({"v": 1}),
                                  headers={**auth, "Content-Type": P.MSGPACK})
            assert bad.status_code == 422  # the protocol's error object, and the core keeps serving
            assert (await http.get("/ui")).status_code == 200  # a live view: the operator page is on

    p.core.start()
    try:
        asyncio.run(run())
    finally:
        p.core.stop()


def test_without_a_live_view_the_operator_page_is_off(tb):
    p = parts(tb, ui=False)

    async def run():
        async with client(create_app(p)) as http:
            assert (await http.get("/ui")).status_code == 404
            assert (await http.get("/healthz")).json() == {"status": "ok"}

    asyncio.run(run())
