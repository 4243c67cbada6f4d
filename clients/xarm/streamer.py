"""The servo streamer: one thread that turns 10 Hz targets into servo-rate commands.

The control loop calls :meth:`ServoStreamer.set_target` once per control tick with
a target the safety layer has already bounded. The streamer thread, at the
backend's servo rate:

1. interpolates from the previous target to the newest one over one control
   period (linear in position, along the shortest arc in rotation), so the arm
   gets a dense, smooth path instead of one jump per tick (in servo mode only the
   latest command counts and the controller goes there as fast as it can);
2. runs the rate limiter (Ruckig: speed, acceleration, jerk; angular speed and
   acceleration), whose speed limit ramps up from ``START_RAMP_FLOOR`` of itself
   over the first ``start_ramp_s`` of motion, so the first move is slow;
3. sends the command, or in a dry run records and prints it instead.

A watchdog thread of its own enforces two deadlines, armed by the first target: no
target from the control loop for ``target_deadline_s`` (the loop hung or died) and
no fresh chunk for ``chunk_deadline_s`` (the policy server is gone or stalled).
Either stops the arm (:meth:`ArmBackend.stop`) and ends the threads; ``stopped``
says why. It is not the servo thread, so it fires on time even while a servo call
blocks (the SDK holds its one command lock until the controller answers); the real
backend sends the stop over a connection of its own (``clients.xarm.sdk``).

Gripper commands are binarised with hysteresis (closed above +``GRIPPER_HYSTERESIS``,
open below -``GRIPPER_HYSTERESIS``, unchanged between), sent on change only and at
most once per ``GRIPPER_MIN_INTERVAL_S``, from a thread of their own that always
sends the latest: on the arm a gripper command is a slow round trip over the
tool's serial bus, and the servo stream must not wait for it (the real backend also
sends it over a connection other than the servo stream's, ``clients.xarm.sdk``).

Stopping: :meth:`ServoStreamer.stop` first tells the servo and gripper threads to
send nothing more (each checks right before every command), then stops the arm,
then logs; a command already under way when ``stop`` is called is the last one.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .. import rotation
from .backend import ArmBackend
from .safety import RateLimiter, SafetyLimits, Target

#: the policy's gripper command closes above +this and opens below -this (-1..1)
GRIPPER_HYSTERESIS = 0.3
#: at most one gripper command per this many seconds (the latest wins)
GRIPPER_MIN_INTERVAL_S = 0.25
#: the speed limit at the start of motion, as a share of max_speed
START_RAMP_FLOOR = 0.2
#: how often the watchdog thread checks the deadlines
WATCHDOG_PERIOD_S = 0.005


@dataclass
class StreamerStats:
    servo_ticks: int = 0
    #: servo ticks whose time had passed before the thread got to them
    late_ticks: int = 0
    gripper_commands: int = 0
    limited: Counter = field(default_factory=Counter)
    commands: list = field(default_factory=list)  # dry run: every command it would send

    def summary(self) -> dict:
        return {"servo_ticks": self.servo_ticks, "late_ticks": self.late_ticks,
                "gripper_commands": self.gripper_commands, "rate_limited": dict(self.limited)}


class ServoStreamer:
    def __init__(self, backend: ArmBackend, limits: SafetyLimits, control_rate_hz: float, *,
                 dry_run: bool = False, log: Callable[[str], None] | None = None,
                 warn: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic,
                 start_ramp_s: float = 1.0):
        """``log`` takes the dry run's per-command lines; ``warn`` (default ``log``) what
        must be seen even when those are silenced: why the arm stopped, controller warnings."""
        if not start_ramp_s >= 0:
            raise ValueError(f"start_ramp_s must be zero or positive, got {start_ramp_s}")
        self.start_ramp_s = float(start_ramp_s)
        self._first_sent: float | None = None
        self.backend = backend
        self.limits = limits
        self.control_dt = 1.0 / float(control_rate_hz)
        self.servo_dt = 1.0 / float(backend.servo_rate_hz)
        self.dry_run = dry_run
        self.log = log or (lambda msg: None)
        self.warn = warn or self.log
        self.clock = clock
        self.stats = StreamerStats()
        self.limiter = RateLimiter(limits, self.servo_dt)
        self._lock = threading.Lock()
        self._prev: Target | None = None
        self._new: Target | None = None
        self._new_t = 0.0
        self._last_target_t: float | None = None
        self._last_chunk_t: float | None = None
        self._gripper_sent: float | None = None
        self._sent_pos: np.ndarray | None = None
        self._gripper_want: float | None = None
        self._gripper_event = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._gripper_thread: threading.Thread | None = None
        self._watchdog_thread: threading.Thread | None = None
        self._gripper_state: float | None = None  # the binarised command last decided (gripper_min or _max)
        #: why the streamer stopped the arm (None while it runs)
        self.stopped: str | None = None
        self.stopped_at: float | None = None

    # -- the control loop's side -----------------------------------------------------------
    def start(self, pose: Target) -> None:
        """Begin at the arm's measured ``pose``; nothing is sent until the first target."""
        self.limiter.reset(pose.pos, pose.rot)
        self._gripper_sent = self._gripper_state = None
        self._thread = threading.Thread(target=self._run, name="xarm-servo", daemon=True)
        self._gripper_thread = threading.Thread(target=self._run_gripper, name="xarm-gripper", daemon=True)
        self._watchdog_thread = threading.Thread(target=self._run_watchdog, name="xarm-watchdog", daemon=True)
        for t in (self._thread, self._gripper_thread, self._watchdog_thread):
            t.start()

    def set_target(self, target: Target) -> None:
        now = self.clock()
        with self._lock:
            if self._new is None:
                self._prev = Target(self.limiter.pos.copy(), self.limiter.rot.copy(), target.gripper)
            else:
                self._prev = self._current_desired(now)
            self._new, self._new_t = target.copy(), now
            self._last_target_t = now
            if self._last_chunk_t is None:
                self._last_chunk_t = now

    def commanded(self) -> np.ndarray | None:
        """The position last commanded (None before the first command, and in a dry run,
        where the arm is not meant to follow), to compare with what the arm reports."""
        if self.dry_run:
            return None
        with self._lock:
            return None if self._sent_pos is None else self._sent_pos.copy()

    def chunk_arrived(self) -> None:
        """A fresh chunk came from the policy: re-arm the chunk deadline."""
        with self._lock:
            self._last_chunk_t = self.clock()

    def stop(self, reason: str) -> None:
        """Stop the arm (once) and end the threads; the first reason is kept."""
        self._stop.set()  # first: no further command leaves the servo or gripper thread
        self._gripper_event.set()
        with self._lock:
            first = self.stopped is None
            if first:
                self.stopped, self.stopped_at = reason, self.clock()
        if first:
            if not self.dry_run:
                self.backend.stop()
            try:
                self.warn(f"stopping the arm: {reason}")
            except Exception:
                pass
        for t in (self._thread, self._gripper_thread, self._watchdog_thread):
            if t is not None and t is not threading.current_thread():
                t.join(timeout=2.0)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- the servo thread ------------------------------------------------------------------
    def _current_desired(self, now: float) -> Target:
        f = min(1.0, max(0.0, (now - self._new_t) / self.control_dt))
        pos = self._prev.pos + f * (self._new.pos - self._prev.pos)
        rot = rotation.interpolate_rotation(self._prev.rot, self._new.rot, f)
        return Target(pos, rot, self._new.gripper)

    def _deadline_passed(self, now: float) -> str | None:
        lim = self.limits
        if self._last_target_t is not None and now - self._last_target_t > lim.target_deadline_s:
            return (f"watchdog: no target from the control loop for {now - self._last_target_t:.2f} s "
                    f"(target_deadline_s {lim.target_deadline_s})")
        if self._last_chunk_t is not None and now - self._last_chunk_t > lim.chunk_deadline_s:
            return (f"watchdog: no fresh chunk from the policy for {now - self._last_chunk_t:.2f} s "
                    f"(chunk_deadline_s {lim.chunk_deadline_s})")
        return None

    def _run_watchdog(self) -> None:
        while not self._stop.wait(min(WATCHDOG_PERIOD_S, self.servo_dt)):
            with self._lock:
                late = self._deadline_passed(self.clock())
            if late:
                self.stop(late)
                return

    def _run(self) -> None:
        next_t = self.clock()
        last_sent: float | None = None
        try:
            while not self._stop.is_set():
                now = self.clock()
                with self._lock:
                    desired = None if self._new is None else self._current_desired(now)
                if desired is not None:
                    # the limiter moves by the time since the last command, at most one
                    # servo period: a late tick never sends a longer step
                    self._send(desired, None if last_sent is None else now - last_sent)
                    last_sent = now
                next_t += self.servo_dt
                wait = next_t - self.clock()
                if wait > 0:
                    self._stop.wait(wait)
                else:  # behind: start the schedule afresh rather than send commands back to back
                    self.stats.late_ticks += 1 + int(-wait // self.servo_dt)
                    next_t = self.clock()
        except Exception as exc:  # a failed command must stop the arm, not just end the thread
            self.stop(f"servo command failed: {type(exc).__name__}: {exc}")

    def _ramp(self, now: float) -> float:
        """The share of max_speed allowed now: START_RAMP_FLOOR at the first command,
        rising linearly to 1 over start_ramp_s."""
        if self._first_sent is None:
            self._first_sent = now
        if self.start_ramp_s == 0:
            return 1.0
        return min(1.0, START_RAMP_FLOOR + (1.0 - START_RAMP_FLOOR) * (now - self._first_sent) / self.start_ramp_s)

    def _gripper_decision(self, command: float) -> float:
        """The binarised command, with hysteresis: ``gripper_max`` (as closed as the
        limits allow) or ``gripper_min`` (as open), switching only past the middle of
        that range by GRIPPER_HYSTERESIS of its half width."""
        lo, hi = self.limits.gripper_min, self.limits.gripper_max
        mid, band = (lo + hi) / 2.0, GRIPPER_HYSTERESIS * (hi - lo) / 2.0
        if command >= mid + band or (self._gripper_state is None and command > mid):
            self._gripper_state = hi
        elif command <= mid - band or self._gripper_state is None:
            self._gripper_state = lo
        return self._gripper_state

    def _send(self, desired: Target, elapsed: float | None) -> None:
        self.limiter.speed_scale = self._ramp(self.clock())
        pos, rot = self.limiter.step(desired.pos, desired.rot, elapsed)
        self.stats.limited = self.limiter.limited
        grip = self._gripper_decision(desired.gripper)
        if self._stop.is_set():
            return
        self.stats.servo_ticks += 1
        if self.dry_run:
            self.stats.commands.append(("servo", pos.copy(), rot.copy()))
            per_tick = max(1, round(self.control_dt / self.servo_dt))
            if (self.stats.servo_ticks - 1) % per_tick == 0:
                rpy = rotation.matrix_to_rpy(rot)
                self.log(f"dry run: servo #{self.stats.servo_ticks} pos {np.round(pos, 4).tolist()} m "
                         f"rpy {np.round(rpy, 3).tolist()} rad")
        else:
            self.backend.servo(pos, rot)
        with self._lock:
            self._sent_pos = pos
        if grip != self._gripper_sent:
            self._gripper_sent = grip
            with self._lock:
                self._gripper_want = grip
            self._gripper_event.set()

    def _run_gripper(self) -> None:
        last: float | None = None
        try:
            while True:
                self._gripper_event.wait()
                if self._stop.is_set():
                    return
                if last is not None:  # rate limit: the latest command waits out the interval
                    wait = last + GRIPPER_MIN_INTERVAL_S - self.clock()
                    if wait > 0 and self._stop.wait(wait):
                        return
                with self._lock:
                    grip, self._gripper_want = self._gripper_want, None
                    self._gripper_event.clear()
                if grip is None:
                    continue
                self.stats.gripper_commands += 1
                last = self.clock()
                if self.dry_run:
                    self.stats.commands.append(("gripper", grip))
                    self.log(f"dry run: gripper {grip:+.3f}")
                else:
                    self.backend.gripper(grip)
        except Exception as exc:
            self.stop(f"gripper command failed: {type(exc).__name__}: {exc}")
