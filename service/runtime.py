"""The torch-free inference runtime: a bundle's two graphs on onnxruntime, with each
session's observation history.

    rt = PolicyRuntime("bundles/lift", intra_op_threads=1)
    res = rt.act("robot-1", {"agentview": img0, "robot0_eye_in_hand": img1}, state)
    res.action        # (horizon, 10) float32: pos | rot6d | gripper, absolute, world frame
    res.action_sim7   # (horizon, 7): pos | axis-angle | gripper (robosuite OSC form)
    res.attention     # {camera: (grid_h, grid_w)} when the model has attention
    res.timing        # preprocess_ms, encode_ms, sample_ms, postprocess_ms, inference_ms

Observation history: the sampler sees the last ``n_obs_steps`` (To) frames' features,
oldest first. The runtime keeps, per session id, the last To feature vectors and the
last frame's attention, so each new frame goes through the encoder exactly once. The
first request of a session (or the first after ``reset``) fills the history by
repeating its frame. A request whose ``frame_id`` equals the session's last one (a
client retry) is not encoded again and does not advance the history.

A request that carries its earlier frames (``history``, docs/protocol.md "History")
is answered from them alone: all its frames are encoded (in the round's one encoder
call), padded at the front with the oldest one to To, and the session's stored
history is neither read nor changed. Such a request gives the same chunk, under the
same noise, on any runtime of the same bundle.

Frame cache: the features (and attention) of each encoded frame are kept, keyed by a
digest of the frame's raw images and state (``feature_cache`` frames, least recently
used first out). A frame that comes again, as the earlier frame of a later request
(``history``), is not encoded again. The encoder is deterministic, so a hit gives
what encoding would; a miss only costs the encoding.

Preprocessing is training's: centre crop ``crop_hw`` out of ``image_hw`` (top-left
corner at ``((H - h) // 2, (W - w) // 2)``), ``/ 255`` in float32, HWC -> CHW. ImageNet
normalisation and the state normaliser live inside the graphs.

Threads. onnxruntime's Python API can share one global thread pool between sessions
(``onnxruntime.set_global_thread_pool_sizes`` before the first session, then
``use_per_session_threads = False``), but that pool always spins (spinning cannot be
turned off from Python) and, once created, no session of the process may have its
own pool. Measured on the 2-core machine (4 sessions, calls 5 ms apart): per-session
pools with spinning off used 0.35 CPU-seconds per wall second, the global pool 1.24.
So the default is ``thread_pool="per-session"`` with spinning off, and every
runtime of the process runs its graphs under one process-wide lock: the encoder and
sampler of one or several runtimes (e.g. old and new model during a hot reload)
never compute at the same time, so ``intra_op_threads`` is the whole inference
thread budget. ``thread_pool="global"`` is available for machines with cores to spare.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from clients import layout
from clients.chunks import PREFIX_SCHEDULES, Prefix
from clients.errors import InvalidField
from clients.layout import crop_origin
from clients.protocol import ActRequest
from clients.rotation import action10_to_sim7

from .bundle import Bundle, Manifest, load_bundle

log = logging.getLogger(__name__)

#: Largest |value| accepted in a state or a prefix: robot states and actions are poses in
#: metres, rot6d entries and gripper openings; 1e38 is finite float32 yet overflows in the
#: model's first layers (and would then answer `internal`), so the bound is by range
INPUT_LIMIT = 1e4

#: Largest |value| accepted in client noise: the sampler's initial sample is standard
#: normal, and a draw beyond 50 has probability below 1e-500.
NOISE_LIMIT = 50.0

#: Serialises graph execution of every runtime in the process (see module docstring).
PROCESS_RUN_LOCK = threading.Lock()

_GLOBAL_POOL: dict[str, Any] = {"sizes": None}
_GLOBAL_POOL_LOCK = threading.Lock()


def _ensure_global_pool(intra: int, inter: int) -> tuple[int, int]:
    """Create onnxruntime's process-wide pools once; later calls reuse them."""
    import onnxruntime as ort

    with _GLOBAL_POOL_LOCK:
        if _GLOBAL_POOL["sizes"] is None:
            ort.set_global_thread_pool_sizes(intra, inter)
            _GLOBAL_POOL["sizes"] = (intra, inter)
        elif _GLOBAL_POOL["sizes"] != (intra, inter):
            log.warning("onnxruntime's global thread pool already exists with %s threads; %s ignored",
                        _GLOBAL_POOL["sizes"], (intra, inter))
        return _GLOBAL_POOL["sizes"]


def make_session_options(intra_op_threads: int = 1, inter_op_threads: int = 1, allow_spinning: bool = False,
                         thread_pool: str = "per-session"):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3
    if thread_pool == "global":
        _ensure_global_pool(intra_op_threads, inter_op_threads)
        so.use_per_session_threads = False
    elif thread_pool == "per-session":
        if _GLOBAL_POOL["sizes"] is not None:
            raise RuntimeError("onnxruntime's global thread pool exists in this process; "
                               "per-session pools are no longer possible (use thread_pool='global')")
        so.intra_op_num_threads = int(intra_op_threads)
        so.inter_op_num_threads = int(inter_op_threads)
    else:
        raise ValueError(f"thread_pool must be 'per-session' or 'global', not {thread_pool!r}")
    flag = "1" if allow_spinning else "0"
    so.add_session_config_entry("session.intra_op.allow_spinning", flag)
    so.add_session_config_entry("session.inter_op.allow_spinning", flag)
    return so


def crop_chw(image: np.ndarray, crop_hw: tuple[int, int]) -> np.ndarray:
    """Training's preprocessing of one uint8 (H, W, 3) frame: the centre crop
    (``clients.layout.crop_origin``), in [0, 1], float32 (3, h, w)."""
    ch, cw = crop_hw
    top, left = crop_origin(image.shape[:2], crop_hw)
    out = np.empty((3, ch, cw), np.float32)
    np.divide(image[top:top + ch, left:left + cw].transpose(2, 0, 1), np.float32(255.0), out=out, dtype=np.float32)
    return out


# ---------------------------------------------------------------------------------------
# data passed in and out
# ---------------------------------------------------------------------------------------


@dataclass
class Observation:
    """One validated, preprocessed request of one session (see ``PolicyRuntime.prepare``)."""

    session_id: str
    images: dict[str, np.ndarray]  # camera -> (3, crop_h, crop_w) float32
    state: np.ndarray  # (state_dim,) float32
    frame_id: int | None = None
    noise: np.ndarray | None = None  # (horizon, action_dim) float32
    reset: bool = False
    preprocess_ms: float = 0.0
    runtime_id: int = 0
    #: prefix-conditioned sampling: the committed actions placed at their chunk rows
    #: (horizon, action_dim) and each row's guidance weight (horizon,); None: plain
    prefix: tuple[np.ndarray, np.ndarray] | None = None
    #: the request's earlier frames (images, state), oldest first, preprocessed like its
    #: own; None: the session's stored history is used
    history: list[tuple[dict[str, np.ndarray], np.ndarray]] | None = None
    #: digests of the history's frames and of this one (the frame cache's keys)
    history_keys: list[bytes] = field(default_factory=list)
    key: bytes = b""


@dataclass
class ActResult:
    session_id: str
    frame_id: int | None
    action: np.ndarray  # (horizon, action_dim) float32
    action_sim7: np.ndarray | None  # (horizon, 7) float32, for pos|rot6d|gripper actions
    attention: dict[str, np.ndarray]  # camera -> (grid_h, grid_w) float32
    timing: dict[str, float]
    batch_size: int
    encoded: bool  # False when the frame was a repeat (same frame_id) and not re-encoded
    history_started: bool  # True when this request (re)started the session's history
    model_version: str


@dataclass
class RuntimeStats:
    encoder_calls: int = 0
    encoder_frames: int = 0
    sampler_calls: int = 0
    sampler_items: int = 0
    repeated_frames: int = 0
    #: frames of requests answered from the frame cache instead of the encoder
    cached_frames: int = 0
    sessions_started: int = 0
    sessions_evicted: int = 0


@dataclass
class _History:
    features: deque
    attention: dict[str, np.ndarray]
    frame_id: int | None
    last_used: float
    frames: int = 1


# ---------------------------------------------------------------------------------------
# runtime
# ---------------------------------------------------------------------------------------


class PolicyRuntime:
    """A loaded, verified bundle plus per-session observation history.

    Thread-safe: ``prepare`` may run on any thread; ``act`` / ``act_batch`` serialise
    on the runtime's own lock and on ``run_lock`` (process-wide by default).
    """

    def __init__(
        self,
        bundle_dir: str | Path,
        *,
        intra_op_threads: int = 1,
        inter_op_threads: int = 1,
        allow_spinning: bool = False,
        thread_pool: str = "per-session",
        providers: Sequence[str] | None = None,
        max_sessions: int = 1024,
        session_ttl_s: float | None = 600.0,
        max_batch: int = 8,
        seed: int | None = None,
        warmup_runs: int = 0,
        run_lock: Any = PROCESS_RUN_LOCK,
        feature_cache: int = 1024,
    ):
        self.thread_config = {"intra_op_threads": int(intra_op_threads), "inter_op_threads": int(inter_op_threads),
                              "allow_spinning": bool(allow_spinning), "thread_pool": thread_pool}
        t0 = time.perf_counter()
        self.bundle: Bundle = load_bundle(
            bundle_dir,
            session_options=lambda: make_session_options(intra_op_threads, inter_op_threads, allow_spinning,
                                                         thread_pool),
            providers=list(providers) if providers else None,
        )
        self.load_s = time.perf_counter() - t0
        m = self.bundle.manifest
        self.manifest: Manifest = m
        self.version = self.bundle.version
        self.loaded_at = time.time()
        self.max_sessions = int(max_sessions)
        self.session_ttl_s = session_ttl_s
        self.max_batch = max(1, int(max_batch))
        self._rng = np.random.default_rng(seed)
        self._run_lock = run_lock if run_lock is not None else threading.Lock()
        self._lock = threading.RLock()
        self._histories: OrderedDict[str, _History] = OrderedDict()
        #: frame digest -> (features, attention), see the module docstring
        self._features: OrderedDict[bytes, tuple[np.ndarray, dict[str, np.ndarray]]] = OrderedDict()
        self.feature_cache = max(0, int(feature_cache))
        self.stats = RuntimeStats()
        self.warmed = False
        self._closed = False
        self._cams = [(c.name, tuple(c.image_hw), tuple(c.crop_hw)) for c in m.cameras]
        self._image_hw = {c: hw for c, hw, _ in self._cams}
        self._state_keys = [(s.key, s.dim) for s in m.state]
        self._attention_outputs = [f"attention_{c}" for c, _, _ in self._cams] if m.has_attention else []
        self._enc_outputs = ["features"] + self._attention_outputs
        self._sim7 = m.is_pos_rot6d_gripper
        if warmup_runs:
            self.warmup(warmup_runs)

    # -- description ------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def trained(self) -> bool:
        return self.manifest.trained

    @property
    def cameras(self) -> list[str]:
        return [c for c, _, _ in self._cams]

    @property
    def image_hw(self) -> dict[str, tuple[int, int]]:
        """camera -> the (H, W) of the frames it takes (built once: read on every request)."""
        return self._image_hw

    @property
    def state_dim(self) -> int:
        return self.manifest.state_dim

    @property
    def n_obs_steps(self) -> int:
        return self.manifest.n_obs_steps

    @property
    def horizon(self) -> int:
        return self.manifest.horizon

    @property
    def action_dim(self) -> int:
        return self.manifest.action.dim

    def info(self) -> dict:
        """What ``GET /v1/model`` reports besides the manifest."""
        return {
            "name": self.name,
            "version": self.version,
            "trained": self.trained,
            "path": str(self.bundle.path),
            "loaded_at": self.loaded_at,
            "load_s": round(self.load_s, 4),
            "warmed": self.warmed,
            "cameras": self.cameras,
            "state": [{"key": k, "dim": d} for k, d in self._state_keys],
            "n_obs_steps": self.n_obs_steps,
            "horizon": self.horizon,
            "n_action_steps": self.manifest.n_action_steps,
            "action_dim": self.action_dim,
            "attention": bool(self._attention_outputs),
            "sim7": self._sim7,
            "prefix_conditioning": self.manifest.sampler.prefix if self.manifest.supports_prefix else None,
            "threads": dict(self.thread_config),
            "sessions": len(self._histories),
        }

    # -- validation + preprocessing ---------------------------------------------------------
    def preprocess_image(self, camera: str, image: Any) -> np.ndarray:
        """uint8 (H, W, 3) -> centre-cropped float32 (3, h, w) in [0, 1]."""
        for name, (ih, iw), (ch, cw) in self._cams:  # noqa: B007 (the match is used after break)
            if name == camera:
                break
        else:
            raise InvalidField(f"unknown camera {camera!r} (this model takes {self.cameras})", f"images.{camera}")
        fld = f"images.{camera}"
        if not isinstance(image, np.ndarray):
            raise InvalidField(f"camera {camera!r}: image must be a numpy array, got {type(image).__name__}", fld)
        if image.dtype != np.uint8:
            raise InvalidField(f"camera {camera!r}: image dtype must be uint8, got {image.dtype}", fld)
        if image.ndim != 3 or image.shape[2] != 3:
            raise InvalidField(
                f"camera {camera!r}: image must be (H, W, 3) RGB, got shape {list(image.shape)}", fld)
        if image.shape[:2] != (ih, iw):
            raise InvalidField(
                f"camera {camera!r}: image must be {ih}x{iw} (H x W), got {image.shape[0]}x{image.shape[1]}", fld)
        return crop_chw(image, (ch, cw))

    def state_vector(self, state: Any) -> np.ndarray:
        """A flat (state_dim,) array, or a mapping key -> values in the manifest's order."""
        if isinstance(state, Mapping):
            unknown = [k for k in state if k not in dict(self._state_keys)]
            if unknown:
                raise InvalidField(f"unknown state key(s) {unknown} (this model takes "
                                   f"{[k for k, _ in self._state_keys]})", f"state.{unknown[0]}")
            parts = []
            for key, dim in self._state_keys:
                if key not in state:
                    raise InvalidField(f"state key {key!r} is missing", f"state.{key}")
                v = self._numeric(state[key], f"state.{key}")
                if v.ndim != 1 or v.shape[0] != dim:
                    raise InvalidField(f"state {key!r} must have {dim} numbers, got shape {list(v.shape)}",
                                       f"state.{key}")
                self._in_range(v, f"state.{key}")
                parts.append(v)
            vec = np.concatenate(parts)
        else:
            vec = self._numeric(state, "state")
            if vec.ndim != 1 or vec.shape[0] != self.state_dim:
                raise InvalidField(f"state must have {self.state_dim} numbers "
                                   f"({' | '.join(f'{k} ({d})' for k, d in self._state_keys)}), "
                                   f"got shape {list(vec.shape)}", "state")
            self._in_range(vec, "state")
        return vec

    @staticmethod
    def _in_range(values: np.ndarray, fld: str) -> None:
        if np.abs(values).max(initial=0.0) > INPUT_LIMIT:
            raise InvalidField(f"values must be within +-{INPUT_LIMIT:g} (poses in metres, rot6d, gripper "
                               "opening); this is far outside any robot's range", fld)

    @staticmethod
    def _numeric(value: Any, fld: str) -> np.ndarray:
        try:
            arr = np.asarray(value)
        except Exception:
            raise InvalidField("must be numbers", fld) from None
        if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise InvalidField(f"must be numbers, got dtype {arr.dtype}", fld)
        with np.errstate(over="ignore", invalid="ignore"):
            arr = arr.astype(np.float32)
        if not np.all(np.isfinite(arr)):
            raise InvalidField("contains NaN or infinity (or a value too large for float32)", fld)
        return arr

    def prepare_request(self, session_id: str, request: ActRequest) -> Observation:
        """``prepare`` for a decoded protocol request."""
        history = None if request.history is None else [(f.images, f.state) for f in request.history]
        return self.prepare(session_id, request.images, request.state, noise=request.noise,
                            frame_id=request.frame_id, reset=request.reset, prefix=request.prefix,
                            history=history)

    def _digest(self, images: Mapping[str, Any], state: np.ndarray) -> bytes:
        """The frame cache's key: the raw images (uint8, in camera order) and the state."""
        h = hashlib.blake2b(digest_size=16)
        for c in self.cameras:
            h.update(np.ascontiguousarray(images[c]).data)
        h.update(state.astype(np.float32).tobytes())
        return h.digest()

    def _frame(self, images: Mapping[str, Any], state: Any) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """One frame's images and state, validated and preprocessed."""
        if not isinstance(images, Mapping):
            raise InvalidField("images must be a mapping camera -> image", "images")
        unknown = [c for c in images if c not in self.cameras]
        if unknown:
            raise InvalidField(f"unknown camera(s) {unknown} (this model takes {self.cameras})", f"images.{unknown[0]}")
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise InvalidField(f"camera(s) {missing} missing (this model takes {self.cameras})", f"images.{missing[0]}")
        return {c: self.preprocess_image(c, images[c]) for c in self.cameras}, self.state_vector(state)

    def _history(self, history: Any) -> list[tuple[dict[str, np.ndarray], np.ndarray, bytes]]:
        """A request's earlier frames, each checked as its own frame is (the field names
        say which: ``history.1.images.agentview``)."""
        room = self.n_obs_steps - 1
        if not isinstance(history, Sequence) or isinstance(history, (str, bytes)) or len(history) > room:
            raise InvalidField(f"history must be a list of at most {room} earlier frame(s) (this model sees "
                               f"{self.n_obs_steps} frames: the request's own and the ones before it)", "history")
        out = []
        for i, frame in enumerate(history):
            if not isinstance(frame, (tuple, list)) or len(frame) != 2:
                raise InvalidField("must be a frame (images, state)", f"history.{i}")
            try:
                crops, vec = self._frame(*frame)
            except InvalidField as exc:
                raise InvalidField(exc.message, f"history.{i}.{exc.field}") from None
            out.append((crops, vec, self._digest(frame[0], vec)))
        return out

    def prepare(self, session_id: str, images: Mapping[str, Any], state: Any, *, noise: Any = None,
                frame_id: int | None = None, reset: bool = False, prefix: Prefix | None = None,
                history: Sequence[tuple[Mapping[str, Any], Any]] | None = None) -> Observation:
        """Validate and preprocess one request. Raises ``InvalidField`` naming the field.
        ``prefix``: its fields as they came (each is checked here, named as on the wire).
        ``history``: the earlier frames (images, state), oldest first, at most To - 1,
        for a request answered without the session's stored history."""
        t0 = time.perf_counter()
        if not isinstance(session_id, str) or not session_id:
            raise InvalidField("session id must be a non-empty string", "session_id")
        crops, vec = self._frame(images, state)
        earlier = None if history is None else self._history(history)
        nz = None
        if noise is not None:
            nz = self._numeric(noise, "noise")
            if nz.shape != (self.horizon, self.action_dim):
                raise InvalidField(f"noise must have shape {[self.horizon, self.action_dim]}, got {list(nz.shape)}",
                                   "noise")
            if np.abs(nz).max(initial=0.0) > NOISE_LIMIT:
                # finite but huge noise (3e38) drives the sampler to NaN actions
                raise InvalidField(f"noise must be standard-normal draws: every |value| <= {NOISE_LIMIT:g}", "noise")
        if frame_id is not None and (isinstance(frame_id, bool) or not isinstance(frame_id, (int, np.integer))):
            raise InvalidField("frame_id must be an integer", "frame_id")
        guide = None if prefix is None else self._prefix(prefix)
        key = self._digest(images, vec)
        return Observation(session_id, crops, vec, None if frame_id is None else int(frame_id), nz, bool(reset),
                           (time.perf_counter() - t0) * 1e3, id(self), guide,
                           history=None if earlier is None else [(c, v) for c, v, _ in earlier],
                           history_keys=[] if earlier is None else [k for _, _, k in earlier], key=key)

    def _prefix(self, prefix: Prefix) -> tuple[np.ndarray, np.ndarray]:
        """The committed rows at their places in the chunk (row ``action_start`` is the
        observation's tick) and their guidance weights (``clients.chunks.prefix_weights``)."""
        if not self.manifest.supports_prefix:
            raise InvalidField(f"model {self.name!r} does not take a prefix (its bundle has no prefix-conditioned "
                               "sampler; export it again without --no-prefix)", "prefix")
        rows = self._numeric(prefix.actions, "prefix")
        self._in_range(rows, "prefix")
        start = layout.action_start(self.n_obs_steps)
        room = self.horizon - start
        if rows.ndim != 2 or rows.shape[1] != self.action_dim or not 1 <= rows.shape[0] <= room:
            raise InvalidField(f"prefix must be (rows, {self.action_dim}) with 1 to {room} rows (the chunk's rows "
                               f"from the observation's tick on), got shape {list(rows.shape)}", "prefix")
        steps = rows.shape[0] if prefix.steps is None else prefix.steps
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or not 0 <= steps <= rows.shape[0]:
            raise InvalidField(f"prefix_steps must be an integer in [0, {rows.shape[0]}]", "prefix_steps")
        schedule = "soft" if prefix.schedule is None else prefix.schedule
        if not isinstance(schedule, str) or schedule not in PREFIX_SCHEDULES:
            raise InvalidField(f"prefix_schedule must be one of {list(PREFIX_SCHEDULES)}", "prefix_schedule")
        return Prefix(rows, int(steps), schedule).placed(self.horizon, start)

    # -- inference ------------------------------------------------------------------------
    def act(self, session_id: str, images: Mapping[str, Any], state: Any, **options: Any) -> ActResult:
        """Validate, preprocess and run one request of one session (``options``: those
        of ``prepare``)."""
        return self.act_batch([self.prepare(session_id, images, state, **options)])[0]

    def act_batch(self, observations: Sequence[Observation]) -> list[ActResult]:
        """Run several sessions' requests with one encoder call (for the new frames) and
        one sampler call per round. Requests of the same session are applied in order
        (one round per repeat). Results come back in the order given."""
        if self._closed:
            raise RuntimeError("runtime is closed")
        for o in observations:
            if o.runtime_id != id(self):
                raise ValueError("observation was prepared by another runtime (prepare it with this one)")
        results: list[ActResult | None] = [None] * len(observations)
        pending = list(range(len(observations)))
        with self._lock:
            while pending:
                round_idx, later, seen = [], [], set()
                for i in pending:
                    sid = observations[i].session_id
                    if sid in seen or len(round_idx) >= self.max_batch:
                        later.append(i)
                    else:
                        seen.add(sid)
                        round_idx.append(i)
                for i, r in zip(round_idx, self._run_round([observations[i] for i in round_idx])):
                    results[i] = r
                pending = later
        return results  # type: ignore[return-value]

    def _encode(self, frames: list[tuple[dict[str, np.ndarray], np.ndarray]]) -> tuple[np.ndarray, list, float]:
        """One encoder call over frames (images, state): features (n, F), each camera's
        attention maps (n, gh, gw) where the model has them, and the call's time (ms)."""
        feed = {f"image_{c}": np.stack([f[0][c] for f in frames]) for c in self.cameras}
        feed["state"] = np.stack([f[1] for f in frames])
        t0 = time.perf_counter()
        with self._run_lock:
            outs = self.bundle.encoder.run(self._enc_outputs, feed)
        self.stats.encoder_calls += 1
        self.stats.encoder_frames += len(frames)
        return outs[0], outs[1:], (time.perf_counter() - t0) * 1e3

    def _cached(self, key: bytes) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        hit = self._features.get(key)
        if hit is not None:
            self._features.move_to_end(key)
        return hit

    def _remember(self, key: bytes, entry: tuple[np.ndarray, dict[str, np.ndarray]]) -> None:
        if self.feature_cache:
            self._features[key] = entry
            while len(self._features) > self.feature_cache:
                self._features.popitem(last=False)

    def _run_round(self, obs: list[Observation]) -> list[ActResult]:
        now = time.monotonic()
        self._expire(now)
        need: dict[int, list[bytes]] = {}  # request -> the keys of its frames, oldest first
        found: dict[bytes, tuple[np.ndarray, dict[str, np.ndarray]]] = {}  # key -> (features, attention)
        todo: dict[bytes, tuple[dict[str, np.ndarray], np.ndarray]] = {}  # what this round encodes

        def want(key: bytes, frame: tuple[dict[str, np.ndarray], np.ndarray]) -> None:
            if key in found or key in todo:
                return
            hit = self._cached(key)
            if hit is None:
                todo[key] = frame
            else:
                found[key] = hit
                self.stats.cached_frames += 1

        for k, o in enumerate(obs):
            if o.history is not None:  # stateless: all its frames, the stored history untouched
                keys = [*o.history_keys, o.key]
                for key, frame in zip(keys, [*o.history, (o.images, o.state)]):
                    want(key, frame)
                need[k] = layout.pad_frames(keys, self.n_obs_steps)
                continue
            h = self._histories.get(o.session_id)
            if o.reset and h is not None:
                del self._histories[o.session_id]
                h = None
            if h is not None and o.frame_id is not None and h.frame_id == o.frame_id:
                continue  # a retry of the frame the history already holds
            want(o.key, (o.images, o.state))
            need[k] = [o.key]
        enc_ms = 0.0
        if todo:
            feats, atts, enc_ms = self._encode(list(todo.values()))
            for j, key in enumerate(todo):
                entry = (feats[j].copy(), {c: atts[i][j].copy() for i, c in enumerate(self.cameras)} if atts else {})
                found[key] = entry
                self._remember(key, entry)
        started = set()
        for k, keys in need.items():
            o = obs[k]
            if o.history is not None:
                continue
            feat, att = found[keys[0]]
            h = self._histories.get(o.session_id)
            if h is None:
                h = _History(deque(maxlen=self.n_obs_steps), att, o.frame_id, now)
                layout.observe(h.features, feat, self.n_obs_steps)
                self._histories[o.session_id] = h
                self.stats.sessions_started += 1
                started.add(k)
            else:
                layout.observe(h.features, feat, self.n_obs_steps)
                h.attention, h.frame_id, h.frames = att, o.frame_id, h.frames + 1
        self.stats.repeated_frames += len(obs) - len(need)
        stacks, maps = [], []
        for k, o in enumerate(obs):
            if o.history is not None:
                stacks.append(np.stack([found[key][0] for key in need[k]]))
                maps.append(found[need[k][-1]][1])
                continue
            h = self._histories[o.session_id]
            h.last_used = now
            self._histories.move_to_end(o.session_id)
            stacks.append(np.stack(h.features))
            maps.append(h.attention)
        features = np.stack(stacks).astype(np.float32, copy=False)
        noise = np.stack([
            o.noise if o.noise is not None
            else self._rng.standard_normal((self.horizon, self.action_dim), dtype=np.float32)
            for o in obs
        ])
        feed = self._sampler_feed(features, noise, [o.prefix for o in obs])
        t0 = time.perf_counter()
        with self._run_lock:
            (actions,) = self.bundle.sampler.run(["action"], feed)
        smp_ms = (time.perf_counter() - t0) * 1e3
        self.stats.sampler_calls += 1
        self.stats.sampler_items += len(obs)
        t0 = time.perf_counter()
        sim7 = action10_to_sim7(actions).astype(np.float32) if self._sim7 else None
        self._evict()
        post_ms = (time.perf_counter() - t0) * 1e3
        out = []
        for k, o in enumerate(obs):
            out.append(ActResult(
                session_id=o.session_id, frame_id=o.frame_id, action=actions[k],
                action_sim7=None if sim7 is None else sim7[k],
                attention=dict(maps[k]),
                timing={"preprocess_ms": o.preprocess_ms, "encode_ms": enc_ms, "sample_ms": smp_ms,
                        "postprocess_ms": post_ms, "inference_ms": o.preprocess_ms + enc_ms + smp_ms + post_ms},
                batch_size=len(obs), encoded=k in need, history_started=k in started,
                model_version=self.version,
            ))
        return out

    # -- sessions -------------------------------------------------------------------------
    def reset(self, session_id: str) -> bool:
        """Forget a session's history; its next request starts afresh. True if it existed."""
        with self._lock:
            return self._histories.pop(session_id, None) is not None

    def sessions(self) -> list[str]:
        with self._lock:
            return list(self._histories)

    def session_count(self) -> int:
        """How many sessions have a history, without waiting for a batch that holds the
        lock: ``len`` of a dict is atomic, and a gauge may be one request stale."""
        return len(self._histories)

    def session_frames(self, session_id: str) -> int:
        with self._lock:
            h = self._histories.get(session_id)
            return 0 if h is None else h.frames

    def _expire(self, now: float) -> None:
        if not self.session_ttl_s:
            return
        while self._histories:
            sid, h = next(iter(self._histories.items()))
            if now - h.last_used <= self.session_ttl_s:
                break
            del self._histories[sid]
            self.stats.sessions_evicted += 1

    def _evict(self) -> None:
        while len(self._histories) > self.max_sessions:
            self._histories.popitem(last=False)
            self.stats.sessions_evicted += 1

    # -- warm-up ------------------------------------------------------------------------------
    def warmup(self, runs: int = 3, batch_sizes: Iterable[int] | None = None) -> float:
        """Run both graphs on synthetic inputs (batch 1 and ``max_batch``); no history is
        touched. Returns the seconds spent."""
        t0 = time.perf_counter()
        sizes = sorted(set(batch_sizes or (1, self.max_batch)))
        rng = np.random.default_rng(0)
        f = self.manifest.model.feature_dim
        for b in sizes:
            feed = {f"image_{c}": rng.random((b, 3, ch, cw), dtype=np.float32) for c, _, (ch, cw) in self._cams}
            feed["state"] = np.zeros((b, self.state_dim), np.float32)
            sfeed = self._sampler_feed(np.zeros((b, self.n_obs_steps, f), np.float32),
                                       rng.standard_normal((b, self.horizon, self.action_dim), dtype=np.float32))
            for _ in range(max(1, runs)):
                with self._run_lock:
                    self.bundle.encoder.run(self._enc_outputs, feed)
                    self.bundle.sampler.run(["action"], sfeed)
        self.warmed = True
        return time.perf_counter() - t0

    def _sampler_feed(self, features: np.ndarray, noise: np.ndarray,
                      prefixes: Sequence[tuple[np.ndarray, np.ndarray] | None] = ()) -> dict[str, np.ndarray]:
        """The sampler's inputs; a prefix-conditioned graph gets zero weights for every
        item without a prefix, which computes exactly the plain sampler (docs/bundle.md)."""
        feed = {"features": features, "noise": noise}
        if self.manifest.supports_prefix:
            feed["prefix"] = np.zeros((len(noise), self.horizon, self.action_dim), np.float32)
            feed["prefix_weight"] = np.zeros((len(noise), self.horizon), np.float32)
            for k, p in enumerate(prefixes):
                if p is not None:
                    feed["prefix"][k], feed["prefix_weight"][k] = p
        return feed

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._histories.clear()
            self._features.clear()
            self.bundle.encoder = None
            self.bundle.sampler = None
