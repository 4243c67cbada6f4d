"""service.protocol: encoding round trips and the errors of malformed bodies."""

import base64
import json
import struct
import tracemalloc
import zlib

import msgpack
import numpy as np
import pytest

from clients import protocol as P
from clients.chunks import Prefix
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


# -- the msgpack structure walker, header by header ------------------------------------------
# The walker (``_check_msgpack_structure``) must step over every kind of msgpack header
# exactly: one that stops early leaves the rest of the body to be decoded unchecked, one
# that walks too far counts bytes that are not structure. Each case below is one element
# of each header kind (and size boundary), as (encoded bytes, decoded value).

def _pack(obj, **kw):
    return msgpack.packb(obj, use_bin_type=True, **kw)


_ELEMENTS = {
    "positive fixint 127": (b"\x7f", 127),
    "negative fixint -32": (b"\xe0", -32),
    "negative fixint -1": (b"\xff", -1),
    "nil, true, false": (b"\x93\xc0\xc3\xc2", [None, True, False]),
    "fixstr of 0 bytes": (b"\xa0", ""),
    "fixstr of 31 bytes": (_pack("s" * 31), "s" * 31),
    "str8": (_pack("s" * 200), "s" * 200),
    "str16": (_pack("s" * 300), "s" * 300),
    "str32": (b"\xdb\x00\x00\x00\x03abc", "abc"),
    "bin8": (_pack(b"b" * 40), b"b" * 40),
    "bin16": (_pack(b"b" * 300), b"b" * 300),
    "bin32": (b"\xc6\x00\x00\x00\x02\x90\x90", b"\x90\x90"),
    "float32": (_pack(1.5, use_single_float=True), 1.5),
    "float64": (_pack(2.25), 2.25),
    "uint8": (_pack(200), 200),
    "uint16": (_pack(60000), 60000),
    "uint32": (_pack(2**31), 2**31),
    "uint64": (_pack(2**63), 2**63),
    "int8": (_pack(-100), -100),
    "int16": (_pack(-30000), -30000),
    "int32": (_pack(-(2**31)), -(2**31)),
    "int64": (_pack(-(2**63)), -(2**63)),
    "fixmap of 0 entries": (b"\x80", {}),
    "fixmap of 15 entries": (_pack({f"k{i}": i for i in range(15)}), {f"k{i}": i for i in range(15)}),
    "map16": (_pack({f"k{i}": i for i in range(16)}), {f"k{i}": i for i in range(16)}),
    "map32": (b"\xdf\x00\x00\x00\x02\xa1a\x01\xa1b\x92\x02\x03", {"a": 1, "b": [2, 3]}),
    "fixarray of 15": (_pack(list(range(15))), list(range(15))),
    "array16": (_pack(list(range(16))), list(range(16))),
    "array32": (b"\xdd\x00\x00\x00\x03\x01\xa1x\x80", [1, "x", {}]),
    "nested": (_pack({"a": [{"b": [1, {}]}, []], "c": "d" * 31}), {"a": [{"b": [1, {}]}, []], "c": "d" * 31}),
}
#: more empty arrays than the whole body may hold
_TOO_MANY = _pack([[] for _ in range(P.MAX_BODY_CONTAINERS + 1)])


@pytest.mark.parametrize("kind", list(_ELEMENTS))
def test_the_structure_walker_steps_over_each_msgpack_header_exactly(kind):
    element, value = _ELEMENTS[kind]
    # within the limits: decoded as it is, the element and a scalar after it
    assert P._load(b"\x92" + element + b"\x07", "msgpack") == [value, 7]
    # too much structure after the element: the walk must reach it
    with pytest.raises(BadRequest, match="too much structure"):
        P._load(b"\x92" + element + _TOO_MANY, "msgpack")
    # ... and inside a map after it (the map's values are walked too)
    with pytest.raises(BadRequest, match="too much structure"):
        P._load(b"\x82\xa1a" + element + b"\xa1b" + _TOO_MANY, "msgpack")
    # the walk ends with the body's one object: with the containers at their limit exactly,
    # bytes after it are the decoder's to refuse (extra data), not structure to count
    filler = P.MAX_BODY_CONTAINERS - 2 - _containers(value)  # less the outer array and the filler list
    at_limit = b"\x92" + element + _pack([[]] * filler)
    assert P._load(at_limit, "msgpack")[0] == value
    with pytest.raises(BadRequest, match="not valid msgpack"):
        P._load(at_limit + b"\x90" * 64, "msgpack")


def _containers(value):
    if isinstance(value, dict):
        return 1 + sum(_containers(v) for v in value.values())
    if isinstance(value, list):
        return 1 + sum(_containers(v) for v in value)
    return 0


@pytest.mark.parametrize("header", [b"\x80", b"\x90", b"\xdc\x00\x00", b"\xdd\x00\x00\x00\x00", b"\xde\x00\x00",
                                    b"\xdf\x00\x00\x00\x00"],
                         ids=["fixmap", "fixarray", "array16", "array32", "map16", "map32"])
def test_every_empty_container_counts_toward_the_limit(header):
    def body(n):  # an array32 of n empty containers of this kind
        return b"\xdd" + n.to_bytes(4, "big") + header * n

    assert len(P._load(body(P.MAX_BODY_CONTAINERS - 1), "msgpack")) == P.MAX_BODY_CONTAINERS - 1
    with pytest.raises(BadRequest, match="too much structure"):
        P._load(body(P.MAX_BODY_CONTAINERS), "msgpack")


@pytest.mark.parametrize("body", [b"\x92\x01", b"\x82\xa1a", b"\xa5ab", b"\xd9", b"\xd9\x05ab", b"\xc4\x09x",
                                  b"\xcb\x00", b"\xdc\x00", b"\xde\x00\x02\xa1a"])
def test_a_truncated_msgpack_body_is_a_bad_request(body):
    with pytest.raises(BadRequest, match="not valid msgpack"):
        P._load(body, "msgpack")


def test_the_structure_limits_are_exact():
    containers = P.MAX_BODY_CONTAINERS
    assert len(P._load(_pack([[] for _ in range(containers - 1)]), "msgpack")) == containers - 1  # with the top one
    with pytest.raises(BadRequest, match="too much structure"):
        P._load(_pack([[] for _ in range(containers)]), "msgpack")
    items = P.MAX_BODY_ITEMS
    assert len(P._load(_pack([None] * items), "msgpack")) == items
    with pytest.raises(BadRequest, match="too much structure"):
        P._load(_pack([None] * (items + 1)), "msgpack")
    # a map entry is one item (a key and its value)
    half = {str(i): None for i in range(items // 2)}
    rest = items - len(half) - 2  # the outer array's two elements are items too
    assert len(P._load(_pack([half, [None] * rest]), "msgpack")) == 2
    with pytest.raises(BadRequest, match="too much structure"):
        P._load(_pack([half, [None] * (rest + 1)]), "msgpack")


def test_an_unused_msgpack_type_byte_is_the_decoders_to_refuse():
    with pytest.raises(BadRequest, match="not valid msgpack"):
        P._load(b"\x92\xc1" + _TOO_MANY, "msgpack")
    for ext in (b"\xd4\x05\x00", b"\xc7\x01\x05\x00", b"\xd8\x05" + b"\x00" * 16):
        with pytest.raises(BadRequest, match="extension type"):
            P._load(b"\x91" + ext, "msgpack")


# -- timestamps, PNG files -----------------------------------------------------------------------

def _json_body(timestamp_text):
    js = json.loads(P.encode_request(sample_request(), "json"))
    js["timestamp"] = "@TS@"
    return json.dumps(js).replace('"@TS@"', timestamp_text).encode()


@pytest.mark.parametrize("ts", [-(2**70), 2**70, -(10**400), 10**400, P.MAX_TIMESTAMP + 1, -P.MAX_TIMESTAMP - 1],
                         ids=["-2**70", "2**70", "-10**400", "10**400", "max+1", "-max-1"])
def test_an_integer_timestamp_beyond_any_unix_time_is_a_field_error(ts):
    # JSON carries integers of any size (msgpack stops at 64 bits): no OverflowError, a 422
    with pytest.raises(InvalidField) as e:
        P.decode_request(_json_body(str(ts)), "json")
    assert e.value.field == "timestamp"


@pytest.mark.parametrize("ts", [2**64 - 1, -(2**63)], ids=["uint64-max", "int64-min"])
def test_a_64_bit_integer_timestamp_in_msgpack_is_a_field_error(ts):
    with pytest.raises(InvalidField) as e:
        P.decode_request(msgpack_body(timestamp=ts), "msgpack")
    assert e.value.field == "timestamp"


@pytest.mark.parametrize("text,expected", [
    (str(P.MAX_TIMESTAMP), float(P.MAX_TIMESTAMP)),
    (str(-P.MAX_TIMESTAMP), -float(P.MAX_TIMESTAMP)),
    ("0", 0.0),
    ("1700000000", 1.7e9),
    ("1700000000.25", 1700000000.25),
])
def test_timestamps_within_range_are_accepted(text, expected):
    out = P.decode_request(_json_body(text), "json")
    assert out.timestamp == expected and isinstance(out.timestamp, float)


@pytest.mark.parametrize("text", ["1e400", "-1e400", "true", "false", '"123"', "[1]"])
def test_a_timestamp_that_is_not_a_finite_number_is_a_field_error(text):
    with pytest.raises(InvalidField) as e:
        P.decode_request(_json_body(text), "json")
    assert e.value.field == "timestamp"


def _png(width, height, idat):
    """A PNG file: signature, IHDR (8-bit RGB), one IDAT chunk of ``idat``, IEND."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _png_request(data):
    return msgpack_body(images={"agentview": {"format": "png", "data": data}})


@pytest.mark.parametrize("idat", [
    b"\x00" * 32,  # not zlib data
    b"x\x9c" + b"\xff" * 30,  # a zlib header, then a corrupt stream
    zlib.compress(b"\x00" * 10),  # valid zlib, far too few pixels
    zlib.compress(b"".join(b"\x00" + np.random.default_rng(r).bytes(252)
                           for r in range(84)))[:5000],  # 84 rows of random pixels, the stream cut short
], ids=["not-zlib", "corrupt-zlib", "too-few-pixels", "cut-short"])
def test_a_png_with_a_valid_header_and_corrupt_data_is_an_invalid_field(idat):
    body = _png_request(_png(84, 84, idat))
    for kw in ({}, {"image_hw": {"agentview": (84, 84)}}):
        with pytest.raises(InvalidField, match="cannot decode") as e:
            P.decode_request(body, "msgpack", **kw)
        assert e.value.field == "images.agentview.data"
    later = P.decode_request(body, "msgpack", decode_files=False)  # the server decodes off its event loop
    assert P.has_image_files(later)
    with pytest.raises(InvalidField, match="cannot decode") as e:
        P.decode_image_files(later)
    assert e.value.field == "images.agentview.data"


def test_a_well_formed_png_of_the_same_make_decodes():
    rows = b"".join(b"\x00" + bytes([7, 8, 9]) * 84 for _ in range(84))  # filter byte 0, then RGB
    out = P.decode_request(_png_request(_png(84, 84, zlib.compress(rows))), "msgpack",
                           image_hw={"agentview": (84, 84)})
    img = out.images["agentview"]
    assert img.shape == (84, 84, 3) and img.dtype == np.uint8 and (img == [7, 8, 9]).all()


def test_an_image_file_of_the_wrong_size_or_kind_is_refused_before_decoding():
    import io

    from PIL import Image

    body = _png_request(_png(84, 80, b""))  # declares 80x84, no pixel data at all
    with pytest.raises(InvalidField, match="80x84") as e:
        P.decode_request(body, "msgpack", image_hw={"agentview": (84, 84)})
    assert e.value.field == "images.agentview.data"
    side = 4096
    with pytest.raises(InvalidField, match="more than") as e:  # a decompression bomb's header
        P.decode_request(_png_request(_png(side, side + 1, b"")), "msgpack")
    assert e.value.field == "images.agentview.data"
    with pytest.raises(InvalidField, match="cannot decode"):  # as large as allowed: decoding is tried
        P.decode_request(_png_request(_png(side, side, b"")), "msgpack")
    buf = io.BytesIO()
    Image.new("RGB", (84, 84)).save(buf, "GIF")
    with pytest.raises(InvalidField, match="PNG or JPEG, got GIF") as e:
        P.decode_request(_png_request(buf.getvalue()), "msgpack")
    assert e.value.field == "images.agentview.data"
    jpeg = P.encode_image_file(np.full((84, 84, 3), 128, np.uint8), "jpeg")
    out = P.decode_request(msgpack_body(images={"agentview": jpeg}), "msgpack", image_hw={"agentview": (84, 84)})
    assert out.images["agentview"].shape == (84, 84, 3)


# -- tensors, flags, frame ids, prefixes, state lists ---------------------------------------------

def json_body(**changes):
    body = json.loads(P.encode_request(sample_request(), "json"))
    body.update(changes)
    return json.dumps(body).encode()


def test_a_tensor_must_be_a_map_and_json_data_base64_text():
    with pytest.raises(BadRequest, match="tensor map") as e:
        P.decode_request(msgpack_body(images={"agentview": 5}), "msgpack")
    assert e.value.field == "images.agentview"
    with pytest.raises(BadRequest, match="base64 string") as e:
        P.decode_request(json_body(images={"agentview": {"dtype": "uint8", "shape": [1], "data": 123}}), "json")
    assert e.value.field == "images.agentview.data"


def test_only_images_may_be_image_files():
    png = P.encode_image_file(np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(InvalidField) as e:
        P.decode_request(msgpack_body(state={"eef_pos": png}), "msgpack")
    assert e.value.field == "state.eef_pos.dtype"
    img = np.arange(12, dtype=np.uint8).reshape(2, 2, 3)
    out = P.decode_tensor(P.encode_image_file(img), "msgpack", "x", image=True)  # decoded by default
    assert isinstance(out, np.ndarray)
    np.testing.assert_array_equal(out, img)


def test_tensor_shapes_have_at_most_eight_non_negative_dimensions():
    one = P.decode_tensor({"dtype": "uint8", "shape": [1] * 8, "data": b"\x07"}, "msgpack", "t")
    assert one.shape == (1,) * 8 and one.item() == 7
    empty = P.decode_tensor({"dtype": "float32", "shape": [0, 3], "data": b""}, "msgpack", "t")
    assert empty.shape == (0, 3) and empty.dtype == np.float32
    for shape in ([1] * 9, [-1], [True], [1.0], "3"):
        with pytest.raises(InvalidField) as e:
            P.decode_tensor({"dtype": "uint8", "shape": shape, "data": b"\x07"}, "msgpack", "t")
        assert e.value.field == "t.shape"


def test_msgpack_map_keys_must_be_strings_and_minimal_maps_fit_the_decoders_caps():
    with pytest.raises(BadRequest, match="not valid msgpack"):
        P._load(_pack({1: 2}), "msgpack")
    # 15 entries of two bytes each (an empty key, a fixint): as many as a body of this length can hold
    assert P._load(b"\x8f" + b"\xa0\x00" * 15, "msgpack") == {"": 0}
    with pytest.raises(InvalidField) as e:  # a camera name that is bytes, not a string
        P.decode_request(msgpack_body(images={b"agentview": P.encode_tensor(np.zeros((2, 2, 3), np.uint8))}),
                         "msgpack")
    assert e.value.field == "images" and "strings" in str(e.value)


def test_json_structure_limits_are_exact():
    n = P.MAX_BODY_CONTAINERS
    assert len(P._load(json.dumps([[]] * (n - 1)).encode(), "json")) == n - 1  # with the outer one: n
    for body in ([[]] * n, [{}] * n):
        with pytest.raises(BadRequest, match="too much structure"):
            P._load(json.dumps(body).encode(), "json")
    items = P.MAX_BODY_ITEMS
    assert len(P._load(json.dumps([0] * items).encode(), "json")) == items  # as msgpack counts them
    with pytest.raises(BadRequest, match="too much structure"):
        P._load(json.dumps([0] * (items + 1)).encode(), "json")
    # one item per element in every container, empty ones none
    nested = [[0] * 1000 for _ in range(items // 1000)] + [[]] * 10
    rest = items - 2 - len(nested) - 1000 * (items // 1000)  # the outer list's two elements are items too
    assert len(P._load(json.dumps([nested, [0] * rest]).encode(), "json")) == 2
    with pytest.raises(BadRequest, match="too much structure"):
        P._load(json.dumps([nested, [0] * (rest + 1)]).encode(), "json")


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_noise_as_a_plain_list_is_a_field_error(fmt):
    body = P.encode_request(sample_request(), fmt)
    obj = msgpack.unpackb(body, raw=False) if fmt == "msgpack" else json.loads(body)
    obj["noise"] = [[0.0] * 10] * 16
    raw = msgpack.packb(obj, use_bin_type=True) if fmt == "msgpack" else json.dumps(obj).encode()
    with pytest.raises(InvalidField, match="tensor map") as e:
        P.decode_request(raw, fmt)
    assert e.value.field == "noise" and e.value.code == "invalid_field"


def test_a_missing_timestamp_is_reported_as_required():
    with pytest.raises(InvalidField, match="required") as e:
        P.decode_request(msgpack_body(timestamp=None), "msgpack")
    assert e.value.field == "timestamp"


def test_frame_ids_are_signed_64_bit_integers():
    for fid in (P.INT64_MIN, P.INT64_MAX, 0, -1):
        assert P.decode_request(json_body(frame_id=fid), "json").frame_id == fid
    for fid in (P.INT64_MAX + 1, P.INT64_MIN - 1, True, "7"):
        with pytest.raises(InvalidField) as e:
            P.decode_request(json_body(frame_id=fid), "json")
        assert e.value.field == "frame_id"
    with pytest.raises(InvalidField):
        P.decode_request(msgpack_body(frame_id=2**64 - 1), "msgpack")


def test_flags_default_and_must_be_booleans():
    out = P.decode_request(msgpack_body(), "msgpack")
    assert (out.reset, out.attention, out.sim7) == (False, True, True)
    out = P.decode_request(msgpack_body(reset=True, attention=False, sim7=False), "msgpack")
    assert (out.reset, out.attention, out.sim7) == (True, False, False)
    for flag in ("reset", "attention", "sim7"):
        for bad in (1, "true"):
            with pytest.raises(InvalidField) as e:
                P.decode_request(msgpack_body(**{flag: bad}), "msgpack")
            assert e.value.field == flag


def test_a_camera_the_model_does_not_have_is_refused_before_decoding():
    with pytest.raises(InvalidField, match="unknown camera") as e:
        P.decode_request(msgpack_body(), "msgpack", image_hw={"front": (84, 84)})
    assert e.value.field == "images.agentview"
    out = P.decode_request(msgpack_body(), "msgpack", image_hw={"agentview": (84, 84)})
    assert out.images["agentview"].shape == (84, 84, 3)


def _prefix_map(*shape):
    return P.encode_tensor(np.arange(int(np.prod(shape)), dtype=np.float32).reshape(shape))


def test_prefix_fields_decode_with_their_defaults():
    out = P.decode_request(msgpack_body(), "msgpack")
    assert out.prefix is None
    out = P.decode_request(msgpack_body(prefix=_prefix_map(3, 10)), "msgpack")
    assert out.prefix.actions.shape == (3, 10) and out.prefix.steps == 3 and out.prefix.schedule == "soft"
    for steps, schedule in ((0, "hard"), (3, "soft"), (1, None)):
        extra = {} if schedule is None else {"prefix_schedule": schedule}
        out = P.decode_request(msgpack_body(prefix=_prefix_map(3, 10), prefix_steps=steps, **extra), "msgpack")
        assert out.prefix.steps == steps and out.prefix.schedule == (schedule or "soft")
    for fmt in ("msgpack", "json"):
        req = sample_request(prefix=Prefix(np.ones((4, 10), np.float32), 2, "hard"))
        out = P.decode_request(P.encode_request(req, fmt), fmt)
        np.testing.assert_array_equal(out.prefix.actions, req.prefix.actions)
        assert (out.prefix.steps, out.prefix.schedule) == (2, "hard")


@pytest.mark.parametrize("changes,field", [
    ({"prefix_steps": 2}, "prefix_steps"),  # without a prefix
    ({"prefix_schedule": "hard"}, "prefix_schedule"),
    ({"prefix": _prefix_map(3, 10), "prefix_steps": 4}, "prefix_steps"),
    ({"prefix": _prefix_map(3, 10), "prefix_steps": -1}, "prefix_steps"),
    ({"prefix": _prefix_map(3, 10), "prefix_steps": True}, "prefix_steps"),
    ({"prefix": _prefix_map(3, 10), "prefix_steps": 1.0}, "prefix_steps"),
    ({"prefix": _prefix_map(3, 10), "prefix_schedule": "firm"}, "prefix_schedule"),
    ({"prefix": _prefix_map(10)}, "prefix"),
    ({"prefix": _prefix_map(0, 10)}, "prefix"),
    ({"prefix": _prefix_map(2, 3, 10)}, "prefix"),
])
def test_bad_prefix_fields_are_refused_naming_the_field(changes, field):
    with pytest.raises(InvalidField) as e:
        P.decode_request(msgpack_body(**changes), "msgpack")
    assert e.value.field == field


def test_state_values_may_be_a_number_and_integers_are_bounded():
    out = P.decode_request(msgpack_body(state={"eef_pos": [1, 2, 3], "gripper": 0.04}), "msgpack")
    assert out.state["gripper"].tolist() == [0.04] and out.state["eef_pos"].tolist() == [1.0, 2.0, 3.0]
    big = P.MAX_STATE_INT
    out = P.decode_request(msgpack_body(state=[big, -big, 0.5]), "msgpack")
    assert out.state.tolist() == [float(big), float(-big), 0.5]
    for bad in ([big + 1], [-big - 1], [True], True, [10**400], ["1"]):
        with pytest.raises(InvalidField) as e:
            P.decode_request(json_body(state={"gripper": bad}), "json")
        assert e.value.field == "state.gripper"


# -- history: the earlier frames a request may carry ----------------------------------------


def _earlier(seed: int, frame_id: int | None = None) -> P.HistoryFrame:
    rng = np.random.default_rng(seed)
    return P.HistoryFrame(images={"agentview": rng.integers(0, 255, (84, 84, 3), dtype=np.uint8)},
                          state={"eef_pos": [0.0, 0.1, float(seed)], "gripper": [0.02]}, frame_id=frame_id)


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_history_round_trip(fmt):
    req = sample_request(history=[_earlier(1, 5), _earlier(2)])
    out = P.decode_request(P.encode_request(req, fmt), fmt)
    assert [f.frame_id for f in out.history] == [5, None]
    for got, sent in zip(out.history, req.history):
        np.testing.assert_array_equal(got.images["agentview"], sent.images["agentview"])
        np.testing.assert_allclose(got.state["eef_pos"], sent.state["eef_pos"])
    assert P.decode_request(P.encode_request(sample_request(history=[]), fmt), fmt).history == []
    assert P.decode_request(P.encode_request(sample_request(), fmt), fmt).history is None


def test_history_images_may_be_files_decoded_off_the_event_loop():
    frame = _earlier(3)
    png = P.HistoryFrame(images={"agentview": P.encode_image_file(frame.images["agentview"])}, state=frame.state)
    body = P.encode_request(sample_request(history=[png]))
    out = P.decode_request(body, decode_files=False, image_hw={"agentview": (84, 84)})
    assert P.has_image_files(out) and isinstance(out.history[0].images["agentview"], P.ImageFile)
    P.decode_image_files(out, {"agentview": (84, 84)})
    assert not P.has_image_files(out)
    np.testing.assert_array_equal(out.history[0].images["agentview"], frame.images["agentview"])


@pytest.mark.parametrize("history,field", [
    ("frames", "history"),
    ([{}] * (P.MAX_HISTORY_FRAMES + 1), "history"),
    ([[1, 2]], "history.0"),
    ([{"images": {}, "state": [0.0]}], "history.0.images"),
    ([{"state": [0.0]}], "history.0.images"),
    ([{"images": {"agentview": {"dtype": "uint8", "shape": [1], "data": b"\x00"}}}], "history.0.state"),
    ([{"images": {"agentview": {"dtype": "uint8", "shape": [2], "data": b"\x00"}}, "state": [0.0]}],
     "history.0.images.agentview.data"),
    ([{"images": {"agentview": {"dtype": "uint8", "shape": [1], "data": b"\x00"}}, "state": [0.0], "t": 1}],
     "history.0.t"),
    ([{"images": {"agentview": {"dtype": "uint8", "shape": [1], "data": b"\x00"}}, "state": [0.0],
       "frame_id": True}], "history.0.frame_id"),
])
def test_malformed_history_names_the_frame_and_field(history, field):
    body = msgpack.unpackb(P.encode_request(sample_request()), raw=False)
    body["history"] = history
    with pytest.raises(InvalidField) as e:
        P.decode_request(msgpack.packb(body, use_bin_type=True))
    assert e.value.field == field


def test_history_cameras_are_checked_against_the_model_before_decoding():
    req = sample_request(history=[P.HistoryFrame(images={"wrist": np.zeros((84, 84, 3), np.uint8)}, state=[0.0])])
    with pytest.raises(InvalidField) as e:
        P.decode_request(P.encode_request(req), image_hw={"agentview": (84, 84)})
    assert e.value.field == "history.0.images.wrist"
