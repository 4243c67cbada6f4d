"""The chunk executor: the control loop between a policy and a robot.

    ex = ChunkExecutor(policy, ExecutorConfig(rate_hz=10, low_water=2))
    ex.reset()
    while running:
        ex.step(robot)          # waits for the tick, observes, picks the action, applies it
    print(ex.stats.summary())

Time is counted in control ticks. The chunk requested with the observation of tick
``k`` holds, in its executable rows, the actions meant for ticks ``k, k+1, ...``
(observation time + i x dt). The executor keeps a queue of actions keyed by tick and
each tick executes the one meant for it:

- **asynchronous requests**: when at most ``low_water`` actions remain queued and no
  request is in flight, the current observation goes to the policy; in wall-clock
  mode the request runs on a worker thread and the robot keeps executing the queue,
  so in steady state it never waits for inference;
- **latency compensation**: a chunk that arrives at tick ``j`` > ``k`` has rows for
  ticks that have passed; those are dropped (counted in ``dropped_steps``), and the
  delay ``j - k`` (ticks) and its wall time (ms) are recorded;
- **blending** (``blend`` = m, optional): where a new chunk overlaps actions already
  queued, each tick's action is the weighted mean of every prediction made for it,
  the i-th prediction (0 = oldest) weighing ``exp(-m * i)``, the temporal ensembling
  of ACT (Zhao et al., 2023); m > 0 favours older predictions, m < 0 newer ones. The
  rot6d part is averaged component-wise, which stays a valid input (every consumer
  orthonormalises it). Without blending a new chunk replaces the queue;
- **underrun**: a tick with no queued action either holds the last target
  (``underrun="hold"``: the last action is sent again) or stops the loop
  (``"stop"``: :class:`ExecutorStopped`); both are counted. Holding is bounded:
  after ``max_hold_s`` without a fresh action the loop stops too;
- **prefix conditioning** (``prefix="hard"`` or ``"soft"``, Real-Time Chunking):
  each request carries the actions already queued for the observation's tick and
  after (``clients.policy.Prefix``) and the number of them expected to execute
  before the chunk arrives (the largest delay, in ticks, of the last few chunks),
  and the policy generates a chunk that continues them. A policy whose spec has no
  ``prefix_conditioning`` gets plain requests (``prefix_fallback`` is then True):
  latency compensation alone;
- **rows**: how many rows of each chunk, from its first executable one, are queued
  (default the chunk's ``n_steps``; up to the rest of the horizon, which long
  delays need);
- **clocks**: ``clock="wall"`` paces ticks on the monotonic clock (a real robot;
  ticks missed because the loop ran late are skipped and counted as
  ``overrun_ticks``); ``clock="stepped"`` is simulation, where a tick is one
  ``step`` call: the request is computed at once and its chunk delivered later, as
  a real robot would see it: ``delay_ticks`` ticks, or an injected ``delay_ms``
  (plus normal jitter of ``delay_jitter_ms``, drawn from ``delay_seed``: repeatable)
  rounded up to whole ticks, or, with ``delay_measured``, the request's real round
  trip in ticks. With ``synchronous`` the simulation instead pauses while the
  chunk is computed (delivered at once) and the pause is added to ``paused_s``, as
  a robot that stops for each chunk would spend it.

Smoothness, for comparing these modes: at every tick where the executed action
comes from a newer chunk than the tick before, the jump in commanded position is
recorded (``boundary_jump_m``), and every tick's jerk of the commanded position
(third difference / dt^3, ``jerk``).

The first chunk of an episode is waited for (nothing is applied before it; a
failed first request is tried again one tick later with a fresh observation). A
request that fails for transport reasons (connection, timeout, overloaded,
restarting, stale) is counted and sent again as soon as its failure is seen, with
the observation of that tick; after ``max_failures`` such failures in a row, or at
once on a refusal that would repeat (``unauthorized``, ``invalid_field``, ...), the
executor raises :class:`clients.policy.PolicyUnavailable`. Other exceptions from a
policy are bugs and propagate unchanged.

Frames (``frames``): the model conditions on its last To observed frames. With
``"request"`` (the default) the executor sends with each request the frames of its
last To - 1 requests (``Observation.history``): the spacing is the requests'
(``low_water`` and the clock set it; one chunk of 8 actions at the simulator's
defaults), which the shipped models did best with (docs/results.md, "Frames").
With ``"tick"`` it keeps the observations of the last To - 1 ticks and sends
them instead, so the model sees consecutive control ticks, as in its training
windows. Either way each request is whole by itself, and any server replica can
answer it. With ``"server"`` nothing is sent: the policy (or its server) keeps the frames of the
requests, the same spacing as ``"request"``, tied to one server. An observation
that already carries a history is sent as it is.
"""

from __future__ import annotations

import http.client
import math
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Literal, Protocol

import numpy as np

from .errors import InvalidField, ServiceError
from .policy import Chunk, Observation, Policy, PolicyUnavailable, Prefix
from .stats import percentiles

#: error codes worth retrying: the next request may well succeed
TRANSIENT_CODES = frozenset({"timeout", "overloaded", "not_ready", "stale", "internal", "superseded"})


def delay_ticks(ms: float, rate_hz: float) -> int:
    """The whole control ticks a delay of ``ms`` milliseconds spans at ``rate_hz``
    (rounded up: a chunk that comes 1 ms after a tick joins the next one)."""
    return max(0, math.ceil(ms * rate_hz / 1e3 - 1e-9))


class Robot(Protocol):
    """What the executor drives: a robot that gives observations and takes actions."""

    def observe(self) -> Observation:
        ...

    def apply(self, action: np.ndarray) -> None:
        ...


class ExecutorStopped(RuntimeError):
    """The loop stopped on purpose (``underrun="stop"`` and no action for a tick)."""


@dataclass
class ExecutorConfig:
    rate_hz: float = 10.0
    #: request the next chunk when at most this many actions remain queued
    low_water: int = 0
    #: temporal-ensembling decay m, or None to let each new chunk replace the queue
    blend: float | None = None
    underrun: Literal["hold", "stop"] = "hold"
    clock: Literal["wall", "stepped"] = "wall"
    #: stepped clock only: ticks between a request and the arrival of its chunk
    delay_ticks: int = 0
    #: stepped clock only: injected delay (ms; overrides delay_ticks), its normal jitter
    #: (standard deviation, ms) and the seed the jitter is drawn from
    delay_ms: float | None = None
    delay_jitter_ms: float = 0.0
    delay_seed: int = 0
    #: stepped clock only: delay each chunk by its real round trip, in whole ticks
    delay_measured: bool = False
    #: stepped clock only: the simulation pauses for each chunk (the delay is counted in
    #: paused_s, not in ticks)
    synchronous: bool = False
    #: rows of each chunk to queue, from its first executable row (None: its n_steps)
    rows: int | None = None
    #: prefix-conditioned requests: "off", "hard" or "soft" (clients.policy.Prefix)
    prefix: Literal["off", "hard", "soft"] = "off"
    #: consecutive failed requests before PolicyUnavailable
    max_failures: int = 3
    #: longest the last target may be held without a fresh action (seconds; None: no limit)
    max_hold_s: float | None = 2.0
    #: the earlier frames each request carries: "tick", the last To - 1 ticks' (the spacing
    #: the model was trained on); "request", the last To - 1 requests'; "server": none, the
    #: policy (its server) keeps the frames of the requests
    frames: Literal["tick", "request", "server"] = "request"

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"rate_hz must be a positive number, got {self.rate_hz!r}")
        if self.low_water < 0:
            raise ValueError(f"low_water must be >= 0, got {self.low_water}")
        if self.underrun not in ("hold", "stop"):
            raise ValueError(f"underrun must be 'hold' or 'stop', got {self.underrun!r}")
        if self.clock not in ("wall", "stepped"):
            raise ValueError(f"clock must be 'wall' or 'stepped', got {self.clock!r}")
        if self.delay_ticks < 0 or (self.delay_ticks and self.clock != "stepped"):
            raise ValueError("delay_ticks is a non-negative number of ticks, for the stepped clock only")
        if self.delay_ms is not None and not (self.delay_ms >= 0 and math.isfinite(self.delay_ms)):
            raise ValueError(f"delay_ms must be a non-negative number of milliseconds, got {self.delay_ms!r}")
        if not (self.delay_jitter_ms >= 0 and math.isfinite(self.delay_jitter_ms)):
            raise ValueError(f"delay_jitter_ms must be a non-negative number, got {self.delay_jitter_ms!r}")
        injected = self.delay_ms is not None or self.delay_jitter_ms or self.delay_measured or self.synchronous
        if injected and self.clock != "stepped":
            raise ValueError("delay_ms, delay_jitter_ms, delay_measured and synchronous are for the stepped clock")
        if self.delay_measured and self.delay_ms is not None:
            raise ValueError("delay_measured and delay_ms exclude each other")
        if self.rows is not None and self.rows < 1:
            raise ValueError(f"rows must be at least 1, got {self.rows}")
        if self.prefix not in ("off", "hard", "soft"):
            raise ValueError(f"prefix must be 'off', 'hard' or 'soft', got {self.prefix!r}")
        if self.prefix != "off" and self.blend is not None:
            raise ValueError("prefix conditioning and blending exclude each other (a prefixed chunk already "
                             "continues the queue)")
        if self.prefix != "off" and self.low_water < 1:
            raise ValueError("prefix conditioning needs low_water >= 1: a request made when the queue is empty "
                             "has no committed actions to continue")
        if self.delay_jitter_ms and self.delay_ms is None:
            raise ValueError("delay_jitter_ms is the jitter of delay_ms; set delay_ms too")
        if self.delay_seed < 0:
            raise ValueError(f"delay_seed must be >= 0, got {self.delay_seed}")
        if self.max_failures < 1:
            raise ValueError("max_failures must be at least 1")
        if self.blend is not None and not math.isfinite(self.blend):
            raise ValueError("blend must be a finite number or None")
        if self.max_hold_s is not None and not self.max_hold_s > 0:
            raise ValueError("max_hold_s must be a positive number of seconds or None")
        if self.frames not in ("tick", "request", "server"):
            raise ValueError(f"frames must be 'tick', 'request' or 'server', got {self.frames!r}")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def max_hold_ticks(self) -> int | None:
        return None if self.max_hold_s is None else max(1, math.ceil(self.max_hold_s * self.rate_hz - 1e-9))


@dataclass
class ExecutorStats:
    ticks: int = 0
    requests: int = 0
    chunks: int = 0
    failures: int = 0
    underruns: int = 0
    dropped_steps: int = 0
    blended_steps: int = 0
    overrun_ticks: int = 0
    #: ticks of the episode's start that went by without a first chunk (nothing applied)
    startup_ticks: int = 0
    round_trip_ms: list[float] = field(default_factory=list)
    delay_ticks: list[int] = field(default_factory=list)
    delay_ms: list[float] = field(default_factory=list)
    #: requests that carried a prefix
    prefix_requests: int = 0
    #: synchronous stepped clock: time the robot stood still waiting for chunks (s)
    paused_s: float = 0.0
    #: commanded-position jump (m) at each tick that switched to a newer chunk
    boundary_jump_m: list[float] = field(default_factory=list)
    #: commanded-position change (m) from each tick to the next, for scale
    step_m: list[float] = field(default_factory=list)
    #: |third difference of the commanded position| / dt^3 (m/s^3), every tick
    jerk: list[float] = field(default_factory=list)
    last_error: str | None = None

    def summary(self, rate_hz: float | None = None) -> dict:
        out = {k: v for k, v in asdict(self).items() if not isinstance(v, list)}
        out["round_trip_ms"] = percentiles(self.round_trip_ms)
        out["delay_ms"] = percentiles(self.delay_ms)
        out["delay_ticks_mean"] = float(np.mean(self.delay_ticks)) if self.delay_ticks else None
        out["boundary_jump_m_mean"] = float(np.mean(self.boundary_jump_m)) if self.boundary_jump_m else None
        out["jerk_mean"] = float(np.mean(self.jerk)) if self.jerk else None
        out["step_m_mean"] = float(np.mean(self.step_m)) if self.step_m else None
        if rate_hz:
            minutes = self.ticks / rate_hz / 60.0
            out["underruns_per_min"] = self.underruns / minutes if minutes else None
        return out

    def merge(self, other: "ExecutorStats") -> None:
        for k, v in asdict(other).items():
            if isinstance(v, list):
                getattr(self, k).extend(v)
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                setattr(self, k, getattr(self, k) + v)
        self.last_error = other.last_error or self.last_error


@dataclass
class _Queued:
    """The action queued for one tick: with blending (``ExecutorConfig.blend``), the
    weighted sum of every chunk's row for it so far and the sum of their weights."""

    weighted: np.ndarray  # sum of weight * row
    weight: float  # sum of the weights
    predictions: int  # how many chunks' rows went in (the next one weighs exp(-blend * predictions))
    serial: int  # the latest of those chunks (motion statistics split at chunk boundaries)

    @property
    def action(self) -> np.ndarray:
        return self.weighted / self.weight

    def blend(self, row: np.ndarray, weight: float, serial: int) -> None:
        self.weighted = self.weighted + weight * row
        self.weight += weight
        self.predictions += 1
        self.serial = serial


@dataclass
class _Pending:
    obs_tick: int
    sent: float  # perf_counter when the observation went out
    future: Future | None = None  # wall clock
    result: tuple[Chunk, float] | None = None  # stepped clock: computed at once, delivered at `due`
    error: BaseException | None = None
    due: int = 0


class ChunkExecutor:
    """Runs a :class:`clients.policy.Policy` at a fixed rate (see the module docstring).

    ``noise_fn(tick)``, when given, supplies the sampler's initial noise for the
    request made at that tick (reproducible comparisons); ``delay_seed`` (default the
    config's) seeds the injected delay jitter, e.g. per episode."""

    def __init__(self, policy: Policy, config: ExecutorConfig | None = None,
                 noise_fn: Callable[[int], np.ndarray] | None = None, delay_seed: Any = None):
        self.policy = policy
        self.config = config or ExecutorConfig()
        self.noise_fn = noise_fn
        self._delay_seed = self.config.delay_seed if delay_seed is None else delay_seed
        self._delay_rng = np.random.default_rng(self._delay_seed)
        self._prefix_ok: bool | None = None  # whether the policy takes a prefix (asked once)
        self._serial = 0  # arrival count: which chunk a queued action came from
        self._last_serial = 0
        self._positions: list[np.ndarray] = []  # last commanded positions, for the jerk
        self._recent_delays: list[int] = []  # ticks of the last few chunks' delays
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="chunk-request") if self.config.clock == "wall" else None
        self.stats = ExecutorStats()
        self.last_chunk: Chunk | None = None
        self._queue: dict[int, _Queued] = {}  # tick -> what is queued for it
        self._pending: _Pending | None = None
        self._started = False
        self._consecutive_failures = 0
        self._held = 0
        self._last_action: np.ndarray | None = None
        self._t0 = 0.0
        self.tick = 0
        #: the observations of the ticks before this one (frames="tick"), oldest first
        self._earlier: deque | None = None

    # -- episode --------------------------------------------------------------------------
    def reset(self) -> None:
        """New episode: the policy's history, the queue, the tick count and the stats.
        A request still in flight is waited for first (at most the policy's own
        timeout): a policy serves one caller at a time."""
        self._drain()
        self.policy.reset()
        self._queue.clear()
        self._pending = None
        self._started = False
        self._consecutive_failures = 0
        self._held = 0
        self._last_action = None
        self.last_chunk = None
        self.stats = ExecutorStats()
        self.tick = 0
        self._delay_rng = np.random.default_rng(self._delay_seed)
        self._serial = self._last_serial = 0
        self._positions = []
        self._recent_delays = []
        if self._earlier is not None:
            self._earlier.clear()

    @property
    def prefix_fallback(self) -> bool:
        """True when prefix conditioning was asked for but the policy does not take one."""
        return self.config.prefix != "off" and self._prefix_ok is False

    def close(self) -> None:
        """Wait for a request in flight (so the policy is free again), stop the worker."""
        self._drain()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> "ChunkExecutor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def queued(self) -> int:
        """Actions queued for this tick and later."""
        return sum(1 for t in self._queue if t >= self.tick)

    @property
    def in_flight(self) -> bool:
        return self._pending is not None

    @property
    def started(self) -> bool:
        """True once the episode's first chunk has arrived."""
        return self._started

    # -- the loop -------------------------------------------------------------------------
    def step(self, robot: Robot) -> np.ndarray | None:
        """One control tick: wait for its time (wall clock), observe, act, apply.
        Returns the action applied, or None while the episode's first chunk has not
        come (nothing is applied then; the next attempt observes afresh)."""
        if self.config.clock == "wall":
            if self._started:
                self._wait_for_tick()
            elif self.stats.startup_ticks:
                time.sleep(self.config.dt)  # a failed first request: try again a tick later
        obs = robot.observe()
        action = self.act_tick(obs)
        if action is not None:
            robot.apply(action)
        return action

    def act_tick(self, obs: Observation) -> np.ndarray | None:
        """The action for the current tick given its observation; advances the tick.
        None (and no tick) while the episode's first chunk is still missing."""
        j = self.tick
        obs = self._with_history(obs)
        if not self._started:
            if not self._startup(obs):
                return None
        else:
            self._collect(j)
            if self._pending is None and self.queued <= self.config.low_water:
                self._submit(obs, j)
                self._collect(j)
        for t in [t for t in self._queue if t < j]:
            del self._queue[t]
        slot = self._queue.pop(j, None)
        self.stats.ticks += 1
        self.tick = j + 1
        if slot is None:
            self.stats.underruns += 1
            self._held += 1
            if self.config.underrun == "stop" or self._last_action is None:
                raise ExecutorStopped(f"no action queued for tick {j} (underrun)")
            limit = self.config.max_hold_ticks
            if limit is not None and self._held > limit:
                raise ExecutorStopped(f"held the last target for {self._held} ticks without a fresh action "
                                      f"(max_hold_s {self.config.max_hold_s}); last error: {self.stats.last_error}")
            self._record_motion(self._last_action, self._last_serial)
            return self._last_action.copy()
        self._held = 0
        action = slot.action.astype(np.float32)
        self._last_action = action
        self._record_motion(action, slot.serial)
        return action.copy()

    def _record_motion(self, action: np.ndarray, serial: int) -> None:
        """Smoothness figures of the commanded position (the action's first 3 numbers)."""
        pos = np.asarray(action[:3], np.float64)
        if self._last_serial and serial != self._last_serial and self._positions:
            self.stats.boundary_jump_m.append(float(np.linalg.norm(pos - self._positions[-1])))
        self._last_serial = serial
        if self._positions:
            self.stats.step_m.append(float(np.linalg.norm(pos - self._positions[-1])))
        self._positions = [*self._positions[-3:], pos]
        if len(self._positions) == 4:
            p0, p1, p2, p3 = self._positions
            self.stats.jerk.append(float(np.linalg.norm(p3 - 3 * p2 + 3 * p1 - p0)) * self.config.rate_hz ** 3)

    # -- internals ------------------------------------------------------------------------
    def _with_history(self, obs: Observation) -> Observation:
        """This tick's observation with the earlier frames it is sent with: the last
        ticks' (frames="tick": every tick is remembered, requested or not) or the last
        requests' (frames="request": ``_remember_sent`` keeps those)."""
        if self.config.frames == "server" or obs.history is not None:
            return obs
        if self._earlier is None:
            try:
                to = int(getattr(self.policy.spec, "n_obs_steps", 1))
            except Exception:  # the spec is fetched from a server that is not there: the request reports it
                return replace(obs, history=())
            self._earlier = deque(maxlen=max(0, to - 1))
        out = replace(obs, history=tuple(self._earlier))
        if self.config.frames == "tick" and self._earlier.maxlen:
            self._earlier.append(obs)
        return out

    def _remember_sent(self, obs: Observation) -> None:
        """frames="request": a frame that goes out in a request is an earlier frame of
        the requests after it (on this, the caller's, thread)."""
        if self.config.frames == "request" and self._earlier is not None and self._earlier.maxlen:
            self._earlier.append(replace(obs, history=None))

    def _startup(self, obs: Observation) -> bool:
        """The first chunk of an episode is waited for: the robot has not moved yet. One
        attempt per tick, each with a fresh observation (a retried old one would be
        refused as stale)."""
        t0 = time.perf_counter()
        try:
            chunk, back = self._call(obs, self.tick)
        except Exception as exc:
            self.stats.startup_ticks += 1
            self._failed(exc)
            return False
        self._remember_sent(obs)  # the episode's first frame: an earlier frame once it has its chunk
        self._arrived(chunk, self.tick, self.tick, t0, back)
        self._started = True
        self._t0 = time.monotonic() - self.tick * self.config.dt
        return True

    def _call(self, obs: Observation, tick: int, prefix: Prefix | None = None) -> tuple[Chunk, float]:
        """The policy's chunk and the perf_counter time it came back."""
        self.stats.requests += 1
        noise = self.noise_fn(tick) if self.noise_fn is not None else None
        kwargs: dict[str, Any] = {}
        if noise is not None:
            kwargs["noise"] = noise
        if prefix is not None:
            kwargs["prefix"] = prefix
            self.stats.prefix_requests += 1
        chunk = self.policy.act(obs, **kwargs)
        return chunk, time.perf_counter()

    def _submit(self, obs: Observation, tick: int) -> None:
        prefix = self._make_prefix(tick)
        self._remember_sent(obs)
        sent = time.perf_counter()
        if self._pool is not None:
            self._pending = _Pending(tick, sent, future=self._pool.submit(self._call, obs, tick, prefix))
            return
        pending = _Pending(tick, sent)
        try:
            pending.result = self._call(obs, tick, prefix)
        except Exception as exc:
            pending.error = exc
        pending.due = tick + self._stepped_delay(pending)
        self._pending = pending

    def _stepped_delay(self, pending: _Pending) -> int:
        """Ticks until a stepped-clock request's chunk joins the queue (see the module
        docstring); a synchronous one pauses the simulation instead."""
        c = self.config
        measured_ms = ((pending.result[1] if pending.result else time.perf_counter()) - pending.sent) * 1e3
        if c.delay_ms is not None:
            delay_ms = c.delay_ms
            if c.delay_jitter_ms:
                delay_ms = max(0.0, delay_ms + c.delay_jitter_ms * float(self._delay_rng.standard_normal()))
        elif c.delay_measured or c.synchronous:
            delay_ms = measured_ms
        else:
            return c.delay_ticks
        if c.synchronous:
            self.stats.paused_s += delay_ms / 1e3
            return 0
        return self._ticks(delay_ms)

    def _ticks(self, ms: float) -> int:
        return delay_ticks(ms, self.config.rate_hz)

    def _make_prefix(self, tick: int) -> Prefix | None:
        """The queued actions from ``tick`` on, as a prefix, when prefix conditioning is
        on and the policy takes one."""
        if self.config.prefix == "off" or self.last_chunk is None:
            return None
        if self._prefix_ok is None:
            self._prefix_ok = bool(getattr(self.policy.spec, "prefix_conditioning", None))
        if not self._prefix_ok:
            return None
        room = self.last_chunk.actions.shape[0] - self.last_chunk.start
        rows = []
        while len(rows) < room and (tick + len(rows)) in self._queue:
            rows.append(self._queue[tick + len(rows)].action)
        if not rows:
            return None
        return Prefix(np.asarray(rows, np.float32), min(self._expected_delay(), len(rows)), self.config.prefix)

    def _expected_delay(self) -> int:
        """Ticks a new request is expected to take: the largest of the last few chunks'
        delays, and at least the configured one. Before any chunk has arrived late, the
        stepped clock knows only its configured delay (the startup chunk's compute time
        is not a delay there), and a synchronous one none; the wall clock takes the
        startup round trip."""
        c = self.config
        if c.synchronous:
            return 0
        floor = c.delay_ticks if c.delay_ms is None else self._ticks(c.delay_ms)
        if self._recent_delays:
            return max(floor, max(self._recent_delays))
        if c.clock == "wall" or c.delay_measured:
            return max(floor, self._ticks(self.stats.delay_ms[-1]) if self.stats.delay_ms else 0)
        return floor

    def _collect(self, now: int) -> None:
        p = self._pending
        if p is None:
            return
        if p.future is not None:
            if not p.future.done():
                return
            exc = p.future.exception()
            result = None if exc is not None else p.future.result()
        else:
            if now < p.due:
                return
            exc, result = p.error, p.result
        self._pending = None
        if exc is not None:
            self._failed(exc)
            return
        chunk, back = result
        self._arrived(chunk, p.obs_tick, now, p.sent, back)

    def _failed(self, exc: BaseException) -> None:
        """Count a failed request. Transport trouble (connection, timeout, an
        overloaded or restarting server, a stale frame) is retried; a refusal that
        would repeat (bad token, invalid field, ...) ends the loop at once; anything
        else is a bug and propagates unchanged."""
        if not isinstance(exc, (ServiceError, OSError, http.client.HTTPException)):
            raise exc
        self.stats.failures += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"
        if (isinstance(exc, InvalidField) and str(exc.field or "").startswith("prefix") and self._prefix_ok
                and self.config.prefix != "off"):
            # the server no longer takes a prefix (a hot reload to a bundle without it, or
            # other chunk geometry): go on with plain requests rather than stop the robot
            self._prefix_ok = False
            return
        if isinstance(exc, ServiceError) and exc.code not in TRANSIENT_CODES:
            raise PolicyUnavailable(f"the policy server refused the request ({exc.code}): {exc}") from exc
        self._consecutive_failures += 1
        if self._consecutive_failures >= self.config.max_failures:
            raise PolicyUnavailable(f"{self._consecutive_failures} chunk requests failed in a row; "
                                    f"last: {self.stats.last_error}") from exc

    def _arrived(self, chunk: Chunk, obs_tick: int, now: int, sent: float, back: float) -> None:
        self._consecutive_failures = 0
        self.stats.chunks += 1
        self.stats.round_trip_ms.append(float(chunk.timing.get("round_trip_ms", (back - sent) * 1e3)))
        # delay: observation sent -> chunk back (wall time); in ticks: until it joined the queue
        self.stats.delay_ticks.append(now - obs_tick)
        self.stats.delay_ms.append((back - sent) * 1e3)
        if self._started:
            self._recent_delays = [*self._recent_delays[-4:], now - obs_tick]
        self.last_chunk = chunk
        n = chunk.n_steps if self.config.rows is None else self.config.rows
        rows = np.asarray(chunk.actions[chunk.start:chunk.start + n], dtype=np.float64)
        self._serial += 1
        m = self.config.blend
        if m is None:
            self._queue.clear()
        for i, row in enumerate(rows):
            t = obs_tick + i
            if t < now:
                self.stats.dropped_steps += 1
                continue
            slot = self._queue.get(t)
            if slot is None:
                self._queue[t] = _Queued(row.copy(), 1.0, 1, self._serial)
            else:
                slot.blend(row, math.exp(-m * slot.predictions), self._serial)
                self.stats.blended_steps += 1

    def _wait_for_tick(self) -> None:
        dt = self.config.dt
        target = self._t0 + self.tick * dt
        now = time.monotonic()
        if now < target:
            time.sleep(target - now)
            return
        late = int((now - target) // dt)
        if late:  # the loop ran late: skip the ticks whose time has passed
            self.stats.overrun_ticks += late
            self.tick += late

    def _drain(self) -> None:
        p = self._pending
        if p is not None and p.future is not None:
            try:
                p.future.result()
            except Exception:
                pass
        self._pending = None
