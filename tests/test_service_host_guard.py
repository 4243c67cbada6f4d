"""The Host-header guard against DNS rebinding (service/host_guard.py), on a real server:
bound to loopback it answers loopback names only, with the protocol's error object
otherwise, and keeps serving; allowed_hosts adds names; bound to the network it answers
any name; a bad allowed_hosts entry stops the server at start, naming the field."""

import httpx
import numpy as np
import pytest

from clients import protocol as P
from service.config import SettingsError, load_settings
from service.host_guard import HostPolicy, binds_loopback_only, host_name
from service.testing import RunningServer
from training.synthetic_bundle import random_images, random_state, write_test_bundle

MSG = {"Content-Type": "application/msgpack"}


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("hostguard") / "bundle")


def act_body(tb) -> bytes:
    rng = np.random.default_rng(0)
    return P.encode_request(P.ActRequest(session_id="host", images=random_images(tb, rng),
                                         state=random_state(tb, rng)), "msgpack")


def test_host_names_are_parsed_and_matched():
    assert host_name("[::1]:8000") == "::1" and host_name("::1") == "::1"
    assert host_name("Robots.Lab:80") == "Robots.Lab" and host_name("10.0.0.5") == "10.0.0.5"
    loop = HostPolicy.from_settings([], "127.0.0.1")
    for ok in ("localhost", "localhost:8000", "127.0.0.1:8000", "127.5.0.1", "[::1]:8000", "ui.localhost"):
        assert loop.accepts(ok), ok
    for ok in ("localhost.", "a.localhost.:80", "LOCALHOST:8000", "[::ffff:127.0.0.1]:80", "[::1]"):
        assert loop.accepts(ok), ok
    for bad in ("evil.example", "evil.example:8000", "10.0.0.5", "127.0.0.1.evil.example", "localhost.evil.example",
                "[::1]x.evil:80", "127.0.0.1:80x", "", None):
        assert not loop.accepts(bad), bad
    assert binds_loopback_only("localhost") and binds_loopback_only("::1") and binds_loopback_only("127.0.1.1")
    assert not binds_loopback_only("0.0.0.0") and not binds_loopback_only("::")
    ips = HostPolicy.from_settings(["FE80:0::1", "robots.lab."], "127.0.0.1")  # normalised on both sides
    assert ips.accepts("[fe80::1]:8000") and ips.accepts("robots.lab") and ips.accepts("ROBOTS.LAB.:80")
    lab = HostPolicy.from_settings(["robots.lab", "*.arms.lab"], "0.0.0.0")
    assert lab.accepts("robots.lab:8000") and lab.accepts("ARM1.arms.lab") and lab.accepts("localhost")
    assert not lab.accepts("arms.lab") and not lab.accepts("robots.lab.evil.example")
    assert HostPolicy.from_settings([], "0.0.0.0").accepts("anything.example")
    assert HostPolicy.from_settings(["*"], "127.0.0.1").accepts("anything.example")


def test_a_loopback_server_refuses_other_host_names_and_keeps_serving(tb):
    with RunningServer(tb.path, zenoh_enabled=False) as s, httpx.Client(base_url=s.url, timeout=10) as c:
        assert c.get("/healthz").status_code == 200  # Host: 127.0.0.1:<port>
        assert c.get("/healthz", headers={"Host": f"localhost:{s.http_port}"}).status_code == 200
        for path, method in (("/v1/act", "POST"), ("/ui/events", "GET"), ("/ui", "GET"), ("/v1/model", "GET")):
            r = c.request(method, path, content=act_body(tb) if method == "POST" else None,
                          headers={**MSG, "Host": "rebound.example"})
            assert r.status_code == 400, (path, r.status_code)
            err = r.json()["error"]
            assert err["code"] == "bad_request" and err["field"] == "host" and "allowed_hosts" in err["message"]
        r = c.post("/v1/act", content=act_body(tb), headers=MSG)
        assert r.status_code == 200 and P.decode_response(r.content).action.shape[0] > 0


def test_allowed_hosts_adds_names_and_a_network_bind_answers_any(tb):
    with RunningServer(tb.path, zenoh_enabled=False, allowed_hosts=["robots.lab"]) as s, \
            httpx.Client(base_url=s.url, timeout=10) as c:
        assert c.get("/healthz", headers={"Host": "robots.lab"}).status_code == 200
        assert c.get("/healthz").status_code == 200
        assert c.get("/healthz", headers={"Host": "other.lab"}).status_code == 400
    with RunningServer(tb.path, zenoh_enabled=False, http_host="0.0.0.0") as s, \
            httpx.Client(base_url=s.url, timeout=10) as c:
        assert c.get("/healthz", headers={"Host": "any.name.example"}).status_code == 200


def test_a_bad_allowed_hosts_entry_is_refused_naming_the_field(monkeypatch):
    for bad in ("http://robots.lab/", ".lab", "a..lab", "robots lab", ""):
        with pytest.raises(SettingsError, match="allowed_hosts"):
            load_settings({"allowed_hosts": [bad]}, config_file=None)
    monkeypatch.setenv("FOCUSPOOL_ALLOWED_HOSTS", "robots.lab, *.arms.lab, ::1")
    assert load_settings({}, config_file=None).allowed_hosts == ["robots.lab", "*.arms.lab", "::1"]
