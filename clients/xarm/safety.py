"""The safety layer between a policy and the arm, on by default.

Two stages, both acting on commanded targets (never on what the policy would like):

- :class:`SafetyLayer`, once per control tick (10 Hz): refuses a non-finite action,
  bounds the step from the previous safe target (``max_step_m``,
  ``max_rot_step_rad``), keeps the tool axis inside a cone around a set direction
  (``max_tilt_rad``: the fingers cannot be turned up toward the operator or the
  arm's own links), clips the target into the workspace box and the gripper command
  into its range. Each clip is counted by reason (``SafetyStats``).
- :class:`RateLimiter`, once per servo tick (100 Hz on the arm): the interpolated
  target is tracked by Ruckig, an online trajectory generator, within ``max_speed``
  (m/s), ``max_accel`` (m/s^2) and ``max_jerk`` (m/s^3), and rotated no faster than
  ``max_ang_speed`` (rad/s) with the angular speed changing by at most
  ``max_ang_accel`` (rad/s^2). The box stays with this layer: toward each face the
  velocity is capped so the arm can still brake before it, and the command is
  clipped into the box as a last line. In servo mode the controller ignores speed
  and acceleration arguments and moves to each target as fast as it can, so these
  limits are the only ones that apply; their defaults sit well below the
  controller's own fault limits (C24/C60, "speed exceeds limit"), so a policy that
  asks too much is slowed, not faulted.

The deadlines that stop the arm (no fresh chunk, no fresh target) live in the
servo streamer (``clients.xarm.streamer``), which runs the rate limiter; the
checks on what the arm reports (tracking error, joint-limit margins) in
:class:`MotionMonitor`.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from .. import rotation

#: the limits that are 3-vectors (the rest are positive numbers, or the gripper range)
_VECTORS = ("workspace_min", "workspace_max", "tool_axis", "cone_axis")


class SafetyError(RuntimeError):
    """A target the layer will not turn into motion (non-finite numbers)."""


@dataclass(frozen=True)
class SafetyLimits:
    """Every limit of the safety layer, in metres, radians, seconds and the policy's
    gripper units (-1 open .. 1 closed), poses in the arm's base frame. The default box
    is the simulated twin's table (robosuite mounts the arm 0.112 m above the table top,
    so the floor, the grip site 17 mm over the table, lies below the base plane), inside
    the arm's reach; ``focuspool-xarm --backend real`` starts from a box for an arm
    standing on its table instead (docs/xarm.md)."""

    workspace_min: tuple[float, float, float] = (0.25, -0.30, -0.095)
    workspace_max: tuple[float, float, float] = (0.68, 0.30, 0.35)
    #: largest translation between two consecutive control ticks (0.3 m/s at 10 Hz)
    max_step_m: float = 0.03
    #: largest rotation between two consecutive control ticks
    max_rot_step_rad: float = 0.15
    #: Cartesian speed and acceleration at the servo rate
    max_speed: float = 0.25
    max_accel: float = 1.0
    max_jerk: float = 20.0
    max_ang_speed: float = 1.0
    max_ang_accel: float = 6.0
    #: the tool axis (in the tool frame) that must stay within ``max_tilt_rad`` of
    #: ``cone_axis`` (in the base frame): by default the approach axis, pointing down
    tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    cone_axis: tuple[float, float, float] = (0.0, 0.0, -1.0)
    max_tilt_rad: float = 0.7
    #: stop when the measured tool position stays this far from the command ...
    max_tracking_error_m: float = 0.05
    #: ... for this long (the arm is blocked, or the controller is not following)
    tracking_error_s: float = 0.5
    #: stop when a measured joint comes this close to its limit
    joint_margin_rad: float = 0.1
    gripper_min: float = -1.0
    gripper_max: float = 1.0
    #: stop the arm when no fresh chunk has arrived for this long
    chunk_deadline_s: float = 1.0
    #: stop the arm when the control loop has sent no target for this long
    target_deadline_s: float = 0.3

    def __post_init__(self) -> None:
        for name in _VECTORS:
            v = getattr(self, name)
            if len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(float(x)) for x in v):
                raise ValueError(f"{name} must be three finite numbers, got {v!r}")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        for name in ("tool_axis", "cone_axis"):
            if np.linalg.norm(getattr(self, name)) < 1e-6:
                raise ValueError(f"{name} must be a direction (a non-zero vector), got {getattr(self, name)!r}")
        if self.max_tilt_rad > math.pi:
            raise ValueError(f"max_tilt_rad must be at most pi (no limit), got {self.max_tilt_rad}")
        if any(lo >= hi for lo, hi in zip(self.workspace_min, self.workspace_max)):
            raise ValueError(f"workspace_min {self.workspace_min} must be below workspace_max {self.workspace_max} "
                             "on every axis")
        for f in fields(self):
            if f.name in _VECTORS or f.name.startswith("gripper"):
                continue
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{f.name} must be a positive number, got {v!r}")
        if not (-1.0 <= self.gripper_min < self.gripper_max <= 1.0):
            raise ValueError(f"gripper_min/gripper_max must satisfy -1 <= min < max <= 1, "
                             f"got {self.gripper_min}, {self.gripper_max}")

    @classmethod
    def from_dict(cls, data: dict) -> "SafetyLimits":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown safety setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class Target:
    """A Cartesian target: position (m), rotation matrix and gripper command."""

    pos: np.ndarray
    rot: np.ndarray
    gripper: float

    @classmethod
    def from_action10(cls, action) -> "Target":
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (10,):
            raise SafetyError(f"expected a 10-d action pos|rot6d|gripper, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise SafetyError(f"non-finite action {a.tolist()}")
        rot = rotation.rot6d_to_matrix(a[3:9])
        if not np.all(np.isfinite(rot)) or abs(np.linalg.det(rot) - 1.0) > 1e-3:
            raise SafetyError(f"the action's rot6d {a[3:9].tolist()} is not a rotation")
        return cls(a[:3].copy(), rot, float(a[9]))

    def copy(self) -> "Target":
        return Target(self.pos.copy(), self.rot.copy(), float(self.gripper))

    def action10(self) -> np.ndarray:
        return np.concatenate([self.pos, rotation.matrix_to_rot6d(self.rot), [self.gripper]])


@dataclass
class SafetyStats:
    ticks: int = 0
    clipped: Counter = field(default_factory=Counter)

    def summary(self) -> dict:
        return {"ticks": self.ticks, "clipped": dict(self.clipped)}


class SafetyLayer:
    """Per control tick: ``safe = layer.filter(action10)``. ``reset(pose)`` starts
    from the arm's measured pose, so the first step is bounded too."""

    def __init__(self, limits: SafetyLimits | None = None):
        self.limits = limits or SafetyLimits()
        self.stats = SafetyStats()
        self.last: Target | None = None
        self._lo = np.array(self.limits.workspace_min)
        self._hi = np.array(self.limits.workspace_max)
        self._tool_axis = unit(self.limits.tool_axis)
        self._cone_axis = unit(self.limits.cone_axis)

    def tilt(self, rot: np.ndarray) -> float:
        """Angle (rad) between the tool axis of ``rot`` and the cone's axis."""
        return float(np.arccos(np.clip(np.dot(rot @ self._tool_axis, self._cone_axis), -1.0, 1.0)))

    def _into_cone(self, rot: np.ndarray) -> np.ndarray:
        """``rot`` turned, by the smallest rotation, until its tool axis is on the cone's
        surface (the turn about the tool axis, a yaw for a tool pointing down, is kept)."""
        axis = rot @ self._tool_axis
        excess = self.tilt(rot) - self.limits.max_tilt_rad
        turn = np.cross(axis, self._cone_axis)
        n = float(np.linalg.norm(turn))
        if n < 1e-9:  # pointing straight away from the cone: any perpendicular turns it back
            turn, n = np.cross(axis, np.eye(3)[int(np.argmin(np.abs(axis)))]), 1.0
            turn /= np.linalg.norm(turn)
        return rotation.axis_angle_to_matrix(turn / n * excess) @ rot

    def reset(self, pose: Target) -> None:
        """Start from the arm's measured pose, which must be inside the workspace box:
        a target clipped into the box from outside would jump to its face."""
        outside = (pose.pos < self._lo) | (pose.pos > self._hi)
        if np.any(outside):
            axes = ", ".join(f"{'xyz'[i]} = {pose.pos[i]:.3f} m not in [{self._lo[i]:.3f}, {self._hi[i]:.3f}]"
                             for i in np.flatnonzero(outside))
            raise SafetyError(f"the arm starts outside the workspace box ({axes}); move it inside (by hand or "
                              "with the controller's own tools) or set workspace_min/workspace_max for this cell")
        tilt = self.tilt(pose.rot)
        if tilt > self.limits.max_tilt_rad + 1e-6:
            raise SafetyError(f"the arm starts with its tool axis {math.degrees(tilt):.1f} deg from cone_axis "
                              f"{list(self.limits.cone_axis)}, outside max_tilt_rad {self.limits.max_tilt_rad:g} "
                              f"({math.degrees(self.limits.max_tilt_rad):.1f} deg); turn it into the cone first or "
                              "set tool_axis/cone_axis/max_tilt_rad for this tool")
        self.last = pose.copy()

    def filter(self, action) -> tuple[Target, list[str]]:
        """The safe target for ``action`` (10-d) and the reasons it was changed
        (``step``, ``rotation_step``, ``orientation``, ``workspace``, ``gripper``)."""
        lim = self.limits
        want = Target.from_action10(action)
        reasons: list[str] = []
        pos = want.pos
        if self.last is not None:
            step = pos - self.last.pos
            n = float(np.linalg.norm(step))
            if n > lim.max_step_m:
                pos = self.last.pos + step * (lim.max_step_m / n)
                reasons.append("step")
            angle = float(rotation.rotation_angle(self.last.rot, want.rot))
            if angle > lim.max_rot_step_rad:
                want.rot = rotation.interpolate_rotation(self.last.rot, want.rot, lim.max_rot_step_rad / angle)
                reasons.append("rotation_step")
        if self.tilt(want.rot) > lim.max_tilt_rad:
            want.rot = self._into_cone(want.rot)
            reasons.append("orientation")
        boxed = np.clip(pos, self._lo, self._hi)
        if not np.array_equal(boxed, pos):
            reasons.append("workspace")
        gripper = float(np.clip(want.gripper, lim.gripper_min, lim.gripper_max))
        if gripper != want.gripper:
            reasons.append("gripper")
        safe = Target(boxed, want.rot, gripper)
        self.last = safe.copy()
        self.stats.ticks += 1
        self.stats.clipped.update(reasons)
        return safe, reasons


class RateLimiter:
    """Per servo tick: moves the commanded pose toward the desired one within the
    limits of the module docstring. Translation: Ruckig, with per-axis limits set
    along the direction to the target each tick, so that the path is straight and the
    Cartesian speed, acceleration and jerk are the limits' (not up to sqrt(3) times
    them on a diagonal); the velocity toward each face of the box is then capped so
    the arm can still brake before it (a target that slides along a wall cannot carry
    the command through it), and the command itself is clipped into the box as a
    last line. Rotation: a rotation vector toward the target, no faster than what can
    still stop on it, with its rate of change bounded (Ruckig's degrees of freedom are
    independent coordinates; an orientation is not one)."""

    def __init__(self, limits: SafetyLimits, dt: float):
        try:
            from ruckig import InputParameter, OutputParameter, Result, Ruckig
        except ImportError as exc:  # pragma: no cover - an install without the extra
            raise ImportError("the servo stream needs ruckig: pip install 'focuspool-client[xarm]' "
                              "(or the [sim] extra for the simulated twin)") from exc
        self.limits = limits
        self.dt = float(dt)
        self.pos: np.ndarray | None = None
        self.rot: np.ndarray | None = None
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)
        self.ang_vel = np.zeros(3)
        self.limited = Counter()
        #: share of max_speed allowed now (the streamer ramps it up at the start of motion)
        self.speed_scale = 1.0
        self._lo = np.array(limits.workspace_min)
        self._hi = np.array(limits.workspace_max)
        self._ok_results = (Result.Working, Result.Finished)  # looked up once, not per servo tick
        self._error_result = Result.Error
        self._otg = Ruckig(3, self.dt)
        self._in, self._out = InputParameter(3), OutputParameter(3)

    def reset(self, pos: np.ndarray, rot: np.ndarray) -> None:
        pos = np.asarray(pos, dtype=np.float64)
        if np.any(pos < self._lo) or np.any(pos > self._hi):  # clipping would make the first command jump
            raise SafetyError(f"the servo stream would start outside the workspace box, at {pos.round(4).tolist()}")
        self.pos, self.rot = pos.copy(), np.asarray(rot, dtype=np.float64).copy()
        self.vel, self.acc, self.ang_vel = np.zeros(3), np.zeros(3), np.zeros(3)

    @staticmethod
    def stopping_speed(dist, accel: float, dt: float):
        """The largest speed from which ``accel`` still stops within ``dist`` (one tick
        at that speed, then braking: v dt + v^2 / 2a <= dist)."""
        return accel * (np.sqrt(dt * dt + 2.0 * np.maximum(dist, 0.0) / accel) - dt)

    def step(self, pos: np.ndarray, rot: np.ndarray, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The next command toward (pos, rot). ``dt``: the time since the previous
        command; a late tick still moves by one servo period (never a longer step)."""
        if self.pos is None:
            self.reset(pos, rot)
            return self.pos.copy(), self.rot.copy()
        self._translate(np.asarray(pos, dtype=np.float64))
        self._rotate(np.asarray(rot, dtype=np.float64))
        return self.pos.copy(), self.rot.copy()

    def _translate(self, target: np.ndarray) -> None:
        lim, dt = self.limits, self.dt
        gap = target - self.pos
        dist = float(np.linalg.norm(gap))
        # per-axis limits along the straight line to the target; a small floor keeps
        # every axis able to brake a velocity left over from an earlier direction
        share = np.abs(gap) / dist if dist > 1e-9 else np.full(3, 1.0 / np.sqrt(3.0))
        share = np.maximum(share, 0.05)
        inp = self._in
        inp.current_position, inp.current_velocity = self.pos.tolist(), self.vel.tolist()
        inp.current_acceleration = self.acc.tolist()
        inp.target_position, inp.target_velocity, inp.target_acceleration = target.tolist(), [0.0] * 3, [0.0] * 3
        max_speed = lim.max_speed * min(1.0, max(1e-3, self.speed_scale))
        # A velocity left at its axis limit by the last tick can sit a rounding error above
        # this tick's limit when the direction turns slightly, and Ruckig then fails to plan
        # ("error in step 2"). A relative slack of 1e-9 keeps it planning; the Cartesian speed
        # cap below still holds the command to max_speed.
        inp.max_velocity = (max_speed * share * (1.0 + 1e-9)).tolist()
        inp.max_acceleration = (lim.max_accel * share).tolist()
        inp.max_jerk = (lim.max_jerk * share).tolist()
        try:
            result = self._otg.update(inp, self._out)
        except (ValueError, RuntimeError):
            # the binding raises ValueError for result codes its enum lacks (e.g. -101, too long)
            # and RuntimeError when a planning step fails: brake, as for an error result
            result = self._error_result
        planned = result in self._ok_results
        if planned:
            vel, acc = np.array(self._out.new_velocity), np.array(self._out.new_acceleration)
        else:  # an input Ruckig cannot plan from (it says why in `result`): brake instead of guessing
            self.limited["trajectory_error"] += 1
            vel = self.vel * max(0.0, 1.0 - lim.max_accel * dt / max(float(np.linalg.norm(self.vel)), 1e-9))
            acc = (vel - self.vel) / dt
        speed = float(np.linalg.norm(vel))
        if speed >= max_speed * (1 - 1e-6):
            self.limited["speed"] += 1
            if speed > max_speed:  # Ruckig braking from an earlier direction: still never faster
                vel *= max_speed / speed
        if float(np.linalg.norm(acc)) >= lim.max_accel * (1 - 1e-6):
            self.limited["accel"] += 1
        # toward each face of the box, no faster than what can still stop before it
        up = self.stopping_speed(self._hi - self.pos, lim.max_accel, dt)
        down = self.stopping_speed(self.pos - self._lo, lim.max_accel, dt)
        bounded = np.clip(vel, -down, up)
        if not np.array_equal(bounded, vel):
            self.limited["workspace_brake"] += 1
        new = np.clip(self.pos + bounded * dt, self._lo, self._hi)
        moved = (new - self.pos) / dt
        # what really happened is the next plan's start: Ruckig's own state unless a cap changed
        # it (or there was no plan, and its output is a tick old)
        self.acc = acc if planned and np.allclose(moved, np.array(self._out.new_velocity)) else (moved - self.vel) / dt
        self.vel, self.pos = moved, new

    def _rotate(self, target: np.ndarray) -> None:
        lim, dt = self.limits, self.dt
        error = rotation.matrix_to_axis_angle(target @ self.rot.T)  # in the base frame
        angle = float(np.linalg.norm(error))
        # no faster than what can still stop on the target, which is below angle / dt for any
        # angle (up to rounding): the target is braked onto, never reached in one jump
        cap = min(lim.max_ang_speed, float(self.stopping_speed(angle, lim.max_ang_accel, dt)))
        want = error * (cap / angle) if angle > 0.0 else np.zeros(3)
        if cap == lim.max_ang_speed:
            self.limited["angular_speed"] += 1
        change = want - self.ang_vel
        n = float(np.linalg.norm(change))
        if n > lim.max_ang_accel * dt:
            change *= lim.max_ang_accel * dt / n
            self.limited["angular_accel"] += 1
        self.ang_vel = self.ang_vel + change
        self.rot = rotation.axis_angle_to_matrix(self.ang_vel * dt) @ self.rot


class MotionMonitor:
    """Per control tick, on what the arm reports: stops (``SafetyError``) when the
    measured tool position has stayed over ``max_tracking_error_m`` from the command
    for ``tracking_error_s`` (the arm is blocked, or the controller is not following
    the stream), or when a joint is within ``joint_margin_rad`` of its limit. The
    largest tracking error and the smallest joint margin seen are kept for the run
    summary."""

    def __init__(self, limits: SafetyLimits, joint_limits: tuple[np.ndarray, np.ndarray] | None):
        self.limits = limits
        self.joint_limits = None if joint_limits is None else tuple(np.asarray(j, dtype=np.float64)
                                                                    for j in joint_limits)
        self._over_since: float | None = None
        self.max_tracking_error_m = 0.0
        self.min_joint_margin_rad: float | None = None

    def check(self, measured_pos: np.ndarray, commanded_pos: np.ndarray | None, joint_pos: np.ndarray,
              now: float) -> None:
        lim = self.limits
        if commanded_pos is not None:
            error = float(np.linalg.norm(np.asarray(measured_pos) - np.asarray(commanded_pos)))
            self.max_tracking_error_m = max(self.max_tracking_error_m, error)
            if error <= lim.max_tracking_error_m:
                self._over_since = None
            elif self._over_since is None:
                self._over_since = now
            elif now - self._over_since >= lim.tracking_error_s:
                raise SafetyError(f"tracking error: the tool is {error * 1000:.0f} mm from the command and has been "
                                  f"over max_tracking_error_m {lim.max_tracking_error_m:g} m for "
                                  f"{now - self._over_since:.2f} s (tracking_error_s {lim.tracking_error_s:g}); "
                                  "something blocks the arm or the controller is not following")
        if self.joint_limits is not None:
            q = np.asarray(joint_pos, dtype=np.float64)
            lo, hi = self.joint_limits
            margin = np.minimum(q - lo, hi - q)
            worst = int(np.argmin(margin))
            self.min_joint_margin_rad = float(margin[worst]) if self.min_joint_margin_rad is None else min(
                self.min_joint_margin_rad, float(margin[worst]))
            if margin[worst] < lim.joint_margin_rad:
                raise SafetyError(f"joint {worst + 1} at {q[worst]:.3f} rad is {margin[worst]:.3f} rad from its limit "
                                  f"[{lo[worst]:.3f}, {hi[worst]:.3f}] (joint_margin_rad {lim.joint_margin_rad:g})")

    def summary(self) -> dict:
        return {"max_tracking_error_m": round(self.max_tracking_error_m, 4),
                "min_joint_margin_rad": None if self.min_joint_margin_rad is None
                else round(self.min_joint_margin_rad, 4)}


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)
