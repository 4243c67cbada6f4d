"""The Zenoh side of the server: real peer sessions on loopback tcp, multicast scouting off."""

import json
import queue
import time

import msgpack
import numpy as np
import pytest

from clients import protocol as P
from clients.http_client import HttpPolicyClient
from clients.zenoh_client import ZenohPolicyClient
from service.testing import RunningServer, metric_value, zenoh_peer
from training.synthetic_bundle import random_images, random_state, write_test_bundle

TOKEN = "zenoh-token-for-tests"
NS = "test"


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("zenoh") / "bundle")


@pytest.fixture(scope="module")
def srv(tb):
    with RunningServer(tb.path, token=TOKEN, max_payload_bytes=100_000, http_enabled=True) as s:
        yield s


@pytest.fixture(scope="module")
def session(srv):
    s = zenoh_peer(srv.zenoh_endpoint)
    deadline = time.time() + 10
    while time.time() < deadline:  # wait until the server's queryable is reachable
        if any(r.ok is not None for r in s.get(P.model_key(NS), attachment=P.auth_attachment(TOKEN), timeout=1)):
            break
        time.sleep(0.1)
    yield s
    s.close()


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def request(tb, rng, sid="z1", **kw):
    return P.ActRequest(session_id=sid, images=random_images(tb, rng), state=random_state(tb, rng), **kw)


def query(session, payload, token=TOKEN):
    replies = list(session.get(P.act_key(NS), payload=payload, attachment=P.auth_attachment(token), timeout=5))
    assert len(replies) == 1
    return replies[0]


def error_of(reply):
    assert reply.ok is None and reply.err is not None
    assert str(reply.err.encoding).startswith("application/json")
    return json.loads(reply.err.payload.to_bytes())["error"]


def flat(tb, st):
    return np.concatenate([np.asarray(st[k], np.float32) for k, _ in tb.state])


def test_query_returns_a_chunk(tb, session, rng):
    noise = rng.standard_normal((16, 10)).astype(np.float32)
    req = request(tb, rng, noise=noise)
    reply = query(session, P.encode_request(req))
    assert reply.ok is not None
    resp = P.decode_response(reply.ok.payload.to_bytes())
    assert resp.action.shape == (16, 10) and resp.action_sim7.shape == (16, 7)
    assert resp.model["trained"] is False and resp.session_id == "z1"
    f = tb.features(req.images, flat(tb, req.state))
    np.testing.assert_allclose(resp.action, tb.action(np.stack([f, f]), noise), atol=1e-4)


def test_client_helper_query(tb, srv, session, rng):
    c = ZenohPolicyClient(session=session, namespace=NS, token=TOKEN)
    for i in range(3):
        assert c.act(request(tb, rng, "helper", frame_id=i)).action.shape == (16, 10)
    assert c.model()["trained"] is False


def wait_until_server_sees(srv, *keys: str) -> None:
    """Until the server's own session has a subscriber matching each key (a fixed sleep
    can be too short on a loaded machine, and a put before that is dropped)."""
    zs = srv.server.zenoh.session
    for key in keys:
        pub = zs.declare_publisher(key)
        try:
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching:
                assert time.monotonic() < deadline, f"no subscriber on {key} reached the server"
                time.sleep(0.02)
        finally:
            pub.undeclare()


def test_stream_publishes_chunks_per_robot(tb, srv, session, rng):
    c = ZenohPolicyClient(session=session, namespace=NS, token=TOKEN)
    got = queue.Queue()
    c.on_action("arm7", lambda resp, err: got.put((resp, err)))
    wait_until_server_sees(srv, P.action_key(NS, "arm7"), P.error_key(NS, "arm7"))
    rt = srv.server.core.runtime
    before = rt.stats.encoder_frames + rt.stats.cached_frames  # encoded or found in the frame cache
    for i in range(5):
        c.publish("arm7", request(tb, rng, None, frame_id=i))
        resp, err = got.get(timeout=5)
        assert err is None and resp.session_id == "arm7" and resp.frame_id == i
        assert resp.action.shape == (16, 10)
        assert resp.history_started == (i == 0)
    assert rt.stats.encoder_frames + rt.stats.cached_frames - before == 5
    # the same id over HTTP continues the same history (one core for both transports)
    h = HttpPolicyClient(srv.url, token=TOKEN)
    assert h.act(request(tb, rng, "arm7")).history_started is False
    h.close()


def test_stream_errors_go_to_the_error_key(tb, srv, session, rng):
    c = ZenohPolicyClient(session=session, namespace=NS, token=TOKEN)
    got = queue.Queue()
    c.on_action("arm8", lambda resp, err: got.put((resp, err)))
    wait_until_server_sees(srv, P.action_key(NS, "arm8"), P.error_key(NS, "arm8"))
    bad = request(tb, rng, None)
    bad.images["agentview"] = np.zeros((10, 10, 3), np.uint8)
    c.publish("arm8", bad)
    resp, err = got.get(timeout=5)
    assert resp is None and err.code == "invalid_field" and err.field == "images.agentview"
    c.publish("arm8", request(tb, rng, None))
    resp, err = got.get(timeout=5)
    assert err is None and resp.action.shape == (16, 10)
    # wrong token in stream mode
    ZenohPolicyClient(session=session, namespace=NS, token="nope").publish("arm8", request(tb, rng, None))
    resp, err = got.get(timeout=5)
    assert err.code == "unauthorized"
    # a session_id that contradicts the key expression
    body = msgpack.unpackb(P.encode_request(request(tb, rng, "someone-else")), raw=False)
    session.put(P.obs_key(NS, "arm8"), msgpack.packb(body), attachment=P.auth_attachment(TOKEN))
    resp, err = got.get(timeout=5)
    assert err.field == "session_id"
    # a sender that has only been refused gets its error without a publisher declared for it,
    # so refused messages on many ids cannot evict the publishers of robots being served
    c.on_action("intruder", lambda resp, err: got.put((resp, err)))
    wait_until_server_sees(srv, P.error_key(NS, "intruder"))
    ZenohPolicyClient(session=session, namespace=NS, token="nope").publish("intruder", request(tb, rng, None))
    resp, err = got.get(timeout=5)
    assert err.code == "unauthorized"
    assert "intruder" not in srv.server.zenoh._publishers and "arm8" in srv.server.zenoh._publishers


def mutated(tb, rng, **changes):
    obj = msgpack.unpackb(P.encode_request(request(tb, rng, "zbad")), raw=False)
    for path, value in changes.items():
        *parents, leaf = path.split("__")
        node = obj
        for p in parents:
            node = node[p]
        if value is None:
            node.pop(leaf)
        else:
            node[leaf] = value
    return msgpack.packb(obj, use_bin_type=True)


BAD = [
    ("missing camera", dict(images__agentview=None), "invalid_field", "images.agentview"),
    ("wrong size", dict(images__agentview=P.encode_tensor(np.zeros((8, 8, 3), np.uint8))), "invalid_field",
     "images.agentview"),
    ("wrong dtype", dict(images__agentview=P.encode_tensor(np.zeros((84, 84, 3), np.int16))), "invalid_field",
     "images.agentview"),
    ("missing state key", dict(state__gripper=None), "invalid_field", "state.gripper"),
    ("wrong state dims", dict(state__eef_rot6d=[1.0] * 5), "invalid_field", "state.eef_rot6d"),
    ("NaN", dict(state__eef_pos=[0.0, float("nan"), 0.0]), "invalid_field", "state.eef_pos"),
    ("stale", dict(timestamp=1000.0), "stale", "timestamp"),
]


@pytest.mark.parametrize("name,changes,code,field", BAD, ids=[b[0] for b in BAD])
def test_bad_queries_get_error_replies(tb, session, rng, name, changes, code, field):
    err = error_of(query(session, mutated(tb, rng, **changes)))
    assert err["code"] == code and err["field"] == field and err["message"]
    assert query(session, P.encode_request(request(tb, rng))).ok is not None


def test_undecodable_and_oversize_payloads(tb, session, rng):
    assert error_of(query(session, b"\xc1not msgpack"))["code"] == "bad_request"
    err = error_of(query(session, b"\x00" * 150_000))
    assert err["code"] == "payload_too_large" and err["field"] == "payload"
    assert error_of(query(session, None))["code"] == "bad_request"
    assert query(session, P.encode_request(request(tb, rng))).ok is not None


@pytest.mark.parametrize("token", [None, "wrong"])
def test_token_is_required(tb, session, rng, token):
    err = error_of(query(session, P.encode_request(request(tb, rng)), token=token))
    assert err["code"] == "unauthorized"
    replies = list(session.get(P.model_key(NS), attachment=P.auth_attachment(token), timeout=5))
    assert json.loads(replies[0].err.payload.to_bytes())["error"]["code"] == "unauthorized"
    assert query(session, P.encode_request(request(tb, rng))).ok is not None


def test_an_oversized_attachment_is_refused_before_decoding(tb, session, rng):
    # decoded before the token is checked, so its size is capped: even the right token is refused in one
    padded = msgpack.packb({"token": TOKEN, "pad": [[]] * P.MAX_ATTACHMENT_BYTES})
    replies = list(session.get(P.act_key(NS), payload=P.encode_request(request(tb, rng)), attachment=padded,
                               timeout=5))
    assert error_of(replies[0])["code"] == "unauthorized"
    assert query(session, P.encode_request(request(tb, rng))).ok is not None


def test_liveliness_token_and_model_queryable(srv, session):
    replies = list(session.liveliness().get(f"focuspool/{NS}/servers/*", timeout=5))
    keys = [str(r.ok.key_expr) for r in replies if r.ok is not None]
    assert keys == [P.server_token_key(NS, srv.settings.server_id)]
    info = json.loads(list(session.get(P.model_key(NS), attachment=P.auth_attachment(TOKEN), timeout=5))[0]
                      .ok.payload.to_bytes())
    assert info["trained"] is False and info["manifest"]["horizon"] == 16


def test_zenoh_metrics_are_counted(tb, srv, session, rng):
    import httpx

    # this test's own traffic: a query, a refused query and a streamed observation
    assert query(session, P.encode_request(request(tb, rng, "counted"))).ok is not None
    assert error_of(query(session, P.encode_request(request(tb, rng, "counted")), token="nope"))["code"] == \
        "unauthorized"
    c = ZenohPolicyClient(session=session, namespace=NS, token=TOKEN)
    got = queue.Queue()
    c.on_action("counted-arm", lambda resp, err: got.put((resp, err)))
    wait_until_server_sees(srv, P.action_key(NS, "counted-arm"))
    c.publish("counted-arm", request(tb, rng, None))
    assert got.get(timeout=5)[1] is None
    text = httpx.get(srv.url + "/metrics").text
    assert metric_value(text, "focuspool_requests_total", transport="zenoh_query", outcome="ok") >= 1
    assert metric_value(text, "focuspool_requests_total", transport="zenoh_query", outcome="unauthorized") >= 1
    assert metric_value(text, "focuspool_requests_total", transport="zenoh_stream", outcome="ok") >= 1
