"""service.protocol: encoding round trips and the errors of malformed bodies."""

import base64
import json
import tracemalloc

import msgpack
import numpy as np
import pytest

from clients import protocol as P
from clients.errors import BadRequest, InvalidField, ServiceError, UnsupportedVersion


def sample_request(**kw):
    rng = np.random.default_rng(0)
    base = dict(session_id="robot-1", images={"agentview": rng.integers(0, 255, (84, 84, 3), dtype=np.uint8)},
                state={"eef_pos": [0.1, 0.2, 0.3], "gripper": [0.04]}, timestamp=123.5, frame_id=7)
    base.update(kw)
    return P.ActRequest(**base)


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_request_round_trip(fmt):
    req = sample_request(noise=np.ones((16, 10), np.float32), reset=True, attention=False)
    out = P.decode_request(P.encode_request(req, fmt), fmt)
    assert out.session_id == "robot-1" and out.frame_id == 7 and out.timestamp == 123.5 and out.reset
    assert not out.attention and out.sim7
    np.testing.assert_array_equal(out.images["agentview"], req.images["agentview"])
    assert out.images["agentview"].dtype == np.uint8
    np.testing.assert_allclose(out.state["eef_pos"], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(out.noise, np.ones((16, 10), np.float32))


def test_msgpack_layout_is_documented_one():
    body = msgpack.unpackb(P.encode_request(sample_request()), raw=False)
    img = body["images"]["agentview"]
    assert img["dtype"] == "uint8" and img["shape"] == [84, 84, 3] and isinstance(img["data"], bytes)
    assert len(img["data"]) == 84 * 84 * 3 and body["v"] == 1
    js = json.loads(P.encode_request(sample_request(), "json"))
    assert base64.b64decode(js["images"]["agentview"]["data"]) == img["data"]


def test_tensor_is_little_endian_c_order():
    a = np.arange(6, dtype=">f4").reshape(2, 3)  # big-endian input is converted
    t = P.encode_tensor(a)
    assert t["data"] == np.arange(6, dtype="<f4").tobytes()
    np.testing.assert_array_equal(P.decode_tensor(t, "msgpack", "x"), a)


def test_png_image(tmp_path):
    img = np.random.default_rng(1).integers(0, 255, (84, 84, 3), dtype=np.uint8)
    req = sample_request(images={"agentview": P.encode_image_file(img, "png")})
    for fmt in ("msgpack", "json"):
        out = P.decode_request(P.encode_request(req, fmt), fmt)
        np.testing.assert_array_equal(out.images["agentview"], img)


def msgpack_body(**changes):
    body = msgpack.unpackb(P.encode_request(sample_request()), raw=False)
    for k, v in changes.items():
        if v is None:
            body.pop(k, None)
        else:
            body[k] = v
    return msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize("body,exc,field", [
    (b"\xc1garbage", BadRequest, None),
    (msgpack.packb([1, 2]), BadRequest, None),
    (msgpack_body(v=2), UnsupportedVersion, "v"),
    (msgpack_body(session_id=None), InvalidField, "session_id"),
    (msgpack_body(session_id="a/b"), InvalidField, "session_id"),
    (msgpack_body(timestamp=None), InvalidField, "timestamp"),
    (msgpack_body(timestamp="now"), InvalidField, "timestamp"),
    (msgpack_body(frame_id=1.5), InvalidField, "frame_id"),
    (msgpack_body(images={}), InvalidField, "images"),
    (msgpack_body(images={"agentview": {"dtype": "uint8", "shape": [84, 84, 3], "data": b"123"}}),
     InvalidField, "images.agentview.data"),
    (msgpack_body(images={"agentview": {"dtype": "complex64", "shape": [1], "data": b"12345678"}}),
     InvalidField, "images.agentview.dtype"),
    (msgpack_body(images={"agentview": {"dtype": "uint8", "shape": [-1], "data": b""}}),
     InvalidField, "images.agentview.shape"),
    (msgpack_body(images={"agentview": {"dtype": "uint8", "shape": [1], "data": "AA=="}}),
     BadRequest, "images.agentview.data"),
    (msgpack_body(images={"agentview": {"format": "gif", "data": b""}}), InvalidField, "images.agentview.format"),
    (msgpack_body(images={"agentview": {"format": "png", "data": b"nope"}}), InvalidField, "images.agentview.data"),
    (msgpack_body(state=None), InvalidField, "state"),
    (msgpack_body(state={"eef_pos": ["a"]}), InvalidField, "state.eef_pos"),
    (msgpack_body(reset="yes"), InvalidField, "reset"),
    (msgpack_body(bogus=1), InvalidField, "bogus"),
])
def test_malformed_requests(body, exc, field):
    with pytest.raises(exc) as e:
        P.decode_request(body, "msgpack")
    assert e.value.field == field


def test_json_specific_errors():
    with pytest.raises(BadRequest):
        P.decode_request(b"{", "json")
    js = json.loads(P.encode_request(sample_request(), "json"))
    js["images"]["agentview"]["data"] = "***"
    with pytest.raises(BadRequest) as e:
        P.decode_request(json.dumps(js).encode(), "json")
    assert e.value.field == "images.agentview.data"


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_a_body_that_would_decode_into_far_more_objects_than_bytes_is_refused(fmt):
    dump = (lambda o: msgpack.packb(o, use_bin_type=True)) if fmt == "msgpack" else (lambda o: json.dumps(o).encode())
    # one byte per empty msgpack array (three in JSON), each a 56-byte list once decoded
    many_containers = dump({"v": 1, "state": [[] for _ in range(P.MAX_BODY_CONTAINERS + 1)]})
    many_items = dump({"v": 1, "state": [[0] * 4000 for _ in range(P.MAX_BODY_ITEMS // 4000 + 1)]})
    one_long_list = dump({"v": 1, "state": [None] * (P.MAX_BODY_ITEMS + 1)})
    for body in (many_containers, many_items, one_long_list):
        with pytest.raises(BadRequest, match="too much structure"):
            P.decode_request(body, fmt)
    # nothing is built first: not the scalars of arrays still open (a hook that fires when a
    # container completes would see them too late), nor room for arrays a cut body declares
    open_arrays = b"".join(b"\xdc\xff\xff" + b"\xa2AB" * 2000 for _ in range(40)) + b"\x90"
    declared = b"\xdc\xff\xff" * 1023
    for body in (open_arrays, declared):
        tracemalloc.start()
        with pytest.raises(BadRequest):
            P.decode_request(body, "msgpack")
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < 1_000_000, f"decoding reserved {peak} bytes"
    with pytest.raises(BadRequest, match="extension type"):
        P.decode_request(msgpack.packb({"v": 1, "state": msgpack.ExtType(5, b"x" * 8)}), "msgpack")
    # a legitimately long state list is still a state list
    req = sample_request()
    req.state = np.zeros(5000)
    assert P.decode_request(P.encode_request(req, fmt), fmt).state.shape == (5000,)


def test_error_round_trip_and_response_decoding():
    err = InvalidField("bad shape", "images.agentview")
    for fmt in ("json", "msgpack"):
        back = P.decode_error(P.encode_error(err, fmt), fmt)
        assert isinstance(back, InvalidField) and back.field == "images.agentview" and back.message == "bad shape"
        with pytest.raises(InvalidField):
            P.decode_response(P.encode_error(err, fmt), fmt)
    unknown = P.decode_error(json.dumps({"v": 1, "error": {"code": "new_code", "message": "m"}}).encode())
    assert type(unknown) is ServiceError and unknown.code == "new_code"


def test_keys_and_attachment():
    assert P.obs_key("lab", "arm1") == "focuspool/lab/robots/arm1/obs"
    assert P.robot_id_from_key("focuspool/lab/robots/arm1/obs") == "arm1"
    assert P.robot_id_from_key("focuspool/lab/robots/arm1/action") is None
    assert P.token_from_attachment(P.auth_attachment("t0k")) == "t0k"
    assert P.token_from_attachment(b"\xc1") is None and P.token_from_attachment(None) is None
    big = msgpack.packb({"token": "t0k", "pad": "x" * P.MAX_ATTACHMENT_BYTES})
    assert P.token_from_attachment(big) is None  # not decoded at all past the cap
    assert P.media_type("application/msgpack; charset=binary") == "msgpack"
    assert P.media_type("application/json") == "json" and P.media_type("text/plain") is None
    assert P.media_type("text/html, application/json;q=0.9") == "json" and P.media_type("*/*") is None
