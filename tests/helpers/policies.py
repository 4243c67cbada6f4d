"""Policies for tests of the robot side: real ``clients.policy.Policy`` implementations
whose chunks are scripted, so a test knows what the arm was asked to do."""

from __future__ import annotations

from typing import Callable

import numpy as np

from clients import rotation
from clients.policy import Chunk, Observation, PolicySpec


class PosePolicy:
    """Every chunk holds ``pose(k)`` (position m, 3x3 rotation, gripper -1..1) for chunk
    ``k``: the same row repeated over the horizon."""

    def __init__(self, pose: Callable[[int], tuple], *, cameras=("agentview",), n_steps: int = 8,
                 robot: str = "XArm7", frame: str = "base", rate_hz: float = 10.0):
        self.pose, self.n_steps, self.cameras = pose, n_steps, tuple(cameras)
        self.robot, self.frame, self.rate_hz = robot, frame, rate_hz
        self.chunks = 0

    @property
    def spec(self) -> PolicySpec:
        return PolicySpec("pose", self.cameras, {c: (84, 84) for c in self.cameras},
                          {c: (76, 76) for c in self.cameras}, (("eef_pos", 3), ("eef_rot6d", 6), ("gripper", 1)),
                          16, self.n_steps, trained=True, robot=self.robot, action_frame=self.frame,
                          rate_hz=self.rate_hz)

    def reset(self) -> None:
        self.chunks = 0

    def close(self) -> None:
        pass

    def act(self, observation: Observation, noise=None, prefix=None) -> Chunk:
        pos, rot, grip = self.pose(self.chunks)
        self.chunks += 1
        row = np.concatenate([pos, rotation.matrix_to_rot6d(rot), [grip]]).astype(np.float32)
        return Chunk(actions=np.tile(row, (16, 1)), start=1, n_steps=self.n_steps, timing={"round_trip_ms": 0.1})
