"""Rigid frames: the one place poses, actions and camera extrinsics change frame.

A policy acts in one frame, named by its bundle (``action.frame``: ``world`` for
robosuite's world, ``base`` for the arm's own base, as on the real xArm). The
simulated xArm twin speaks the base frame like the real arm, so a model trained on
its recordings runs on either; this module converts between robosuite's world and
the base with the base's (fixed) pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clients import rotation

#: the frames a policy's poses can be expressed in
FRAMES: tuple[str, ...] = ("world", "base")


@dataclass(frozen=True)
class RigidFrame:
    """A child frame's pose in its parent: ``p_parent = rot @ p_child + pos``."""

    pos: np.ndarray
    rot: np.ndarray

    @classmethod
    def identity(cls) -> "RigidFrame":
        return cls(np.zeros(3), np.eye(3))

    def pose_to_child(self, pos, rot) -> tuple[np.ndarray, np.ndarray]:
        """A parent-frame pose (position, 3x3 rotation) in the child frame."""
        p = np.asarray(pos, dtype=np.float64)
        return self.rot.T @ (p - self.pos), self.rot.T @ np.asarray(rot, dtype=np.float64)

    def pose_to_parent(self, pos, rot) -> tuple[np.ndarray, np.ndarray]:
        """A child-frame pose in the parent frame."""
        p = np.asarray(pos, dtype=np.float64)
        return self.rot @ p + self.pos, self.rot @ np.asarray(rot, dtype=np.float64)

    def action10_to_child(self, action10) -> np.ndarray:
        """A parent-frame ``pos | rot6d | gripper`` action in the child frame."""
        a = np.asarray(action10, dtype=np.float64)
        pos, rot = self.pose_to_child(a[:3], rotation.rot6d_to_matrix(a[3:9]))
        return np.concatenate([pos, rotation.matrix_to_rot6d(rot), a[9:]])

    def extrinsics_to_child(self, parent_to_camera) -> np.ndarray:
        """A 4x4 parent -> camera matrix as child -> camera."""
        child_to_parent = np.eye(4)
        child_to_parent[:3, :3], child_to_parent[:3, 3] = self.rot, self.pos
        return np.asarray(parent_to_camera, dtype=np.float64) @ child_to_parent
