"""The HTTP side of the server: a real uvicorn server on 127.0.0.1, real requests via httpx."""

import base64
import threading
import time

import httpx
import msgpack
import numpy as np
import pytest

from clients import protocol as P
from clients.http_client import HttpPolicyClient
from service.testing import RunningServer, metric_value
from training.synthetic_bundle import random_images, random_state, write_test_bundle

TOKEN = "s3cret-token-for-tests"
MSG = {"Content-Type": "application/msgpack", "Authorization": f"Bearer {TOKEN}"}
JSN = {"Content-Type": "application/json", "Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("http") / "bundle")


@pytest.fixture(scope="module")
def srv(tb):
    with RunningServer(tb.path, token=TOKEN, max_payload_bytes=200_000, zenoh_enabled=False) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv):
    with httpx.Client(base_url=srv.url, timeout=10) as c:
        yield c


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def body(tb, rng, sid="r1", fmt="msgpack", **kw):
    req = P.ActRequest(session_id=sid, images=random_images(tb, rng), state=random_state(tb, rng), **kw)
    return P.encode_request(req, fmt), req


def flat(tb, st):
    return np.concatenate([np.asarray(st[k], np.float32) for k, _ in tb.state])


def test_msgpack_request_returns_a_chunk(tb, client, rng):
    noise = rng.standard_normal((16, 10)).astype(np.float32)
    data, req = body(tb, rng, "numeric", noise=noise, frame_id=3)
    r = client.post("/v1/act", content=data, headers=MSG)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/msgpack"
    resp = P.decode_response(r.content, "msgpack")
    assert resp.action.shape == (16, 10) and resp.action.dtype == np.float32
    assert resp.action_sim7.shape == (16, 7)
    assert set(resp.attention) == {"agentview", "robot0_eye_in_hand"}
    assert resp.session_id == "numeric" and resp.frame_id == 3 and resp.timestamp == req.timestamp
    assert resp.model["trained"] is False and resp.n_action_steps == 8 and resp.action_start == 1
    assert resp.executable.shape == (8, 10)
    assert {"queue_ms", "preprocess_ms", "encode_ms", "sample_ms", "inference_ms", "server_ms",
            "batch_size", "received"} <= set(resp.timing)
    f = tb.features(req.images, flat(tb, req.state))
    np.testing.assert_allclose(resp.action, tb.action(np.stack([f, f]), noise), atol=1e-4)


def test_json_request_returns_a_chunk(tb, client, rng):
    data, _ = body(tb, rng, "json-robot", fmt="json")
    r = client.post("/v1/act", content=data, headers=JSN)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/json"
    js = r.json()
    assert js["action"]["shape"] == [16, 10] and js["action"]["dtype"] == "float32"
    a = np.frombuffer(base64.b64decode(js["action"]["data"]), "<f4").reshape(16, 10)
    assert np.all(np.isfinite(a))
    # Accept overrides the response format
    data, _ = body(tb, rng, "json-robot")
    r = client.post("/v1/act", content=data, headers={**MSG, "Accept": "application/json"})
    assert r.status_code == 200 and r.json()["session_id"] == "json-robot"


def test_python_client_helper(tb, srv, rng):
    c = HttpPolicyClient(srv.url, token=TOKEN)
    try:
        for i in range(3):
            resp = c.act(P.ActRequest("helper", random_images(tb, rng), random_state(tb, rng), frame_id=i))
            assert resp.action.shape == (16, 10)
        assert c.model()["trained"] is False
        assert c.reset("helper") == {"session_id": "helper", "existed": True}
    finally:
        c.close()


def mutate(tb, rng, **changes):
    """A msgpack body with fields changed (None removes)."""
    data, _ = body(tb, rng, "bad")
    obj = msgpack.unpackb(data, raw=False)
    for path, value in changes.items():
        *parents, leaf = path.split("__")
        node = obj
        for p in parents:
            node = node[p]
        if value is None:
            node.pop(leaf)
        else:
            node[leaf] = value(node[leaf]) if callable(value) else value
    return msgpack.packb(obj, use_bin_type=True)


def tensor(a):
    return P.encode_tensor(np.asarray(a))


BAD = [
    # (name, body builder, status, code, field)
    ("missing camera", lambda tb, r: mutate(tb, r, images__robot0_eye_in_hand=None), 422, "invalid_field",
     "images.robot0_eye_in_hand"),
    ("unknown camera", lambda tb, r: mutate(tb, r, images__robot0_eye_in_hand=None,
                                            images__wrist=tensor(np.zeros((84, 84, 3), np.uint8))),
     422, "invalid_field", "images.wrist"),
    ("wrong image size", lambda tb, r: mutate(tb, r, images__agentview=tensor(np.zeros((64, 64, 3), np.uint8))),
     422, "invalid_field", "images.agentview"),
    ("wrong image dtype", lambda tb, r: mutate(tb, r, images__agentview=tensor(np.zeros((84, 84, 3), np.float32))),
     422, "invalid_field", "images.agentview"),
    ("wrong channels", lambda tb, r: mutate(tb, r, images__agentview=tensor(np.zeros((84, 84, 4), np.uint8))),
     422, "invalid_field", "images.agentview"),
    ("short image data", lambda tb, r: mutate(tb, r, images__agentview__data=lambda d: d[:-1]), 422,
     "invalid_field", "images.agentview.data"),
    ("missing state key", lambda tb, r: mutate(tb, r, state__eef_rot6d=None), 422, "invalid_field",
     "state.eef_rot6d"),
    ("wrong state dims", lambda tb, r: mutate(tb, r, state__eef_pos=[0.0, 1.0]), 422, "invalid_field",
     "state.eef_pos"),
    ("NaN state", lambda tb, r: mutate(tb, r, state__gripper=[float("nan")]), 422, "invalid_field", "state.gripper"),
    ("inf state", lambda tb, r: mutate(tb, r, state__eef_pos=[float("inf"), 0.0, 0.0]), 422, "invalid_field",
     "state.eef_pos"),
    ("stale timestamp", lambda tb, r: mutate(tb, r, timestamp=time.time() - 30), 422, "stale", "timestamp"),
    ("future timestamp", lambda tb, r: mutate(tb, r, timestamp=time.time() + 30), 422, "stale", "timestamp"),
    ("no timestamp", lambda tb, r: mutate(tb, r, timestamp=None), 422, "invalid_field", "timestamp"),
    ("no session", lambda tb, r: mutate(tb, r, session_id=None), 422, "invalid_field", "session_id"),
    ("version", lambda tb, r: mutate(tb, r, v=9), 400, "unsupported_version", "v"),
    ("not msgpack", lambda tb, r: b"\xc1\xc1\xc1", 400, "bad_request", None),
    ("oversize", lambda tb, r: b"\x00" * 300_000, 413, "payload_too_large", "body"),
]


@pytest.mark.parametrize("name,make,status,code,field", BAD, ids=[b[0] for b in BAD])
def test_bad_requests_get_errors_and_service_continues(tb, client, rng, name, make, status, code, field):
    r = client.post("/v1/act", content=make(tb, rng), headers=MSG)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/json"
    err = r.json()["error"]
    assert err["code"] == code and err["field"] == field and err["message"]
    data, _ = body(tb, rng, "after-" + name.replace(" ", "-"))
    ok = client.post("/v1/act", content=data, headers=MSG)
    assert ok.status_code == 200


def test_oversize_chunked_body_is_refused(tb, client):
    def gen():
        for _ in range(30):
            yield b"\x00" * 10_000
    r = client.post("/v1/act", content=gen(), headers=MSG)  # no Content-Length: chunked
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"


def test_unsupported_content_type(tb, client, rng):
    data, _ = body(tb, rng)
    r = client.post("/v1/act", content=data, headers={**MSG, "Content-Type": "text/plain"})
    assert r.status_code == 415 and r.json()["error"]["field"] == "content-type"


@pytest.mark.parametrize("auth", [None, "Bearer wrong", "Basic " + base64.b64encode(b"a:b").decode(), TOKEN])
def test_token_is_required(tb, client, rng, auth):
    data, _ = body(tb, rng)
    headers = {"Content-Type": "application/msgpack"}
    if auth:
        headers["Authorization"] = auth
    r = client.post("/v1/act", content=data, headers=headers)
    assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
    assert r.headers["www-authenticate"] == "Bearer"
    for path in ("/v1/model",):
        assert client.get(path, headers={k: v for k, v in headers.items() if k != "Content-Type"}).status_code == 401
    assert client.post("/v1/sessions/x/reset").status_code == 401
    r = client.post("/v1/admin/reload")  # no admin token configured: the admin API is off
    assert r.status_code == 403 and r.json()["error"]["code"] == "forbidden"
    assert client.get("/healthz").status_code == 200 and client.get("/readyz").status_code == 200


def test_model_endpoint_shows_untrained(client):
    r = client.get("/v1/model", headers=MSG)
    assert r.status_code == 200
    js = r.json()
    assert js["trained"] is False and js["manifest"]["trained"] is False
    assert js["manifest"]["format"] == "focuspool-bundle" and js["model"]["horizon"] == 16
    assert js["server"]["protocol_version"] == 1 and js["server"]["auth"] is True


def test_reset_endpoint(tb, client, rng):
    data, _ = body(tb, rng, "to-reset")
    assert client.post("/v1/act", content=data, headers=MSG).status_code == 200
    r = client.post("/v1/sessions/to-reset/reset", headers=MSG)
    assert r.json() == {"session_id": "to-reset", "existed": True}
    assert client.post("/v1/sessions/to-reset/reset", headers=MSG).json()["existed"] is False
    data, _ = body(tb, rng, "to-reset")
    resp = P.decode_response(client.post("/v1/act", content=data, headers=MSG).content)
    assert resp.history_started


def test_frame_cache_counts_over_http(tb, srv, client, rng):
    rt = srv.server.core.runtime

    def frames_taken():  # encoded, or found in the frame cache (this module's tests draw the same frames)
        return rt.stats.encoder_frames + rt.stats.cached_frames

    before = frames_taken()
    for i in range(4):
        data, _ = body(tb, rng, "cached", frame_id=100 + i)
        assert client.post("/v1/act", content=data, headers=MSG).status_code == 200
    retry, _ = body(tb, rng, "cached", frame_id=103)
    resp = P.decode_response(client.post("/v1/act", content=retry, headers=MSG).content)
    assert not resp.encoded
    assert frames_taken() - before == 4  # the retry took no frame at all


def test_probes_metrics_and_docs(tb, client, rng):
    # this test's own traffic, so that the counters below exist whatever ran before it
    data, _ = body(tb, rng, "metrics")
    assert client.post("/v1/act", content=data, headers={"Content-Type": P.MSGPACK,
                                                          "Authorization": f"Bearer {TOKEN}"}).status_code == 200
    assert client.post("/v1/act", content=data, headers={"Content-Type": P.MSGPACK}).status_code == 401
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["trained"] is False
    m = client.get("/metrics")
    assert m.status_code == 200 and m.headers["content-type"].startswith("text/plain")
    text = m.text
    for sample, labels in (("focuspool_requests_total", {"transport": "http", "outcome": "ok"}),
                           ("focuspool_requests_total", {"transport": "http", "outcome": "unauthorized"}),
                           ("focuspool_stage_seconds_bucket", {"stage": "encode", "le": "0.001"}),
                           ("focuspool_stage_seconds_count", {"stage": "sample"}),
                           ("focuspool_stage_seconds_count", {"stage": "queue"}),
                           ("focuspool_stage_seconds_count", {"stage": "preprocess"}),
                           ("focuspool_request_seconds_count", {"transport": "http"})):
        assert metric_value(text, sample, **labels) is not None, (sample, labels)
    assert metric_value(text, "focuspool_requests_total", transport="http", outcome="ok") >= 1
    assert metric_value(text, "focuspool_queue_depth") == 0
    info = [line for line in text.splitlines() if line.startswith("focuspool_model_info{")]
    assert len(info) == 1 and 'name="service_test_bundle"' in info[0] and 'trained="false"' in info[0]
    assert info[0].endswith(" 1.0")
    spec = client.get("/openapi.json").json()
    act = spec["paths"]["/v1/act"]["post"]
    assert set(act["requestBody"]["content"]) == {"application/msgpack", "application/json"}
    assert "ActRequestJSON" in spec["components"]["schemas"]
    assert "TensorJSON" in spec["components"]["schemas"]
    assert "/v1/admin/reload" in spec["paths"] and "/v1/sessions/{session_id}/reset" in spec["paths"]
    (param,) = spec["paths"]["/v1/sessions/{session_id}/reset"]["post"]["parameters"]
    assert param["schema"]["pattern"] == P.SESSION_ID_RE.pattern  # the id's rule is in the spec
    assert client.get("/docs").status_code == 200


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_concurrent_requests_are_micro_batched(tb, tmp_path, rng):
    # A wide window and a barrier so the test does not depend on how busy the machine is;
    # max_age_s is widened because thread and client start-up between building the bodies
    # and the server's second freshness check (when the batch runs) can pass a second on a
    # loaded CI machine, and freshness is not what this test is about.
    with RunningServer(tb.path, zenoh_enabled=False, batch_window_ms=250, max_batch=8, max_age_s=30) as s:
        with httpx.Client(base_url=s.url, timeout=10) as c:
            for i in range(8):  # make all 8 sessions "active"
                assert c.post("/v1/act", content=body(tb, rng, f"robot{i}")[0], headers=MSG).status_code == 200
        bodies = [body(tb, rng, f"robot{i}")[0] for i in range(8)]  # fresh timestamps
        results = [None] * 8
        start = threading.Barrier(8)

        def one(i):
            with httpx.Client(base_url=s.url, timeout=10) as c:
                start.wait()
                results[i] = c.post("/v1/act", content=bodies[i], headers=MSG)
        threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert all(r.status_code == 200 for r in results), [(r.status_code, r.text[:200]) for r in results]
        sizes = [P.decode_response(r.content).timing["batch_size"] for r in results]
        assert max(sizes) > 1, sizes
        rt = s.server.core.runtime
        assert rt.stats.encoder_calls < rt.stats.encoder_frames


def test_hot_reload_good_and_broken(tb, tmp_path, rng):
    other = write_test_bundle(tmp_path / "v2", name="second_model", seed=3)
    broken = write_test_bundle(tmp_path / "broken", name="broken_model")
    (broken.path / "sampler.onnx").write_bytes(b"garbage")
    admin = {"Authorization": "Bearer admin-secret"}
    with RunningServer(tb.path, zenoh_enabled=False, admin_token="admin-secret", bundle_roots=[str(tmp_path)]) as s, \
            httpx.Client(base_url=s.url, timeout=30, headers=admin) as c:
        v1 = c.get("/v1/model").json()["model"]["version"]
        data, _ = body(tb, rng, "reloaded")
        assert c.post("/v1/act", content=data, headers=MSG).status_code == 200
        r = c.post("/v1/admin/reload", json={"bundle": str(broken.path)})
        assert r.status_code == 422
        js = r.json()
        assert js["ok"] is False and "sampler.onnx" in js["error"] and "sha256" in js["error"]
        assert js["serving"]["version"] == v1
        info = c.get("/v1/model").json()
        assert info["model"]["version"] == v1 and info["last_reload"]["ok"] is False
        assert "sampler.onnx" in info["last_reload"]["error"]
        metrics = c.get("/metrics").text
        assert metric_value(metrics, "focuspool_last_reload_success") == 0
        assert metric_value(metrics, "focuspool_reloads_total", outcome="failed") == 1
        assert "sampler.onnx" not in metrics
        assert metric_value(metrics, "focuspool_last_reload_error_info", kind="BundleError") == 1
        data, _ = body(tb, rng, "reloaded")  # fresh timestamps: the reloads above take time
        assert c.post("/v1/act", content=data, headers=MSG).status_code == 200  # old model still serves
        r = c.post("/v1/admin/reload", json={"bundle": str(other.path)})
        assert r.status_code == 200 and r.json()["ok"] is True, r.text
        info = c.get("/v1/model").json()
        assert info["model"]["name"] == "second_model" and info["model"]["version"] != v1
        data, _ = body(tb, rng, "reloaded")
        r = c.post("/v1/act", content=data, headers=MSG)
        assert r.status_code == 200, r.text
        resp = P.decode_response(r.content)
        assert resp.model["name"] == "second_model" and resp.history_started  # new model, fresh history
        assert metric_value(c.get("/metrics").text, "focuspool_last_reload_success") == 1
        # reload from the same directory (re-read from disk) with an empty body
        assert c.post("/v1/admin/reload").json()["ok"] is True
