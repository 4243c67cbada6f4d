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
  (``"stop"``: :class:`ExecutorStopped`); both are counted;
- **clocks**: ``clock="wall"`` paces ticks on the monotonic clock (a real robot;
  ticks missed because the loop ran late are skipped and counted as
  ``overrun_ticks``); ``clock="stepped"`` is simulation, where a tick is one
  ``step`` call: the request is computed at once and its chunk delivered
  ``delay_ticks`` ticks later (0: the simulation waits for inference).

A request that fails is counted and retried at the next tick while the queue runs
dry; after ``max_failures`` failures in a row the executor raises
:class:`clients.policy.PolicyUnavailable`.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Callable, Literal, Protocol

import numpy as np

from .policy import Chunk, Observation, Policy, PolicyUnavailable
from .stats import percentiles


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
    #: consecutive failed requests before PolicyUnavailable
    max_failures: int = 3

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
        if self.max_failures < 1:
            raise ValueError("max_failures must be at least 1")
        if self.blend is not None and not math.isfinite(self.blend):
            raise ValueError("blend must be a finite number or None")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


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
    round_trip_ms: list[float] = field(default_factory=list)
    delay_ticks: list[int] = field(default_factory=list)
    delay_ms: list[float] = field(default_factory=list)
    last_error: str | None = None

    def summary(self, rate_hz: float | None = None) -> dict:
        out = {k: v for k, v in asdict(self).items() if not isinstance(v, list)}
        out["round_trip_ms"] = percentiles(self.round_trip_ms)
        out["delay_ms"] = percentiles(self.delay_ms)
        out["delay_ticks_mean"] = float(np.mean(self.delay_ticks)) if self.delay_ticks else None
        if rate_hz:
            minutes = self.ticks / rate_hz / 60.0
            out["underruns_per_min"] = self.underruns / minutes if minutes else None
        return out

    def merge(self, other: "ExecutorStats") -> None:
        for k, v in asdict(other).items():
            if isinstance(v, list):
                getattr(self, k).extend(v)
            elif isinstance(v, int):
                setattr(self, k, getattr(self, k) + v)
        self.last_error = other.last_error or self.last_error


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
    request made at that tick (reproducible comparisons)."""

    def __init__(self, policy: Policy, config: ExecutorConfig | None = None,
                 noise_fn: Callable[[int], np.ndarray] | None = None):
        self.policy = policy
        self.config = config or ExecutorConfig()
        self.noise_fn = noise_fn
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="chunk-request") if self.config.clock == "wall" else None
        self.stats = ExecutorStats()
        self.last_chunk: Chunk | None = None
        self._queue: dict[int, list] = {}  # tick -> [weighted sum, weight sum, predictions]
        self._pending: _Pending | None = None
        self._started = False
        self._consecutive_failures = 0
        self._last_action: np.ndarray | None = None
        self._t0 = 0.0
        self.tick = 0

    # -- episode --------------------------------------------------------------------------
    def reset(self) -> None:
        """New episode: the policy's history, the queue, the tick count and the stats."""
        self._drain()
        self.policy.reset()
        self._queue.clear()
        self._pending = None
        self._started = False
        self._consecutive_failures = 0
        self._last_action = None
        self.last_chunk = None
        self.stats = ExecutorStats()
        self.tick = 0

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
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

    # -- the loop -------------------------------------------------------------------------
    def step(self, robot: Robot) -> np.ndarray:
        """One control tick: wait for its time (wall clock), observe, act, apply."""
        if self.config.clock == "wall" and self._started:
            self._wait_for_tick()
        obs = robot.observe()
        action = self.act_tick(obs)
        robot.apply(action)
        return action

    def act_tick(self, obs: Observation) -> np.ndarray:
        """The action for the current tick given its observation; advances the tick."""
        j = self.tick
        if not self._started:
            self._startup(obs)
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
            if self.config.underrun == "stop" or self._last_action is None:
                raise ExecutorStopped(f"no action queued for tick {j} (underrun)")
            return self._last_action.copy()
        action = (slot[0] / slot[1]).astype(np.float32)
        self._last_action = action
        return action.copy()

    # -- internals ------------------------------------------------------------------------
    def _startup(self, obs: Observation) -> None:
        """The first chunk of an episode is waited for: the robot has not moved yet."""
        while True:
            t0 = time.perf_counter()
            try:
                chunk, back = self._call(obs, self.tick)
            except PolicyUnavailable:
                raise
            except Exception as exc:
                self._failed(exc)
                continue
            self._arrived(chunk, self.tick, self.tick, t0, back)
            break
        self._started = True
        self._t0 = time.monotonic() - self.tick * self.config.dt

    def _call(self, obs: Observation, tick: int) -> tuple[Chunk, float]:
        """The policy's chunk and the perf_counter time it came back."""
        self.stats.requests += 1
        noise = self.noise_fn(tick) if self.noise_fn is not None else None
        chunk = self.policy.act(obs, noise=noise) if noise is not None else self.policy.act(obs)
        return chunk, time.perf_counter()

    def _submit(self, obs: Observation, tick: int) -> None:
        sent = time.perf_counter()
        if self._pool is not None:
            self._pending = _Pending(tick, sent, future=self._pool.submit(self._call, obs, tick))
            return
        pending = _Pending(tick, sent, due=tick + self.config.delay_ticks)
        try:
            pending.result = self._call(obs, tick)
        except Exception as exc:
            pending.error = exc
        self._pending = pending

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
        self.stats.failures += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"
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
        self.last_chunk = chunk
        rows = np.asarray(chunk.executable, dtype=np.float64)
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
                self._queue[t] = [row.copy(), 1.0, 1]
            else:
                w = math.exp(-m * slot[2])
                slot[0] = slot[0] + w * row
                slot[1] += w
                slot[2] += 1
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
