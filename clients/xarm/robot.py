"""The arm as the chunk executor sees a robot: ``observe()`` and ``apply(action)``.

:class:`XArmRobot` reads the backend's state and one frame per camera role, and
sends every action through the safety layer to the servo streamer. Nothing here
talks to a policy: the executor (``clients.executor``) does, and the run loop
(``clients.xarm.run``) ties the two together with the watchdog.
"""

from __future__ import annotations

import time

import numpy as np

from .. import layout
from ..policy import Observation
from .backend import ArmBackend, ArmError, ArmState, Camera
from .safety import MotionMonitor, SafetyError, SafetyLayer, Target
from .sdk import controller_text
from .streamer import ServoStreamer


def state_dict(state: ArmState) -> dict[str, np.ndarray]:
    """The policy's state by key (``clients.layout.state_parts``) from an arm state."""
    return layout.state_parts(state.pos, state.rot, [state.gripper])


class XArmRobot:
    def __init__(self, backend: ArmBackend, cameras: dict[str, Camera], safety: SafetyLayer,
                 streamer: ServoStreamer):
        self.backend = backend
        self.cameras = dict(cameras)
        self.safety = safety
        self.streamer = streamer
        joint_limits = getattr(backend, "joint_limits", None)
        self.monitor = MotionMonitor(safety.limits, joint_limits() if joint_limits is not None else None)
        self.last_state: ArmState | None = None
        self.last_frames: dict = {}
        self.last_target: Target | None = None
        self.last_reasons: list[str] = []
        self._frame_id = 0
        self._start_error = 0

    def start(self) -> Target:
        """Take the measured pose as the starting point of the safety layer and the
        streamer (the first step is bounded from where the arm really is). Refuses
        (``SafetyError``) when the arm is outside the workspace box."""
        state = self.backend.state()
        pose = Target(np.asarray(state.pos, dtype=np.float64), np.asarray(state.rot, dtype=np.float64), -1.0)
        self.safety.reset(pose)  # inside the box and the orientation cone, or SafetyError
        reachable = getattr(self.backend, "reachable", None)
        why = reachable(pose.pos, pose.rot) if reachable is not None else None
        if why:
            raise SafetyError(f"the arm's start pose {np.round(pose.pos, 3).tolist()} m is out of reach: {why}")
        self.streamer.start(pose)
        self.last_state = state
        # an error pending at start was reported then (and a real run refuses to enable
        # with one); what stops the loop is an error that appears while it runs
        self._start_error = state.error_code
        return pose

    def observe(self) -> Observation:
        snapshot = getattr(self.backend, "snapshot", None)
        if snapshot is not None:  # the simulator: frames and state of one step
            frames, state = snapshot(tuple(self.cameras))
        else:
            frames = {role: cam.read() for role, cam in self.cameras.items()}
            state = self.backend.state()
        self._check_codes(state)
        self.monitor.check(state.pos, self.streamer.commanded(), state.joint_pos, time.monotonic())
        self.last_state, self.last_frames = state, frames
        self._frame_id += 1
        stamp = min([f.timestamp for f in frames.values()] + [state.timestamp])
        return Observation(images={role: f.image for role, f in frames.items()}, state=state_dict(state),
                           timestamp=stamp, frame_id=self._frame_id)

    def _check_codes(self, state: ArmState) -> None:
        """A controller error that appears while running stops the loop; a new warning is logged."""
        if state.error_code and state.error_code != self._start_error:
            raise ArmError(f"the controller reports error C{state.error_code} "
                           f"({controller_text('error', state.error_code)}) while running")
        prev = 0 if self.last_state is None else self.last_state.warn_code
        if state.warn_code and state.warn_code != prev:
            self.streamer.warn(f"controller warning W{state.warn_code}: {controller_text('warn', state.warn_code)}")

    def apply(self, action: np.ndarray) -> None:
        target, reasons = self.safety.filter(action)
        self.last_target, self.last_reasons = target, reasons
        self.streamer.set_target(target)
