"""The safety layer between a policy and the arm, on by default.

Two stages, both acting on commanded targets (never on what the policy would like):

- :class:`SafetyLayer`, once per control tick (10 Hz): refuses a non-finite action,
  clips the target into the workspace box, bounds the step from the previous safe
  target (``max_step_m``, ``max_rot_step_rad``) and clips the gripper command into
  its range. Each clip is counted by reason (``SafetyStats``).
- :class:`RateLimiter`, once per servo tick (100 Hz on the arm): the interpolated
  target is approached no faster than ``max_speed`` (m/s) and ``max_ang_speed``
  (rad/s), with the linear speed changing by at most ``max_accel`` (m/s^2). In
  servo mode the controller ignores speed and acceleration arguments and moves to
  each target as fast as it can, so these limits are the only ones that apply;
  their defaults sit well below the controller's own fault limits (C24/C60,
  "speed exceeds limit"), so a policy that asks too much is slowed, not faulted.

The deadlines that stop the arm (no fresh chunk, no fresh target) live in the
servo streamer (``clients.xarm.streamer``), which runs the rate limiter.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from .. import rotation


class SafetyError(RuntimeError):
    """A target the layer will not turn into motion (non-finite numbers)."""


@dataclass(frozen=True)
class SafetyLimits:
    """Every limit of the safety layer, in metres, radians, seconds and the policy's
    gripper units (-1 open .. 1 closed). The defaults suit a policy on a tabletop in
    the robosuite world frame; set ``workspace_min``/``workspace_max`` for a real
    cell (the arm's base frame), see docs/xarm.md."""

    workspace_min: tuple[float, float, float] = (-0.35, -0.40, 0.80)
    workspace_max: tuple[float, float, float] = (0.35, 0.40, 1.30)
    #: largest translation between two consecutive control ticks (0.3 m/s at 10 Hz)
    max_step_m: float = 0.03
    #: largest rotation between two consecutive control ticks
    max_rot_step_rad: float = 0.15
    #: Cartesian speed and acceleration at the servo rate
    max_speed: float = 0.25
    max_accel: float = 1.0
    max_ang_speed: float = 1.0
    gripper_min: float = -1.0
    gripper_max: float = 1.0
    #: stop the arm when no fresh chunk has arrived for this long
    chunk_deadline_s: float = 1.0
    #: stop the arm when the control loop has sent no target for this long
    target_deadline_s: float = 0.3

    def __post_init__(self) -> None:
        for name in ("workspace_min", "workspace_max"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"{name} must be three finite numbers (x, y, z in metres), got {v!r}")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        if any(lo >= hi for lo, hi in zip(self.workspace_min, self.workspace_max)):
            raise ValueError(f"workspace_min {self.workspace_min} must be below workspace_max {self.workspace_max} "
                             "on every axis")
        for f in fields(self):
            if f.name.startswith("workspace") or f.name.startswith("gripper"):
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

    def reset(self, pose: Target) -> None:
        """Start from the arm's measured pose, which must be inside the workspace box:
        a target clipped into the box from outside would jump to its face."""
        outside = (pose.pos < self._lo) | (pose.pos > self._hi)
        if np.any(outside):
            axes = ", ".join(f"{'xyz'[i]} = {pose.pos[i]:.3f} m not in [{self._lo[i]:.3f}, {self._hi[i]:.3f}]"
                             for i in np.flatnonzero(outside))
            raise SafetyError(f"the arm starts outside the workspace box ({axes}); move it inside (by hand or "
                              "with the controller's own tools) or set workspace_min/workspace_max for this cell")
        self.last = pose.copy()

    def filter(self, action) -> tuple[Target, list[str]]:
        """The safe target for ``action`` (10-d) and the reasons it was changed
        (``workspace``, ``step``, ``rotation_step``, ``gripper``)."""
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
    speed, acceleration and angular-speed limits (see the module docstring), and
    never outside the workspace box: the velocity toward each face of the box is
    capped so the arm can still brake before it (a target that slides along a wall
    cannot carry the command through it), and the command itself is clipped into
    the box as a last line."""

    def __init__(self, limits: SafetyLimits, dt: float):
        self.limits = limits
        self.dt = float(dt)
        self.pos: np.ndarray | None = None
        self.rot: np.ndarray | None = None
        self.vel = np.zeros(3)
        self.limited = Counter()
        self._lo = np.array(limits.workspace_min)
        self._hi = np.array(limits.workspace_max)

    def reset(self, pos: np.ndarray, rot: np.ndarray) -> None:
        pos = np.asarray(pos, dtype=np.float64)
        if np.any(pos < self._lo) or np.any(pos > self._hi):  # clipping would make the first command jump
            raise SafetyError(f"the servo stream would start outside the workspace box, at {pos.round(4).tolist()}")
        self.pos, self.rot = pos.copy(), np.asarray(rot, dtype=np.float64).copy()
        self.vel = np.zeros(3)

    def _stopping_speed(self, dist):
        """The largest speed from which the acceleration limit still stops within
        ``dist`` (one tick at that speed, then braking: v dt + v^2 / 2a <= dist)."""
        a, dt = self.limits.max_accel, self.dt
        return a * (np.sqrt(dt * dt + 2.0 * np.maximum(dist, 0.0) / a) - dt)

    def step(self, pos: np.ndarray, rot: np.ndarray, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The next command toward (pos, rot). ``dt``: the time since the previous
        command, at most the servo period (a late tick must not move further)."""
        if self.pos is None:
            self.reset(pos, rot)
            return self.pos.copy(), self.rot.copy()
        lim = self.limits
        dt = self.dt if dt is None else min(self.dt, max(1e-6, float(dt)))
        gap = np.asarray(pos, dtype=np.float64) - self.pos
        dist = float(np.linalg.norm(gap))
        want_vel = gap / dt
        # approaching the target, slow down so that braking stops on it, not past it
        cap = min(lim.max_speed, float(self._stopping_speed(dist)))
        if dist / dt > cap:
            want_vel = gap * (cap / dist)
            if cap == lim.max_speed:
                self.limited["speed"] += 1
        dv = want_vel - self.vel
        dv_n = float(np.linalg.norm(dv))
        if dv_n > lim.max_accel * dt:
            dv *= lim.max_accel * dt / dv_n
            self.limited["accel"] += 1
        vel = self.vel + dv
        # toward each face of the box, no faster than what can still stop before it
        up = self._stopping_speed(self._hi - self.pos)
        down = self._stopping_speed(self.pos - self._lo)
        bounded = np.clip(vel, -down, up)
        if not np.array_equal(bounded, vel):
            self.limited["workspace_brake"] += 1
        new = np.clip(self.pos + bounded * dt, self._lo, self._hi)
        self.vel = (new - self.pos) / dt
        self.pos = new
        angle = float(rotation.rotation_angle(self.rot, rot))
        max_angle = lim.max_ang_speed * dt
        if angle > max_angle:
            self.rot = rotation.interpolate_rotation(self.rot, rot, max_angle / angle)
            self.limited["angular_speed"] += 1
        else:
            self.rot = np.asarray(rot, dtype=np.float64).copy()
        return self.pos.copy(), self.rot.copy()
