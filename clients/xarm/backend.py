"""The narrow interfaces behind ``focuspool-xarm``: an arm and a camera.

Poses are metres and 3x3 rotation matrices of the tool frame in the backend's
frame (``frame``: the robot's base for the real arm, robosuite's world for the
simulated one). Gripper commands are the policy's units, -1 open .. 1 closed;
gripper *state* is in the backend's own units (``gripper_state``), fed to the
policy unchanged, so a policy must be trained on recordings from the same backend.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class ArmError(RuntimeError):
    """The arm refused, faulted or could not be reached; the message says which and why."""


@dataclass
class ArmState:
    pos: np.ndarray
    rot: np.ndarray
    gripper: float
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    timestamp: float = field(default_factory=time.time)
    error_code: int = 0
    warn_code: int = 0


class ArmBackend(Protocol):
    #: short name for logs and file metadata (``xarm7-sdk``, ``xarm7-sim``)
    name: str
    #: the robot, as a bundle's ``action.robot`` names it (``XArm7``)
    robot: str
    #: how often :meth:`servo` must be called while moving
    servo_rate_hz: float
    #: ``base`` or ``world``: the frame of every pose
    frame: str
    #: what :attr:`ArmState.gripper` measures, for the file metadata
    gripper_state: str

    def connect(self) -> None:
        """Reach the arm and read its state; nothing moves."""

    def enable(self) -> None:
        """Make the arm ready to take servo targets (clears errors first)."""

    def state(self) -> ArmState:
        ...

    def servo(self, pos: np.ndarray, rot: np.ndarray) -> None:
        """One servo target (called at :attr:`servo_rate_hz`)."""

    def gripper(self, command: float) -> None:
        """Gripper command, -1 open .. 1 closed (sent on change, at most at the control rate)."""

    def stop(self) -> None:
        """Halt all motion now. Safe to call more than once, from any thread."""

    def teach(self, on: bool) -> None:
        """Hand-guiding (manual) mode on or off, for recording demonstrations."""

    def close(self) -> None:
        ...


@dataclass
class CameraFrame:
    image: np.ndarray  # uint8 (H, W, 3) RGB, upright, already at the model's size
    timestamp: float  # Unix seconds at capture
    frame_id: int
    #: the camera geometry of this very frame, where the camera knows it at capture
    #: (the simulator); otherwise ``Camera.intrinsics()`` / ``extrinsics(state)``
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None


class Camera(Protocol):
    def read(self) -> CameraFrame:
        ...

    def intrinsics(self) -> np.ndarray | None:
        """3x3 pinhole matrix of the delivered (cropped, resized) image, pixel
        centres at integers (docs/architecture.md), or None if unknown."""

    def extrinsics(self, state: ArmState) -> np.ndarray | None:
        """4x4 world-to-camera (OpenCV axes) for the frame just read, or None if unknown."""

    def close(self) -> None:
        ...
