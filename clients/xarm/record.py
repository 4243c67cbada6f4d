"""Demonstrations from the arm, in the project's HDF5 layout (``clients.demo_file``).

One episode is a sequence of control ticks. At each tick the recorder stores what
the policy will later see (one frame per camera role, the tool pose, the gripper
state, joint positions and velocities) and the absolute action of that tick
(``pos | rot6d | gripper``, the target the arm was sent toward):

- driven (``WaypointDriver``, or any callable): the action is the safe target sent
  through the safety layer and the servo streamer, exactly what a policy's action
  would become;
- hand-guided (``TeachDriver``, the real arm in manual mode 2): nothing is sent;
  the action of tick t is the pose measured at tick t + 1 (where the person took
  the arm next), with the gripper command the operator gave.

Camera intrinsics are stored with every image (and, with the extrinsics, in the
``camera/`` group when every camera has both, which turns the attention prior on
when training). Episodes go to ``<out>.partial`` and the file is published at the
end, so a recording cut off by Ctrl-C keeps its finished episodes (``--resume``).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from .. import rotation
from .backend import ArmBackend, ArmState, Camera, CameraFrame
from .robot import XArmRobot
from .safety import SafetyLayer, SafetyLimits, Target
from .streamer import ServoStreamer


@dataclass
class EpisodeBuffer:
    cameras: tuple[str, ...]
    images: dict[str, list] = field(default_factory=dict)
    pos: list = field(default_factory=list)
    quat: list = field(default_factory=list)
    gripper: list = field(default_factory=list)
    joint_pos: list = field(default_factory=list)
    joint_vel: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    timestamps: list = field(default_factory=list)
    intrinsics: dict[str, np.ndarray] = field(default_factory=dict)
    extrinsics: dict[str, list] = field(default_factory=dict)
    geometry_complete: bool = True

    def __len__(self) -> int:
        return len(self.actions)

    def add(self, frames: dict[str, CameraFrame], state: ArmState, action: np.ndarray,
            cameras: dict[str, Camera]) -> None:
        """One tick: the frames and the state it observed, and its action. The camera
        geometry is the frame's own where the camera gives it (the simulator), else
        the camera's intrinsics and its extrinsics for this state."""
        for role in self.cameras:
            f = frames[role]
            self.images.setdefault(role, []).append(np.asarray(f.image, dtype=np.uint8))
            K = f.intrinsics if f.intrinsics is not None else cameras[role].intrinsics()
            E = f.extrinsics if f.extrinsics is not None else cameras[role].extrinsics(state)
            if K is not None:
                self.intrinsics[role] = np.asarray(K, dtype=np.float64)
            if E is None:
                self.geometry_complete = False
            else:
                self.extrinsics.setdefault(role, []).append(np.asarray(E, dtype=np.float64))
        self.pos.append(np.asarray(state.pos, dtype=np.float64))
        self.quat.append(rotation.matrix_to_quat(state.rot))
        self.gripper.append([float(state.gripper)])
        self.joint_pos.append(np.asarray(state.joint_pos, dtype=np.float64))
        self.joint_vel.append(np.asarray(state.joint_vel, dtype=np.float64))
        self.actions.append(np.asarray(action, dtype=np.float64))
        self.timestamps.append(min([f.timestamp for f in frames.values()] + [state.timestamp]))

    def demo(self, seed: int) -> dict:
        """The episode in :meth:`clients.demo_file.DemoWriter.append`'s form."""
        T = len(self.actions)
        dones = np.zeros(T, dtype=np.int64)
        dones[-1] = 1
        geometry = self.geometry_complete and all(r in self.intrinsics for r in self.cameras)
        obs = {f"{r}_image": np.stack(self.images[r]) for r in self.cameras}
        obs.update({
            "robot0_eef_pos": np.stack(self.pos),
            "robot0_eef_quat": np.stack(self.quat),
            "robot0_gripper_qpos": np.asarray(self.gripper, dtype=np.float64),
            "robot0_joint_pos": np.stack(self.joint_pos),
            "robot0_joint_vel": np.stack(self.joint_vel),
        })
        return {
            "seed": int(seed), "obs": obs, "actions": np.stack(self.actions),
            # no simulator state to restore from a real arm; kept for the layout's shape
            "states": np.zeros((T, 0)), "rewards": np.zeros(T), "dones": dones,
            "timestamps": np.asarray(self.timestamps, dtype=np.float64),
            "intrinsics": dict(self.intrinsics),
            "extrinsics": {r: np.stack(self.extrinsics[r]) for r in self.cameras} if geometry else {},
        }


# -------------------------------------------------------------------------- drivers
@dataclass
class Waypoint:
    pos: np.ndarray
    rot: np.ndarray | None
    gripper: float
    hold_s: float


def load_waypoints(path_or_data, start: Target) -> tuple[list[Waypoint], float]:
    """Waypoints from a JSON file (or its parsed content), relative to ``start``:

    ``{"speed": 0.05, "waypoints": [{"offset": [0, 0, -0.05], "gripper": -1, "hold_s": 0.5},
    {"pos": [x, y, z], "rpy": [r, p, y], "gripper": 1}]}``; ``offset`` is metres from
    the start position, ``pos`` absolute in the backend's frame; ``rpy`` radians within
    +-pi, or ``rpy_deg`` degrees as UFACTORY Studio shows them; without either the start
    orientation is kept. Returns the waypoints and the speed (m/s, at most 0.25)."""
    data = path_or_data
    if not isinstance(data, dict):
        with open(path_or_data) as f:
            data = json.load(f)
    speed = float(data.get("speed", 0.05))
    if not 0 < speed <= 0.25:
        raise ValueError(f"waypoints speed must be within (0, 0.25] m/s, got {speed}")
    out = []
    for i, w in enumerate(data.get("waypoints") or []):
        unknown = sorted(set(w) - {"pos", "offset", "rpy", "rpy_deg", "gripper", "hold_s"})
        if unknown:
            raise ValueError(f"waypoints[{i}]: unknown field(s) {', '.join(unknown)}")
        if ("pos" in w) == ("offset" in w):
            raise ValueError(f"waypoints[{i}] needs exactly one of pos or offset")
        if "rpy" in w and "rpy_deg" in w:
            raise ValueError(f"waypoints[{i}] has both rpy and rpy_deg; give one")
        pos = np.asarray(w["pos"], dtype=np.float64) if "pos" in w else start.pos + np.asarray(w["offset"], float)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"waypoints[{i}]: pos/offset must be three finite numbers")
        if "pos" in w and np.abs(pos).max() > 1.5:
            raise ValueError(f"waypoints[{i}].pos {pos.tolist()} is metres in the arm's base frame (the xArm7 "
                             "reaches 0.7 m); millimetres as Studio shows them must be divided by 1000")
        rot = None
        if "rpy" in w or "rpy_deg" in w:
            rpy = np.asarray(w.get("rpy", w.get("rpy_deg")), dtype=np.float64)
            if rpy.shape != (3,) or not np.all(np.isfinite(rpy)):
                raise ValueError(f"waypoints[{i}]: rpy/rpy_deg must be three finite numbers")
            if "rpy_deg" in w:
                rpy = np.radians(rpy)
            elif np.abs(rpy).max() > np.pi + 1e-6:
                raise ValueError(f"waypoints[{i}].rpy {rpy.tolist()} is radians within +-pi; for degrees as "
                                 "Studio shows them write rpy_deg")
            rot = rotation.rpy_to_matrix(rpy)
        grip, hold = float(w.get("gripper", -1.0)), float(w.get("hold_s", 0.0))
        if not (-1.0 <= grip <= 1.0) or not (0.0 <= hold <= 60.0):
            raise ValueError(f"waypoints[{i}]: gripper must be within -1..1 and hold_s within 0..60 s")
        out.append(Waypoint(pos, rot, grip, hold))
    if not out:
        raise ValueError("the waypoints file has no waypoints")
    return out, speed


class WaypointDriver:
    """Moves the target toward each waypoint in turn at ``speed``, holds it for
    ``hold_s``, and is done after the last one."""

    def __init__(self, waypoints: list[Waypoint], speed: float, rate_hz: float, start: Target):
        self.waypoints, self.speed, self.dt = waypoints, speed, 1.0 / rate_hz
        self.target = start.copy()
        self.i, self.held = 0, 0.0

    @property
    def done(self) -> bool:
        return self.i >= len(self.waypoints)

    def action(self) -> np.ndarray:
        if not self.done:
            w = self.waypoints[self.i]
            gap = w.pos - self.target.pos
            dist = float(np.linalg.norm(gap))
            step = self.speed * self.dt
            self.target.pos = w.pos.copy() if dist <= step else self.target.pos + gap * (step / dist)
            if w.rot is not None:
                angle = float(rotation.rotation_angle(self.target.rot, w.rot))
                frac = 1.0 if dist <= step else min(1.0, step / dist)
                self.target.rot = w.rot.copy() if angle < 1e-6 else rotation.interpolate_rotation(
                    self.target.rot, w.rot, frac)
            self.target.gripper = w.gripper
            if dist <= step:
                self.held += self.dt
                if self.held >= w.hold_s:
                    self.i, self.held = self.i + 1, 0.0
        return self.target.action10()


class KeyboardGripper:
    """Gripper and episode control from the terminal while a person guides the arm:
    ``c`` + Enter closes, ``o`` + Enter opens, a bare Enter ends the episode. One
    reader for the whole recording (``new_episode`` re-arms it), so no keystroke goes
    to an episode that has already ended."""

    def __init__(self, stream=None):
        self.command = -1.0
        self.end = threading.Event()
        self._stream = stream or sys.stdin
        threading.Thread(target=self._read, name="xarm-keys", daemon=True).start()

    def new_episode(self) -> None:
        self.command = -1.0
        self.end.clear()

    def _read(self) -> None:
        for line in self._stream:
            key = line.strip().lower()
            if key == "c":
                self.command = 1.0
            elif key == "o":
                self.command = -1.0
            elif key == "":
                self.end.set()


# -------------------------------------------------------------------------- episodes
def record_driven(robot: XArmRobot, driver: WaypointDriver, rate_hz: float, *, max_s: float = 60.0,
                  stop: Callable[[], bool] | None = None) -> EpisodeBuffer:
    """One driven episode: every tick, observe, take the driver's action through the
    safety layer to the arm, and store the frame with the safe target."""
    buf = EpisodeBuffer(tuple(robot.cameras))
    robot.start()
    dt, t0 = 1.0 / rate_hz, time.monotonic()
    k = 0
    while not driver.done and time.monotonic() - t0 < max_s and not (stop and stop()):
        if robot.streamer.stopped:
            raise RuntimeError(f"the arm was stopped while recording: {robot.streamer.stopped}")
        robot.observe()
        frames, state = robot.last_frames, robot.last_state
        robot.apply(driver.action())
        robot.streamer.chunk_arrived()  # the driver is the source of fresh targets here
        buf.add(frames, state, robot.last_target.action10(), robot.cameras)
        k += 1
        time.sleep(max(0.0, t0 + k * dt - time.monotonic()))
    return buf


def drive_episode(backend: ArmBackend, cameras: dict[str, Camera], limits: SafetyLimits, driver, rate_hz: float, *,
                  max_s: float = 60.0, dry_run: bool = False, log: Callable[[str], None] | None = None,
                  warn: Callable[[str], None] | None = None) -> EpisodeBuffer:
    """One driven episode through a fresh safety layer and servo streamer (the
    backend already enabled); the streamer is stopped whatever happens. ``driver``:
    anything with ``done`` and ``action()`` (``WaypointDriver``, or a scripted expert
    for the simulated twin, ``training.xarm_collect``)."""
    streamer = ServoStreamer(backend, limits, rate_hz, dry_run=dry_run, log=log, warn=warn)
    robot = XArmRobot(backend, cameras, SafetyLayer(limits), streamer)
    try:
        return record_driven(robot, driver, rate_hz, max_s=max_s)
    finally:
        streamer.stop("episode recorded")


def record_guided(backend: ArmBackend, cameras: dict[str, Camera], keys: KeyboardGripper, rate_hz: float, *,
                  max_s: float = 120.0) -> EpisodeBuffer:
    """One hand-guided episode (teach mode): the action of each tick is the next
    tick's measured pose with the operator's gripper command."""
    buf = EpisodeBuffer(tuple(cameras))
    dt, t0 = 1.0 / rate_hz, time.monotonic()
    prev: tuple | None = None
    sent: float | None = None
    k = 0
    keys.new_episode()
    backend.teach(True)
    try:
        while not keys.end.is_set() and time.monotonic() - t0 < max_s:
            frames = {role: cam.read() for role, cam in cameras.items()}
            state = backend.state()
            pose = np.concatenate([state.pos, rotation.matrix_to_rot6d(state.rot)])
            if prev is not None:
                p_frames, p_state, p_grip = prev
                buf.add(p_frames, p_state, np.concatenate([pose, [p_grip]]), cameras)
            grip = keys.command
            if grip != sent:  # on change only: a gripper command is a slow round trip
                backend.gripper(grip)
                sent = grip
            prev = (frames, state, grip)
            k += 1
            time.sleep(max(0.0, t0 + k * dt - time.monotonic()))
    finally:
        backend.teach(False)
    return buf


def recording_env_args(backend: ArmBackend, cameras: Iterable[str], image_size: int, rate_hz: float,
                       sim_env_args: dict | None = None) -> dict:
    """``data.attrs["env_args"]`` of a recording: the simulator's own description for
    the simulated twin, else a description of the real cell."""
    meta = {"robot": "XArm7", "backend": backend.name, "frame": backend.frame, "image_size": int(image_size),
            "rate_hz": float(rate_hz), "cameras": list(cameras), "gripper_state": backend.gripper_state,
            "action": "absolute pos(3) | rot6d(6) | gripper(1), gripper -1 open .. 1 closed",
            "obs_eef_quat": "tool frame, xyzw", "recorded_by": "focuspool-xarm record"}
    if sim_env_args is not None:
        out = json.loads(json.dumps(sim_env_args))
        out["focuspool"].update(meta)
        return out
    return {"env_name": "xArm7-real", "type": None, "env_kwargs": {}, "focuspool": {"task": "real", **meta}}
