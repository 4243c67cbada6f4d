"""The closed loop on the arm: policy -> executor -> safety -> streamer -> backend.

:func:`run_policy` runs until ``duration_s`` passes, ``until()`` says so, the
streamer's watchdog stops the arm, the policy becomes unavailable, or the user
presses Ctrl-C (or sends SIGTERM). Every way out stops the arm first and then
reports why (``RunResult.reason``).
"""

from __future__ import annotations

import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

from ..executor import ChunkExecutor, ExecutorConfig, ExecutorStats, ExecutorStopped
from ..policy import Policy, PolicyUnavailable
from .robot import XArmRobot


@dataclass
class RunResult:
    reason: str
    #: True when the run ended as asked (duration, ``until``), False for a stop by a
    #: watchdog, an unavailable policy, an interruption or an error
    completed: bool
    ticks: int
    seconds: float
    executor: ExecutorStats = field(default_factory=ExecutorStats)
    safety: dict = field(default_factory=dict)
    streamer: dict = field(default_factory=dict)
    #: seconds from the last fresh chunk to the arm's stop (runs that did not complete)
    stop_after_last_chunk_s: float | None = None

    def summary(self) -> dict:
        return {"reason": self.reason, "completed": self.completed, "ticks": self.ticks,
                "seconds": round(self.seconds, 3), "executor": self.executor.summary(),
                "safety": self.safety, "streamer": self.streamer,
                "stop_after_last_chunk_s": self.stop_after_last_chunk_s}


class Interrupted(Exception):
    pass


_GUARD = {"active": False, "fired": False}


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """While active (main thread only), the first Ctrl-C or SIGTERM raises
    :class:`Interrupted`; later ones are ignored, so a second Ctrl-C cannot cut
    short the stop the first one started. Nested uses share the outermost."""
    if threading.current_thread() is not threading.main_thread() or _GUARD["active"]:
        yield
        return

    def handler(signum, frame):
        if not _GUARD["fired"]:
            _GUARD["fired"] = True
            raise Interrupted(signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    _GUARD.update(active=True, fired=False)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _GUARD.update(active=False, fired=False)


def run_policy(policy: Policy, robot: XArmRobot, config: ExecutorConfig, *, duration_s: float | None = None,
               until: Callable[[], bool] | None = None,
               on_tick: Callable[[ChunkExecutor], None] | None = None,
               noise_fn: Callable[[int], np.ndarray] | None = None) -> RunResult:
    streamer = robot.streamer
    t0 = time.monotonic()
    reason, completed = "", False
    last_chunk_t: float | None = None
    ex = ChunkExecutor(policy, config, noise_fn=noise_fn)
    with stop_on_signals():  # also over the stop in `finally`
        try:
            ex.reset()
            robot.start()
            seen = 0
            while True:
                if streamer.stopped:
                    reason = streamer.stopped
                    break
                if duration_s is not None and time.monotonic() - t0 >= duration_s:
                    reason, completed = f"ran for {duration_s:g} s", True
                    break
                if until is not None and until():
                    reason, completed = "done", True
                    break
                ex.step(robot)
                if ex.stats.chunks != seen:
                    seen = ex.stats.chunks
                    last_chunk_t = streamer.clock()
                    streamer.chunk_arrived()
                if on_tick is not None:
                    on_tick(ex)
        except Interrupted as exc:
            reason = f"interrupted ({exc})"
        except PolicyUnavailable as exc:
            reason = f"policy unavailable: {exc}"
        except ExecutorStopped as exc:
            reason = f"executor stopped: {exc}"
        except Exception as exc:  # a refused action, an arm or camera error: reported, not a traceback
            reason = f"error: {type(exc).__name__}: {exc}"
        finally:
            # Whatever ended the loop, the arm stops before anything else.
            streamer.stop(reason or "the control loop ended")
            ex.close()
    after = None
    if streamer.stopped_at is not None and last_chunk_t is not None and not completed:
        after = streamer.stopped_at - last_chunk_t
    return RunResult(reason=reason, completed=completed,
                     ticks=ex.stats.ticks, seconds=time.monotonic() - t0, executor=ex.stats,
                     safety={**robot.safety.stats.summary(), **robot.monitor.summary()},
                     streamer=streamer.stats.summary(),
                     stop_after_last_chunk_s=after)
