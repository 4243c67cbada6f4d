"""The wire protocol (docs/protocol.md): the one codec the server and its clients share.

Bodies are msgpack (robots) or JSON (convenience): the same map, except that tensor
bytes are msgpack ``bin`` in one and standard base64 strings in the other.

Client side::

    from clients import protocol as P
    body = P.encode_request(P.ActRequest(session_id="robot-1", images=imgs, state=state), "msgpack")
    ... POST body to /v1/act with Content-Type: application/msgpack, or Zenoh-get it on
        P.act_key(ns) with attachment P.auth_attachment(token) ...
    resp = P.decode_response(reply_bytes, "msgpack")   # raises the server's ServiceError
    resp.action   # (horizon, 10) float32

``clients.http_client.HttpPolicyClient`` and ``clients.zenoh_client.ZenohPolicyClient``
wrap that for Python clients; ``clients.remote`` turns them into policies.

This module needs numpy and msgpack only (Pillow for PNG/JPEG images, imported on
use), so a robot computer installs it without the server's dependencies.
"""

from __future__ import annotations

import base64
import json
import math
import re
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import msgpack
import numpy as np

from . import PROTOCOL_VERSION
from .chunks import PREFIX_SCHEDULES, Prefix
from .errors import BadRequest, InvalidField, ServiceError, UnsupportedVersion, error_from_dict

MSGPACK = "application/msgpack"
JSON = "application/json"
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float16", "float32", "float64", "bool")
SESSION_ID_RE = re.compile(r"^[A-Za-z0-9_.:-]{1,128}$")
NAMESPACE_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
IMAGE_FORMATS = ("raw", "png", "jpeg")
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
#: timestamps are Unix seconds; integers beyond this cannot be one (and overflow floats)
MAX_TIMESTAMP = 10**12
#: integer state values beyond this are refused before float conversion
MAX_STATE_INT = 10**15


def media_type(content_type: str | None) -> str | None:
    """'msgpack', 'json' or None for a Content-Type / Accept header value (for an
    Accept list, the first of its types that is one of ours)."""
    if not content_type:
        return None
    for part in content_type.split(","):
        base = part.split(";")[0].strip().lower()
        if base in MSGPACK_TYPES:
            return "msgpack"
        if base == JSON or base.endswith("+json"):
            return "json"
    return None


# ---------------------------------------------------------------------------------------
# Zenoh key expressions and attachments
# ---------------------------------------------------------------------------------------


def act_key(ns: str) -> str:
    return f"focuspool/{ns}/act"


def model_key(ns: str) -> str:
    return f"focuspool/{ns}/model"


def obs_key(ns: str, robot_id: str) -> str:
    return f"focuspool/{ns}/robots/{robot_id}/obs"


def action_key(ns: str, robot_id: str) -> str:
    return f"focuspool/{ns}/robots/{robot_id}/action"


def error_key(ns: str, robot_id: str) -> str:
    return f"focuspool/{ns}/robots/{robot_id}/error"


def server_token_key(ns: str, server_id: str) -> str:
    return f"focuspool/{ns}/servers/{server_id}"


def replica_token_key(ns: str, server_id: str) -> str:
    """A server that answers whole requests (those with ``history``) on its own key too
    (``replica_act_key``) says so with a liveliness token here (clients.replicas)."""
    return f"focuspool/{ns}/replicas/{server_id}"


def replica_act_key(ns: str, server_id: str) -> str:
    return f"focuspool/{ns}/replicas/{server_id}/act"


def replica_status_key(ns: str, server_id: str) -> str:
    """A replica's status (JSON: its model, load and counters; ``GET /v1/fleet`` gathers them)."""
    return f"focuspool/{ns}/replicas/{server_id}/status"


def replica_id_from_key(key: str, ns: str) -> str | None:
    parts = str(key).split("/")
    if len(parts) == 4 and parts[:3] == ["focuspool", ns, "replicas"] and parts[3]:
        return parts[3]
    return None


def robot_id_from_key(key: str) -> str | None:
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == "focuspool" and parts[2] == "robots" and parts[4] == "obs":
        return parts[3]
    return None


def auth_attachment(token: str | None) -> bytes | None:
    """The Zenoh attachment carrying the token: a msgpack map ``{"token": <str>}``."""
    return None if token is None else msgpack.packb({"token": token})


#: The largest Zenoh attachment decoded. It carries only the token, and it is decoded
#: before the token is checked: msgpack turns each 1-byte empty container into a Python
#: object of ~60 bytes, so an unbounded attachment lets a peer without the token
#: exhaust the server's memory.
MAX_ATTACHMENT_BYTES = 1024


def token_from_attachment(att: bytes | None) -> str | None:
    if not att or len(att) > MAX_ATTACHMENT_BYTES:
        return None
    try:
        obj = msgpack.unpackb(att, raw=False)
    except Exception:
        return None
    tok = obj.get("token") if isinstance(obj, dict) else None
    return tok if isinstance(tok, str) else None


# ---------------------------------------------------------------------------------------
# tensors
# ---------------------------------------------------------------------------------------


def encode_tensor(array: np.ndarray, fmt: str = "msgpack") -> dict:
    """``{"dtype", "shape", "data"}``: C order, little-endian; ``data`` is bytes (msgpack)
    or a base64 string (JSON)."""
    a = np.asarray(array)
    if a.dtype.name not in DTYPES:
        raise ValueError(f"dtype {a.dtype} is not part of the protocol")
    raw = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes()
    data: Any = raw if fmt == "msgpack" else base64.b64encode(raw).decode("ascii")
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": data}


def _bytes_field(value: Any, fmt: str, fld: str) -> bytes:
    if fmt == "msgpack":
        if isinstance(value, (bytes, bytearray, memoryview)):
            return bytes(value)
        raise BadRequest("must be binary (msgpack bin)", fld)
    if not isinstance(value, str):
        raise BadRequest("must be a base64 string", fld)
    try:
        return base64.b64decode(value, validate=True)
    except Exception:
        raise BadRequest("is not valid base64", fld) from None


@dataclass
class ImageFile:
    """A PNG/JPEG image map whose bytes are not decoded yet (see ``decode_image_files``)."""

    data: bytes
    fld: str


def decode_tensor(obj: Any, fmt: str, fld: str, *, image: bool = False,
                  image_hw: tuple[int, int] | None = None, decode_files: bool = True) -> np.ndarray | ImageFile:
    """Inverse of ``encode_tensor``; images may also be ``{"format": "png"|"jpeg", "data"}``,
    decoded here (``decode_files``) or left as an ``ImageFile`` for later. ``image_hw``
    is the size an image file must declare in its header to be decoded at all."""
    if not isinstance(obj, Mapping):
        raise BadRequest("must be a tensor map {dtype, shape, data}", fld)
    form = obj.get("format", "raw")
    if image and form != "raw":
        if form not in IMAGE_FORMATS:
            raise InvalidField(f"image format must be one of {list(IMAGE_FORMATS)}, got {form!r}", f"{fld}.format")
        data = _bytes_field(obj.get("data"), fmt, f"{fld}.data")
        return decode_image_file(data, fld, image_hw) if decode_files else ImageFile(data, fld)
    dtype, shape = obj.get("dtype"), obj.get("shape")
    if dtype not in DTYPES:
        raise InvalidField(f"dtype must be one of {list(DTYPES)}, got {dtype!r}", f"{fld}.dtype")
    if (not isinstance(shape, (list, tuple)) or len(shape) > 8
            or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)):
        raise InvalidField(f"shape must be a list of non-negative integers, got {shape!r}", f"{fld}.shape")
    raw = _bytes_field(obj.get("data"), fmt, f"{fld}.data")
    dt = np.dtype(dtype).newbyteorder("<")
    need = math.prod(shape) * dt.itemsize  # Python integers: no int64 overflow to wrap around
    if len(raw) != need:
        raise InvalidField(f"{len(raw)} bytes of data, but shape {list(shape)} of {dtype} needs {need}", f"{fld}.data")
    try:
        arr = np.frombuffer(raw, dtype=dt).reshape(shape)
    except ValueError:  # a zero lets any other dimensions pass the byte count; numpy still sizes them
        raise InvalidField(f"shape {list(shape)} is larger than an array can be", f"{fld}.shape") from None
    return arr if dt.isnative else arr.astype(dt.newbyteorder("="))


#: Without an expected size, the largest image file decoded (pixels).
MAX_IMAGE_PIXELS = 4096 * 4096


def decode_image_file(data: bytes, fld: str, image_hw: tuple[int, int] | None = None) -> np.ndarray:
    """A PNG/JPEG file as RGB uint8 (H, W, 3), with Pillow. The size is read from the
    file's header first and anything but ``image_hw`` (or more than
    ``MAX_IMAGE_PIXELS`` without one) is refused before a pixel is decoded, so a
    small file that declares a huge image (a decompression bomb) costs nothing."""
    import io

    from PIL import Image

    try:
        im = Image.open(io.BytesIO(data))  # reads the header only
    except Exception:
        raise InvalidField("cannot read the PNG/JPEG data", f"{fld}.data") from None
    with im:
        if im.format not in ("PNG", "JPEG"):
            raise InvalidField(f"image data must be PNG or JPEG, got {im.format or 'unknown'}", f"{fld}.data")
        w, h = im.size
        if image_hw is not None and (h, w) != tuple(image_hw):
            raise InvalidField(f"the image file declares {h}x{w} (H x W); this camera's frames are "
                               f"{image_hw[0]}x{image_hw[1]}", f"{fld}.data")
        if h * w > MAX_IMAGE_PIXELS:
            raise InvalidField(f"the image file declares {h}x{w}, more than {MAX_IMAGE_PIXELS} pixels", f"{fld}.data")
        try:
            rgb = np.asarray(im.convert("RGB"), dtype=np.uint8)
        except Exception:
            raise InvalidField("cannot decode the PNG/JPEG data", f"{fld}.data") from None
    return rgb


def _image_maps(req: "ActRequest") -> list[dict[str, Any]]:
    """The request's camera -> image maps: its own frame's and its history's."""
    return [req.images, *(f.images for f in req.history or ())]


def decode_image_files(req: "ActRequest", image_hw: Mapping[str, tuple[int, int]] | None = None) -> "ActRequest":
    """Decode the ``ImageFile`` entries a ``decode_request(..., decode_files=False)`` left."""
    for images in _image_maps(req):
        for cam, img in list(images.items()):
            if isinstance(img, ImageFile):
                images[cam] = decode_image_file(img.data, img.fld, (image_hw or {}).get(cam))
    return req


def has_image_files(req: "ActRequest") -> bool:
    return any(isinstance(img, ImageFile) for images in _image_maps(req) for img in images.values())


def encode_image_file(image: np.ndarray, form: str = "png", quality: int = 95) -> dict:
    """Client helper: an RGB uint8 image as a PNG (lossless) or JPEG image map (Pillow)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    im = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8), "RGB")
    if form == "png":
        im.save(buf, "PNG")
    elif form == "jpeg":
        im.save(buf, "JPEG", quality=int(quality))
    else:
        raise ValueError(f"image format must be 'png' or 'jpeg', not {form!r}")
    return {"format": form, "data": buf.getvalue()}


# ---------------------------------------------------------------------------------------
# request
# ---------------------------------------------------------------------------------------


@dataclass
class HistoryFrame:
    """One earlier frame a request carries (``ActRequest.history``): the camera images
    and the state of a tick before the request's own, in the request's forms."""

    images: dict[str, Any]
    state: Any
    frame_id: int | None = None


#: most earlier frames one request may carry (a model's To - 1 is the real bound)
MAX_HISTORY_FRAMES = 15


@dataclass
class ActRequest:
    """One observation of one session. ``images``: camera -> uint8 (H, W, 3) RGB array
    (or a pre-encoded image map from ``encode_image_file``); ``state``: key -> values,
    or a flat (state_dim,) vector; ``timestamp``: client wall clock (unix seconds) when
    the observation was taken."""

    session_id: str | None
    images: dict[str, Any]
    state: Any
    timestamp: float = field(default_factory=time.time)
    frame_id: int | None = None
    reset: bool = False
    noise: np.ndarray | None = None
    attention: bool = True
    sim7: bool = True
    #: prefix-conditioned sampling (docs/protocol.md, "Prefix"): the actions already
    #: committed for this observation's tick and the ticks after it, how many of them
    #: execute before the new chunk can take over, and how the rest guide the sampler
    prefix: Prefix | None = None
    #: earlier frames of this robot, oldest first (docs/protocol.md,
    #: "History"): the request is answered from them and its own frame alone, and the
    #: session's stored history is neither read nor changed. None: the server's history
    history: list[HistoryFrame] | None = None


def _encode_images(images: Mapping[str, Any], fmt: str) -> dict:
    out = {}
    for cam, img in images.items():
        if isinstance(img, Mapping):  # already a tensor / image-file map
            m = dict(img)
            if fmt == "json" and isinstance(m.get("data"), (bytes, bytearray)):
                m["data"] = base64.b64encode(m["data"]).decode("ascii")
            out[cam] = m
        else:
            out[cam] = encode_tensor(np.asarray(img), fmt)
    return out


def _encode_state(state: Any) -> Any:
    if isinstance(state, Mapping):
        return {k: np.asarray(v, dtype=np.float64).reshape(-1).tolist() for k, v in state.items()}
    return np.asarray(state, dtype=np.float64).reshape(-1).tolist()


def encode_request(req: ActRequest, fmt: str = "msgpack") -> bytes:
    body: dict[str, Any] = {"v": PROTOCOL_VERSION, "timestamp": float(req.timestamp),
                            "images": _encode_images(req.images, fmt), "state": _encode_state(req.state)}
    if req.history is not None:
        body["history"] = [{"images": _encode_images(f.images, fmt), "state": _encode_state(f.state),
                            **({} if f.frame_id is None else {"frame_id": int(f.frame_id)})} for f in req.history]
    if req.session_id is not None:
        body["session_id"] = req.session_id
    if req.frame_id is not None:
        body["frame_id"] = int(req.frame_id)
    if req.reset:
        body["reset"] = True
    if req.noise is not None:
        body["noise"] = encode_tensor(np.asarray(req.noise, np.float32), fmt)
    if req.prefix is not None:
        body["prefix"] = encode_tensor(np.asarray(req.prefix.actions, np.float32), fmt)
        body["prefix_steps"] = int(req.prefix.steps)
        body["prefix_schedule"] = str(req.prefix.schedule)
    if not req.attention:
        body["attention"] = False
    if not req.sim7:
        body["sim7"] = False
    return _dump(body, fmt)


def _dump(obj: Any, fmt: str) -> bytes:
    if fmt == "msgpack":
        return msgpack.packb(obj, use_bin_type=True)
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


# A body of the protocol is a handful of maps and short lists; its bulk is tensor bytes
# (msgpack bin, JSON base64 strings). Without a bound on the structure, a body within the
# size limit could still decode into many times its size in Python objects (1 MiB of
# empty msgpack arrays decodes into ~65 MiB of lists), so both formats are counted before
# anything is built.
MAX_BODY_CONTAINERS = 4096  # arrays and maps, all levels together
MAX_BODY_ITEMS = 1 << 16  # array elements and map entries, all levels together


_TOO_MUCH_STRUCTURE = (f"body has too much structure: more than {MAX_BODY_CONTAINERS} arrays and maps or "
                       f"{MAX_BODY_ITEMS} elements in all (tensors go as bytes or base64, not as lists)")


# msgpack type bytes: strings and bins -> width of their length field (their payload is
# skipped); fixed-size scalars -> their size; the extension types, which the protocol has none of
_MSGPACK_SIZED = {0xC4: 1, 0xC5: 2, 0xC6: 4, 0xD9: 1, 0xDA: 2, 0xDB: 4}
_MSGPACK_FIXED = {0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8}
_MSGPACK_EXT = {0xC7, 0xC8, 0xC9, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8}


def _check_msgpack_structure(body: bytes) -> None:
    """Walk the headers of a msgpack body without building anything and refuse it past
    the structure limits. A counter in msgpack's container hooks would fire only when a
    container completes, after the scalars of the open ones were built. A truncated or
    malformed body is left to the decoder to report."""
    n, pos, pending, containers, items = len(body), 0, 1, 0, 0
    while pending and pos < n:
        b = body[pos]
        pos += 1
        pending -= 1
        if b <= 0x7F or b >= 0xE0 or b in (0xC0, 0xC2, 0xC3):  # fixint, nil, booleans
            continue
        if 0xA0 <= b <= 0xBF:  # fixstr
            pos += b & 0x1F
            continue
        if b in _MSGPACK_FIXED:
            pos += _MSGPACK_FIXED[b]
            continue
        if b in _MSGPACK_SIZED:
            width = _MSGPACK_SIZED[b]
            pos += width + int.from_bytes(body[pos:pos + width], "big")
            continue
        if b in _MSGPACK_EXT:
            raise BadRequest("body holds a msgpack extension type, which the protocol does not use")
        if 0x80 <= b <= 0x8F or 0x90 <= b <= 0x9F:
            count, is_map = b & 0x0F, b <= 0x8F
        elif b in (0xDC, 0xDD, 0xDE, 0xDF):
            width = 2 if b in (0xDC, 0xDE) else 4
            count, is_map = int.from_bytes(body[pos:pos + width], "big"), b >= 0xDE
            pos += width
        else:  # 0xC1, never used: the decoder says so
            return
        containers += 1
        items += count
        if containers > MAX_BODY_CONTAINERS or items > MAX_BODY_ITEMS:
            raise BadRequest(_TOO_MUCH_STRUCTURE)
        pending += 2 * count if is_map else count


def _load(body: bytes, fmt: str) -> Any:
    if fmt == "msgpack":
        _check_msgpack_structure(body)
        try:
            # msgpack reserves room for an array as its header declares: keep its own caps
            # (by default the body's length) so a truncated body cannot reserve more
            return msgpack.unpackb(body, raw=False, strict_map_key=True, max_array_len=min(MAX_BODY_ITEMS, len(body)),
                                   max_map_len=min(MAX_BODY_ITEMS, len(body) // 2))
        except Exception as exc:
            raise BadRequest(f"body is not valid msgpack: {type(exc).__name__}") from None
    # JSON has no list hook: counting brackets and commas bounds the same structure before
    # parsing (the protocol's strings carry neither in bulk; base64 has none). A container
    # of n elements has n - 1 commas: each non-empty one adds its last element (an empty
    # one written with a space inside counts one too many, which errs on the safe side).
    containers = body.count(b"[") + body.count(b"{")
    items = body.count(b",") + containers - body.count(b"[]") - body.count(b"{}")
    if containers > MAX_BODY_CONTAINERS or items > MAX_BODY_ITEMS:
        raise BadRequest(_TOO_MUCH_STRUCTURE)
    try:
        return json.loads(body)
    except Exception as exc:
        raise BadRequest(f"body is not valid JSON: {exc}") from None


def _check_version(obj: Mapping) -> None:
    v = obj.get("v", PROTOCOL_VERSION)
    if type(v) is not int or v != PROTOCOL_VERSION:  # not 1.0, not true
        raise UnsupportedVersion(f"protocol version {v!r} is not supported (this server speaks {PROTOCOL_VERSION})",
                                 "v")


def decode_request(body: bytes, fmt: str = "msgpack", *, require_session: bool = True,
                   image_hw: Mapping[str, tuple[int, int]] | None = None, decode_files: bool = True) -> ActRequest:
    """Parse and type-check a request body. Model-specific checks (camera set, image
    sizes, state keys and dims) are the runtime's (``PolicyRuntime.prepare``), except
    that with ``image_hw`` (camera -> (H, W)) an image file is refused unless its
    header declares its camera's size, and a camera not in it is refused before any
    decoding. ``decode_files=False`` leaves PNG/JPEG maps as ``ImageFile`` for
    ``decode_image_files`` (the server decodes them off its event loop)."""
    obj = _load(body, fmt)
    if not isinstance(obj, dict):
        raise BadRequest("body must be a map")
    _check_version(obj)
    known = {"v", "session_id", "timestamp", "frame_id", "reset", "images", "state", "noise", "attention", "sim7",
             "prefix", "prefix_steps", "prefix_schedule", "history"}
    unknown = sorted(set(obj) - known)
    if unknown:
        raise InvalidField(f"unknown field(s) {unknown}", unknown[0])
    sid = obj.get("session_id")
    if sid is None:
        if require_session:
            raise InvalidField("session_id is required", "session_id")
    elif not isinstance(sid, str) or not SESSION_ID_RE.fullmatch(sid):
        raise InvalidField("session_id must be 1-128 characters of A-Z a-z 0-9 _ . : -", "session_id")
    ts = obj.get("timestamp")
    if ts is None:
        raise InvalidField("timestamp (client wall clock, unix seconds) is required", "timestamp")
    if (isinstance(ts, bool) or not isinstance(ts, (int, float)) or (isinstance(ts, int) and abs(ts) > MAX_TIMESTAMP)
            or not math.isfinite(ts)):
        raise InvalidField("timestamp must be a finite number (unix seconds)", "timestamp")
    fid = _frame_id(obj, "frame_id")
    for flag in ("reset", "attention", "sim7"):
        if flag in obj and not isinstance(obj[flag], bool):
            raise InvalidField(f"{flag} must be true or false", flag)
    files = {"image_hw": image_hw, "decode_files": decode_files}
    decoded = _decode_images(obj.get("images"), fmt, "images", **files)
    st = _decode_state(obj.get("state"), fmt, "state")
    noise = obj.get("noise")
    if noise is not None:
        if not isinstance(noise, Mapping):  # a plain list of numbers: the wrong form of a valid field
            raise InvalidField("noise must be a tensor map {dtype, shape, data} of float32 [horizon, action_dim]",
                               "noise")
        noise = decode_tensor(noise, fmt, "noise")
    prefix = _decode_prefix(obj, fmt)
    return ActRequest(session_id=sid, images=decoded, state=st, timestamp=float(ts), frame_id=fid,
                      reset=bool(obj.get("reset", False)), noise=noise,
                      attention=bool(obj.get("attention", True)), sim7=bool(obj.get("sim7", True)),
                      prefix=prefix,
                      history=_decode_history(obj.get("history"), fmt, **files))


def _frame_id(obj: Mapping, fld: str) -> int | None:
    fid = obj.get("frame_id")
    if fid is not None and (isinstance(fid, bool) or not isinstance(fid, int) or not INT64_MIN <= fid <= INT64_MAX):
        raise InvalidField("frame_id must be an integer in the signed 64-bit range", fld)
    return fid


def _decode_images(images: Any, fmt: str, fld: str, *, image_hw: Mapping[str, tuple[int, int]] | None,
                   decode_files: bool) -> dict[str, Any]:
    if not isinstance(images, dict) or not images:
        raise InvalidField("images must be a non-empty map camera -> image", fld)
    decoded = {}
    for cam, img in images.items():
        if not isinstance(cam, str):
            raise InvalidField("camera names must be strings", fld)
        if image_hw is not None and cam not in image_hw:
            raise InvalidField(f"unknown camera {cam!r} (this model takes {sorted(image_hw)})", f"{fld}.{cam}")
        decoded[cam] = decode_tensor(img, fmt, f"{fld}.{cam}", image=True,
                                     image_hw=None if image_hw is None else image_hw[cam], decode_files=decode_files)
    return decoded


def _decode_state(state: Any, fmt: str, fld: str) -> Any:
    if state is None:
        raise InvalidField("state is required", fld)
    if isinstance(state, dict):
        return {k: decode_tensor(v, fmt, f"{fld}.{k}") if isinstance(v, dict) else _number_list(v, f"{fld}.{k}")
                for k, v in state.items()}
    if isinstance(state, list):
        return _number_list(state, fld)
    return decode_tensor(state, fmt, fld)


def _decode_history(history: Any, fmt: str, **files: Any) -> list[HistoryFrame] | None:
    """The optional earlier frames, type-checked like the request's own; their number
    against the model's To is the runtime's check."""
    if history is None:
        return None
    if not isinstance(history, list) or len(history) > MAX_HISTORY_FRAMES:
        raise InvalidField(f"history must be a list of at most {MAX_HISTORY_FRAMES} frames {{images, state}}, "
                           "oldest first", "history")
    frames = []
    for i, frame in enumerate(history):
        fld = f"history.{i}"
        if not isinstance(frame, dict):
            raise InvalidField("must be a map {images, state, frame_id}", fld)
        unknown = sorted(set(frame) - {"images", "state", "frame_id"})
        if unknown:
            raise InvalidField(f"unknown field(s) {unknown}", f"{fld}.{unknown[0]}")
        frames.append(HistoryFrame(images=_decode_images(frame.get("images"), fmt, f"{fld}.images", **files),
                                   state=_decode_state(frame.get("state"), fmt, f"{fld}.state"),
                                   frame_id=_frame_id(frame, f"{fld}.frame_id")))
    return frames


def _decode_prefix(obj: Mapping, fmt: str) -> Prefix | None:
    """The optional prefix fields, type-checked; their sizes against the model are the
    runtime's."""
    if obj.get("prefix") is None:  # absent or null, like noise
        for fld in ("prefix_steps", "prefix_schedule"):
            if obj.get(fld) is not None:
                raise InvalidField(f"{fld} needs a prefix", fld)
        return None
    prefix = decode_tensor(obj["prefix"], fmt, "prefix")
    if prefix.ndim != 2 or not len(prefix):
        raise InvalidField("prefix must be a non-empty (rows, action_dim) tensor", "prefix")
    steps = obj.get("prefix_steps")
    steps = len(prefix) if steps is None else steps
    if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= len(prefix):
        raise InvalidField(f"prefix_steps must be an integer in [0, {len(prefix)}] (the prefix's rows)", "prefix_steps")
    schedule = obj.get("prefix_schedule")
    schedule = "soft" if schedule is None else schedule
    if schedule not in PREFIX_SCHEDULES:
        raise InvalidField(f"prefix_schedule must be one of {list(PREFIX_SCHEDULES)}", "prefix_schedule")
    return Prefix(prefix, int(steps), str(schedule))


def _number_list(value: Any, fld: str) -> np.ndarray:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        raise InvalidField("must be a list of numbers (or a tensor map)", fld)
    if any(isinstance(x, int) and abs(x) > MAX_STATE_INT for x in value):  # float() of a 400-digit int overflows
        raise InvalidField(f"integers must be within +-{MAX_STATE_INT:.0e}", fld)
    return np.asarray(value, dtype=np.float64)


# ---------------------------------------------------------------------------------------
# response
# ---------------------------------------------------------------------------------------


@dataclass
class ActResponse:
    session_id: str
    frame_id: int | None
    timestamp: float  # the request's client timestamp, echoed
    action: np.ndarray  # (horizon, action_dim) float32
    action_sim7: np.ndarray | None
    attention: dict[str, np.ndarray]
    n_action_steps: int
    action_start: int
    model: dict
    timing: dict
    encoded: bool = True
    history_started: bool = False

    @property
    def executable(self) -> np.ndarray:
        """The rows a client executes: ``action[action_start : action_start + n_action_steps]``."""
        return self.action[self.action_start:self.action_start + self.n_action_steps]


def response_dict(resp: ActResponse, fmt: str = "msgpack") -> dict:
    out: dict[str, Any] = {
        "v": PROTOCOL_VERSION,
        "session_id": resp.session_id,
        "frame_id": resp.frame_id,
        "timestamp": resp.timestamp,
        "model": resp.model,
        "action": encode_tensor(np.asarray(resp.action, np.float32), fmt),
        "n_action_steps": resp.n_action_steps,
        "action_start": resp.action_start,
        "encoded": resp.encoded,
        "history_started": resp.history_started,
        "timing": resp.timing,
    }
    if resp.action_sim7 is not None:
        out["action_sim7"] = encode_tensor(np.asarray(resp.action_sim7, np.float32), fmt)
    if resp.attention:
        out["attention"] = {c: encode_tensor(np.asarray(a, np.float32), fmt) for c, a in resp.attention.items()}
    return out


def encode_response(resp: ActResponse, fmt: str = "msgpack") -> bytes:
    return _dump(response_dict(resp, fmt), fmt)


def error_dict(exc: ServiceError) -> dict:
    return {"v": PROTOCOL_VERSION, "error": exc.to_dict()}


def encode_error(exc: ServiceError, fmt: str = "json") -> bytes:
    return _dump(error_dict(exc), fmt)


def decode_error(body: bytes, fmt: str = "json") -> ServiceError:
    obj = _load(body, fmt)
    if isinstance(obj, dict) and isinstance(obj.get("error"), dict):
        return error_from_dict(obj["error"])
    return ServiceError(f"unrecognised error body: {obj!r}"[:500])


def parse_error(body: bytes, fmt: str = "json") -> ServiceError | None:
    """The protocol's error object in ``body``, or None where the body is not one (not
    decodable, or another shape: a proxy's JSON page, say)."""
    try:
        obj = _load(body, fmt)
    except ServiceError:
        return None
    if isinstance(obj, dict) and isinstance(obj.get("error"), dict):
        return error_from_dict(obj["error"])
    return None


def decode_response(body: bytes, fmt: str = "msgpack") -> ActResponse:
    """Parse a response; an error body raises the server's error as a ``ServiceError``."""
    obj = _load(body, fmt)
    if not isinstance(obj, dict):
        raise BadRequest("response must be a map")
    if "error" in obj:
        raise error_from_dict(obj["error"])
    att = {c: decode_tensor(t, fmt, f"attention.{c}") for c, t in (obj.get("attention") or {}).items()}
    sim7 = obj.get("action_sim7")
    return ActResponse(
        session_id=obj["session_id"], frame_id=obj.get("frame_id"), timestamp=obj.get("timestamp"),
        action=decode_tensor(obj["action"], fmt, "action"),
        action_sim7=None if sim7 is None else decode_tensor(sim7, fmt, "action_sim7"),
        attention=att, n_action_steps=obj["n_action_steps"], action_start=obj["action_start"],
        model=obj.get("model", {}), timing=obj.get("timing", {}), encoded=obj.get("encoded", True),
        history_started=obj.get("history_started", False),
    )
