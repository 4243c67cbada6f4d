"""Hostile and malformed input (issue 12, the items fixed so far): each gets the
documented JSON error with the right code and status, nothing is answered with a
plain-text 500, the keep-alive connection survives, and a well-behaved client on the
same connection is served right after."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import httpx
import msgpack
import numpy as np
import pytest

from clients import protocol as P
from clients.zenoh_client import ZenohPolicyClient
from service.bundle import BundleError, load_bundle
from service.testing import RunningServer, metric_value
from training.synthetic_bundle import random_images, random_state, read_manifest, write_manifest, write_test_bundle

TOKEN = "hostile-token"
MSG = {"Content-Type": "application/msgpack", "Authorization": f"Bearer {TOKEN}"}
JSN = {"Content-Type": "application/json", "Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("hostile") / "bundle")


@pytest.fixture(scope="module")
def srv(tb):
    with RunningServer(tb.path, token=TOKEN, zenoh_enabled=False) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv):
    with httpx.Client(base_url=srv.url, timeout=10) as c:
        yield c


def good_body(tb, fmt="msgpack", sid="well-behaved"):
    rng = np.random.default_rng(1)
    req = P.ActRequest(session_id=sid, images=random_images(tb, rng), state=random_state(tb, rng))
    return P.encode_request(req, fmt)


def body_dict(tb, fmt="json", **changes):
    obj = json.loads(good_body(tb, "json", sid="hostile")) if fmt == "json" else \
        msgpack.unpackb(good_body(tb, "msgpack", sid="hostile"), raw=False)
    obj.update(changes)
    return obj


def metric(client, code: str) -> float:
    text = client.get("/metrics").text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith("focuspool_requests_total{") and f'outcome="{code}"' in line)


def post(client, tb, obj, fmt="json", accept=None):
    headers = dict(JSN if fmt == "json" else MSG)
    if accept:
        headers["Accept"] = accept
    content = json.dumps(obj).encode() if fmt == "json" else msgpack.packb(obj, use_bin_type=True)
    return client.post("/v1/act", content=content, headers=headers)


def assert_refused(client, tb, r, status, code, field=None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    err = r.json()["error"]
    assert err["code"] == code and (field is None or err["field"] == field), err
    # the same keep-alive connection serves a well-behaved request right after
    ok = client.post("/v1/act", content=good_body(tb), headers=MSG)
    assert ok.status_code == 200


@pytest.mark.parametrize("sid", ["r\n", "robot\n", "a" * 129, "", "a b"])
def test_session_ids_must_match_in_full(client, tb, sid):
    r = post(client, tb, body_dict(tb, session_id=sid))
    assert_refused(client, tb, r, 422, "invalid_field", "session_id")
    assert client.post(f"/v1/sessions/{sid}x\n/reset".replace("\n", "%0A"),
                       headers={"Authorization": f"Bearer {TOKEN}"}).status_code in (404, 422)


@pytest.mark.parametrize("v", [1.0, True, "1", 2])
def test_only_the_integer_version_1_is_accepted(client, tb, v):
    r = post(client, tb, body_dict(tb, v=v))
    assert_refused(client, tb, r, 400, "unsupported_version", "v")


def test_a_shape_whose_product_overflows_int64_is_refused_as_invalid(client, tb):
    obj = body_dict(tb, "msgpack")
    obj["noise"] = {"dtype": "float32", "shape": [2**62, 4], "data": b"\0" * 16}
    r = post(client, tb, obj, "msgpack")
    assert_refused(client, tb, r, 422, "invalid_field", "noise.data")
    obj["noise"] = {"dtype": "uint8", "shape": [2**32, 2**32, 2**32], "data": b""}
    assert_refused(client, tb, post(client, tb, obj, "msgpack"), 422, "invalid_field", "noise.data")
    # a zero makes any other dimensions pass the byte count; numpy still refuses to size them
    internal_before = metric(client, "internal")
    for shape in ([0, 2**63], [0, 2**40, 2**40]):
        obj["noise"] = {"dtype": "uint8", "shape": shape, "data": b""}
        assert_refused(client, tb, post(client, tb, obj, "msgpack"), 422, "invalid_field", "noise.shape")
    assert metric(client, "internal") == internal_before


def test_huge_json_integers_are_range_checked(client, tb):
    big = int("9" * 400)
    assert_refused(client, tb, post(client, tb, body_dict(tb, timestamp=big)), 422, "invalid_field", "timestamp")
    obj = body_dict(tb)
    obj["state"]["eef_pos"] = [big, 0, 0]
    assert_refused(client, tb, post(client, tb, obj), 422, "invalid_field", "state.eef_pos")


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_a_body_of_nested_empty_lists_is_refused_before_it_is_built(client, tb, fmt):
    obj = body_dict(tb, fmt)
    obj["state"] = [[] for _ in range(200_000)]  # ~200 KB on the wire, ~13 MB of lists if decoded
    r = post(client, tb, obj, fmt)
    assert_refused(client, tb, r, 400, "bad_request")
    assert "too much structure" in r.json()["error"]["message"]


def test_a_frame_id_beyond_int64_is_refused_before_inference(client, tb):
    # JSON in, msgpack out: a reply that msgpack could not encode is refused up front
    ok_before = metric(client, "ok")
    r = post(client, tb, body_dict(tb, frame_id=2**70), "json", accept="application/msgpack")
    assert r.status_code == 422 and r.json()["error"]["field"] == "frame_id"
    assert metric(client, "ok") == ok_before  # refused, not counted as served
    assert_refused(client, tb, r, 422, "invalid_field", "frame_id")
    r = post(client, tb, body_dict(tb, "msgpack", frame_id=2**63), "msgpack")  # a msgpack uint64
    assert_refused(client, tb, r, 422, "invalid_field", "frame_id")


def test_implausible_client_noise_is_refused(client, tb):
    obj = body_dict(tb, "msgpack")
    obj["noise"] = P.encode_tensor(np.full((16, 10), 3e38, np.float32))
    assert_refused(client, tb, post(client, tb, obj, "msgpack"), 422, "invalid_field", "noise")
    obj["noise"] = P.encode_tensor(np.full((16, 10), 51.0, np.float32))
    assert_refused(client, tb, post(client, tb, obj, "msgpack"), 422, "invalid_field", "noise")


def test_a_finite_state_far_outside_any_robots_range_is_refused(client, tb):
    # finite float32 that the graphs would blow up to infinity: refused by range first
    obj = body_dict(tb)
    obj["state"]["eef_pos"] = [3e38, 3e38, 3e38]
    assert_refused(client, tb, post(client, tb, obj), 422, "invalid_field", "state.eef_pos")


def test_non_finite_actions_are_never_served(tmp_path):
    """A model that computes NaN (here a sampler with one weight set to NaN, a real
    onnxruntime graph) is answered `internal`, never with the NaN chunk, and the
    session's history does not keep the poisoned frame."""
    import hashlib

    import onnx

    tb = write_test_bundle(tmp_path / "nan")
    graph = onnx.load(str(tb.path / "sampler.onnx"))
    init = next(t for t in graph.graph.initializer if t.data_type == onnx.TensorProto.FLOAT)
    init.CopyFrom(onnx.numpy_helper.from_array(np.full(onnx.numpy_helper.to_array(init).shape, np.nan, np.float32),
                                               init.name))
    onnx.save(graph, str(tb.path / "sampler.onnx"))
    manifest = read_manifest(tb.path)
    manifest["files"]["sampler.onnx"] = hashlib.sha256((tb.path / "sampler.onnx").read_bytes()).hexdigest()
    write_manifest(tb.path, manifest)
    with RunningServer(tb.path, token=TOKEN, zenoh_enabled=False) as srv, \
            httpx.Client(base_url=srv.url, timeout=10) as client:
        r = post(client, tb, body_dict(tb))
        assert r.status_code == 500 and r.json()["error"]["code"] == "internal"
        assert "non-finite" in r.json()["error"]["message"]
        assert metric(client, "internal") == 1
        assert "hostile" not in srv.server.core.runtime.sessions()  # the poisoned frame is gone
        assert client.get("/healthz").status_code == 200


def test_a_manifest_must_say_trained_as_a_boolean(tmp_path):
    b = write_test_bundle(tmp_path / "b")
    m = read_manifest(b.path)
    m["trained"] = "yes"
    write_manifest(b.path, m)
    with pytest.raises(BundleError, match="trained"):
        load_bundle(b.path)


def test_the_zenoh_client_reports_its_own_timeout_as_timeout():
    import zenoh

    from service.testing import free_port

    port = free_port()
    cfg = zenoh.Config()
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    server = zenoh.open(cfg)
    held = []  # a queryable that never answers
    q = server.declare_queryable(P.act_key("hang"), held.append)
    c = ZenohPolicyClient([f"tcp/127.0.0.1:{port}"], namespace="hang", timeout=0.5)
    try:
        time.sleep(0.3)
        rng = np.random.default_rng(0)
        with pytest.raises(Exception) as exc:
            c.act(P.ActRequest("x", {"agentview": rng.integers(0, 255, (4, 4, 3), dtype=np.uint8)}, [0.0]))
        assert getattr(exc.value, "code", None) == "timeout"
    finally:
        c.close()
        q.undeclare()
        server.close()


@pytest.mark.slow  # over a second: out of the fast subset
def test_pool_workers_die_with_their_parent():
    """What focuspool-collect's and the simulator's workers call first: after kill -9
    of the parent, the worker goes too."""
    code = textwrap.dedent("""
        import os, subprocess, sys, time
        child = subprocess.Popen([sys.executable, "-c",
            "from clients.lifetime import die_with_parent; die_with_parent(); import time; time.sleep(60)"])
        print(child.pid, flush=True)
        time.sleep(60)
    """)
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(__file__)))
    child_pid = int(parent.stdout.readline())
    time.sleep(1.0)  # the child has made its prctl call
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 10
    while time.time() < deadline:
        try:
            os.kill(child_pid, 0)
        except ProcessLookupError:
            break
        # a zombie (reaped by init later) no longer runs: check its state
        try:
            with open(f"/proc/{child_pid}/stat") as f:
                if f.read().split()[2] == "Z":
                    break
        except FileNotFoundError:
            break
        time.sleep(0.1)
    else:
        os.kill(child_pid, signal.SIGKILL)
        pytest.fail("the worker outlived its parent")


def test_the_admin_api_takes_the_admin_token_only_and_reloads_only_under_the_roots(tb, tmp_path):
    roots = tmp_path / "bundles"
    inside = write_test_bundle(roots / "next", name="next_model")
    outside = write_test_bundle(tmp_path / "elsewhere", name="outside_model")
    with RunningServer(tb.path, token=TOKEN, admin_token="admin-" + TOKEN, bundle_roots=[str(roots)],
                       zenoh_enabled=False) as s, httpx.Client(base_url=s.url, timeout=30) as c:
        robot = {"Authorization": f"Bearer {TOKEN}"}
        admin = {"Authorization": f"Bearer admin-{TOKEN}"}
        r = c.post("/v1/admin/reload", headers=robot, json={"bundle": str(inside.path)})
        assert r.status_code == 403 and r.json()["error"]["code"] == "forbidden"
        assert c.post("/v1/admin/reload", json={"bundle": str(inside.path)}).status_code == 401
        for probe in (str(outside.path), "/etc", "/nonexistent/dir", str(roots / ".." / "elsewhere")):
            r = c.post("/v1/admin/reload", headers=admin, json={"bundle": probe})
            # the same answer whether the directory exists or not: no probing of the file system
            assert r.status_code == 403 and r.json()["error"]["field"] == "bundle", (probe, r.text)
        r = c.post("/v1/admin/reload", headers=admin, json={"bundle": "relative/dir"})
        # the reload reply's documented shape, not the protocol's error object
        assert r.status_code == 422 and r.json()["ok"] is False and "absolute path" in r.json()["error"]
        assert r.json()["serving"]["name"] == "service_test_bundle"  # the old model, still serving
        # a symbolic link under the root that leads outside it: refused like the outside path itself
        (roots / "link").symlink_to(outside.path, target_is_directory=True)
        r = c.post("/v1/admin/reload", headers=admin, json={"bundle": str(roots / "link")})
        assert r.status_code == 403 and r.json()["error"]["field"] == "bundle", r.text
        assert c.get("/v1/model", headers=robot).json()["model"]["name"] != "outside_model"
        r = c.post("/v1/admin/reload", headers=admin, json={"bundle": str(inside.path)})
        assert r.status_code == 200 and r.json()["ok"] is True
        assert c.get("/v1/model", headers=robot).json()["model"]["name"] == "next_model"


def test_a_foreign_manifest_is_not_quoted_in_errors_or_metrics(tb, tmp_path):
    roots = tmp_path / "bundles"
    foreign = write_test_bundle(roots / "foreign")
    m = read_manifest(foreign.path)
    m["format"] = "SECRET-CONTENT-OF-SOME-FILE"
    write_manifest(foreign.path, m)
    with RunningServer(tb.path, token=TOKEN, admin_token="admin-" + TOKEN, bundle_roots=[str(roots)],
                       zenoh_enabled=False) as s, httpx.Client(base_url=s.url, timeout=30) as c:
        r = c.post("/v1/admin/reload", headers={"Authorization": f"Bearer admin-{TOKEN}"},
                   json={"bundle": str(foreign.path)})
        assert r.status_code == 422 and "SECRET" not in r.text
        metrics = c.get("/metrics").text  # unauthenticated
        assert "SECRET" not in metrics and 'focuspool_last_reload_error_info{kind="ReloadError"}' not in metrics
        assert metric_value(metrics, "focuspool_last_reload_success") == 0


def test_admin_token_must_differ_from_the_robot_token():
    from service.config import SettingsError, load_settings

    with pytest.raises(SettingsError, match="admin_token must differ"):
        load_settings({"token": "same-token", "admin_token": "same-token"}, config_file=None)


def test_unknown_routes_and_methods_get_the_error_object(client, tb):
    r = client.get("/v2/act")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = client.get("/v1/act")
    assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"
    assert "allow" in {k.lower() for k in r.headers}
    assert client.post("/v1/act", content=good_body(tb), headers=MSG).status_code == 200


def test_a_symlinked_directory_in_a_bundle_is_refused(tmp_path):
    b = write_test_bundle(tmp_path / "b")
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "payload.bin").write_bytes(b"x")
    (b.path / "extra").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    with pytest.raises(BundleError, match="symbolic link in bundle.*extra"):
        load_bundle(b.path)


@pytest.mark.slow  # over a second: out of the fast subset
def test_stream_observations_on_an_invalid_robot_id_are_counted(tb):

    from service.testing import zenoh_peer

    with RunningServer(tb.path, token=TOKEN) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        session = zenoh_peer(s.zenoh_endpoint)
        try:
            time.sleep(0.5)
            # a robot id with a space: routed by the wildcard subscription, refused by the server
            session.put("focuspool/test/robots/bad id/obs", good_body(tb))
            deadline = time.time() + 10
            while time.time() < deadline:
                text = c.get("/metrics").text
                if (
                    metric_value(text, "focuspool_requests_total", transport="zenoh_stream", outcome="invalid_field")
                    == 1
                ):
                    break
                time.sleep(0.1)
            else:
                pytest.fail("the refused stream observation was not counted")
        finally:
            session.close()


def test_a_timed_out_http_request_is_counted_once_and_does_not_advance_the_history(tb):
    with RunningServer(tb.path, token=TOKEN, zenoh_enabled=False, request_timeout_s=0.05) as s, \
            httpx.Client(base_url=s.url, timeout=10) as c:
        core = s.server.core
        core._batch_lock.acquire()  # the inference worker stalls: the request times out while queued
        try:
            r = c.post("/v1/act", content=good_body(tb, sid="slow"), headers=MSG)
            assert r.status_code == 504 and r.json()["error"]["code"] == "timeout"
        finally:
            core._batch_lock.release()
        deadline = time.monotonic() + 30  # until the worker has dealt with the cancelled job
        while core.queue_depth() or core._running:
            assert time.monotonic() < deadline, "the worker never finished the cancelled job"
            time.sleep(0.02)
        text = c.get("/metrics").text
        assert metric_value(text, "focuspool_requests_total", transport="http", outcome="timeout") == 1
        assert 'outcome="ok"' not in text
        assert core.runtime.session_frames("slow") == 0  # never ran


def test_shutdown_turns_readyz_503_refuses_new_requests_and_finishes_those_in_flight(tb):
    import threading

    # max_age_s widened: the request held in flight is checked for freshness again when it
    # runs, after the drain below has been started and probed (about 0.5 s, more under load)
    with RunningServer(tb.path, token=TOKEN, zenoh_enabled=False, shutdown_timeout_s=20, max_age_s=30) as s, \
            httpx.Client(base_url=s.url, timeout=20) as c:
        core = s.server.core
        core._batch_lock.acquire()  # the request in flight stays in flight until released
        result, drained = {}, {}
        t = threading.Thread(target=lambda: result.setdefault(
            "r", httpx.post(s.url + "/v1/act", content=good_body(tb, sid="inflight"), headers=MSG, timeout=20)))
        t.start()
        deadline = time.time() + 10
        while not core._running:
            assert time.time() < deadline, "the request never reached the worker"
            time.sleep(0.01)
        d = threading.Thread(target=lambda: drained.setdefault("ok", s.server.drain()))
        d.start()
        try:
            while not core.draining:
                time.sleep(0.01)
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
            r = c.post("/v1/act", content=good_body(tb, sid="late"), headers=MSG)
            assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
            assert "shutting down" in r.json()["error"]["message"]
            time.sleep(0.3)
            assert d.is_alive()  # still waiting for the request in flight
        finally:
            core._batch_lock.release()
        t.join(20)
        d.join(20)
        assert result["r"].status_code == 200 and drained["ok"] is True, (result["r"].text[:300], drained)


def _png_bomb(h=10000, w=10000) -> bytes:
    """A PNG that declares h x w RGB pixels of zeros: a few hundred KB on the wire,
    about 300 MB once decoded. Written row by row, so making it costs no memory."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp, row, parts = zlib.compressobj(9), b"\0" * (1 + 3 * w), []
    for _ in range(h):
        parts.append(comp.compress(row))
    parts.append(comp.flush())
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(parts)) + chunk(b"IEND", b"")


def test_image_files_are_sized_from_their_header_and_decoded_exactly(client, tb):
    rng = np.random.default_rng(3)
    obj = body_dict(tb, "msgpack")
    img = rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)
    obj["images"]["agentview"] = P.encode_image_file(img, "png")
    assert post(client, tb, obj, "msgpack").status_code == 200
    small = P.encode_image_file(img[:64, :64], "png")
    obj["images"]["agentview"] = small
    r = post(client, tb, obj, "msgpack")
    assert_refused(client, tb, r, 422, "invalid_field", "images.agentview.data")
    assert "declares 64x64" in r.json()["error"]["message"]
    obj["images"]["agentview"] = {"format": "png", "data": b"GIF89a not a png"}
    assert_refused(client, tb, post(client, tb, obj, "msgpack"), 422, "invalid_field", "images.agentview.data")
    # lossless PNG decodes to the very pixels sent
    np.testing.assert_array_equal(P.decode_image_file(P.encode_image_file(img, "png")["data"], "x"), img)


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_a_decompression_bomb_costs_the_server_no_memory_and_others_are_served(tb, tmp_path):
    import threading

    from service.testing import free_port

    bomb = _png_bomb()
    assert len(bomb) < 1_000_000
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("FOCUSPOOL_")}
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "--bundle", str(tb.path), "--http-port", str(port),
                             "--no-zenoh-enabled", "--token", TOKEN, "--log-level", "warning"], env=env,
                            cwd=os.path.dirname(os.path.dirname(__file__)))

    def peak_rss_kb():
        with open(f"/proc/{proc.pid}/status") as f:
            return int(next(line for line in f if line.startswith("VmHWM")).split()[1])

    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.time() + 60
        while True:
            try:
                if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.time() < deadline and proc.poll() is None
            time.sleep(0.1)
        with httpx.Client(base_url=url, timeout=30) as c:
            assert c.post("/v1/act", content=good_body(tb), headers=MSG).status_code == 200
            before = peak_rss_kb()
            obj = body_dict(tb, "msgpack")
            obj["images"]["agentview"] = {"format": "png", "data": bomb}
            payload = msgpack.packb(obj, use_bin_type=True)
            statuses = []

            def attacker():
                with httpx.Client(base_url=url, timeout=30) as a:
                    for _ in range(3):
                        statuses.append(a.post("/v1/act", content=payload, headers=MSG))

            attackers = [threading.Thread(target=attacker) for _ in range(3)]
            for t in attackers:
                t.start()
            served = [c.post("/v1/act", content=good_body(tb), headers=MSG).status_code for _ in range(10)]
            for t in attackers:
                t.join()
            assert served == [200] * 10
            assert len(statuses) == 9
            for r in statuses:
                assert r.status_code == 422 and r.json()["error"]["field"] == "images.agentview.data"
                assert "declares 10000x10000" in r.json()["error"]["message"]
            grown_mb = (peak_rss_kb() - before) / 1024
            assert grown_mb < 50, f"peak memory grew by {grown_mb:.0f} MB"  # decoding one would take ~300 MB
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_slow_and_idle_clients_are_closed_on_the_direct_port_and_others_keep_being_served(tb):
    """Before, a half-sent request stayed open indefinitely and idle connections were
    never closed: a few hundred of them held the server's descriptors."""
    import socket
    import time

    with RunningServer(tb.path, zenoh_enabled=False, http_request_deadline_s=1.0) as s:
        idle = socket.create_connection(("127.0.0.1", s.http_port))
        half = socket.create_connection(("127.0.0.1", s.http_port))
        half.sendall(b"POST /v1/act HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 100\r\n")  # no end of headers
        body_short = socket.create_connection(("127.0.0.1", s.http_port))
        body_short.sendall(b"POST /v1/act HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/msgpack\r\n"
                           b"Content-Length: 100\r\n\r\n" + b"x" * 10)  # 10 of the 100 bytes
        t0 = time.monotonic()
        for sock in (idle, half, body_short):
            sock.settimeout(5.0)
            assert sock.recv(1024) == b""  # closed by the server
            sock.close()
        assert 0.9 <= time.monotonic() - t0 <= 4.0  # at the deadline, not at once, not never
        assert s.server.http_protocol.timed_out == 3
        # a client that sends its request in time is served, also on a kept-alive connection
        with httpx.Client(base_url=s.url, timeout=10) as c:
            for _ in range(2):
                assert c.post("/v1/act", content=good_body(tb), headers=MSG).status_code == 200
                time.sleep(1.2)  # longer than the deadline, between requests: keep-alive is uvicorn's 30 s
        assert s.server.http_protocol.timed_out == 3
