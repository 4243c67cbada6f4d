"""The policy's interface: camera roles, the state and action layouts, and the one way a
state is built from an end-effector pose (docs/architecture.md, "Conventions").

The simulator, the xArm client, the demo reader, training's torch policy and the bundle
exporter all take these from here; bundle manifests repeat them so that a server can check
what a graph was trained on. numpy only: robots import it too.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from clients import rotation

#: camera roles, in the order the policy reads them
CAMERAS: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
#: the policy's state by key and size, in the order of the flat state vector
STATE_LAYOUT: tuple[tuple[str, int], ...] = (("eef_pos", 3), ("eef_rot6d", 6), ("gripper", 1))
#: one action row: absolute grip-site position (world), its rot6d, the gripper command
ACTION_LAYOUT: tuple[tuple[str, int], ...] = (("pos", 3), ("rot6d", 6), ("gripper", 1))
STATE_DIM = sum(d for _, d in STATE_LAYOUT)
ACTION_DIM = sum(d for _, d in ACTION_LAYOUT)


def state_parts(eef_pos, eef_rot, gripper_opening) -> dict[str, np.ndarray]:
    """The state by key, float32, from the grip site's world position (..., 3), its
    rotation matrix (..., 3, 3) and the gripper opening (..., 1) (summed finger travel)."""
    return {
        "eef_pos": np.asarray(eef_pos, dtype=np.float64).astype(np.float32),
        "eef_rot6d": rotation.matrix_to_rot6d(eef_rot).astype(np.float32),
        "gripper": np.asarray(gripper_opening, dtype=np.float64).astype(np.float32),
    }


def flat_state(parts: dict[str, np.ndarray]) -> np.ndarray:
    """The state vector (..., STATE_DIM): the parts in :data:`STATE_LAYOUT` order."""
    return np.concatenate([np.asarray(parts[k], dtype=np.float32) for k, _ in STATE_LAYOUT], axis=-1)


def manifest_layout(layout: tuple[tuple[str, int], ...]) -> list[dict]:
    """A layout as bundle manifests write it: ``[{"key": ..., "dim": ...}, ...]``."""
    return [{"key": k, "dim": d} for k, d in layout]


def crop_origin(image_hw: tuple[int, int], crop_hw: tuple[int, int]) -> tuple[int, int]:
    """Top-left corner (row, col) of the centre crop ``crop_hw`` out of an ``image_hw``
    frame, as the server and training cut it: ``((H - h) // 2, (W - w) // 2)``."""
    return (int(image_hw[0]) - int(crop_hw[0])) // 2, (int(image_hw[1]) - int(crop_hw[1])) // 2


def action_start(n_obs_steps: int) -> int:
    """The first row of a predicted chunk to execute: the row of the newest observed frame
    (a chunk spans the To observed frames' times and beyond; rows before are the past)."""
    return int(n_obs_steps) - 1


def observe(history: deque, item: Any, n_obs_steps: int) -> None:
    """Add one frame's item (features, or preprocessed inputs) to a session's To-frame
    history: the first frame of a session fills every slot (as training pads an episode's
    start with its first frame), later frames push the oldest out. ``history`` is a deque
    with ``maxlen=n_obs_steps``."""
    if not history:
        history.extend([item] * int(n_obs_steps))
    else:
        history.append(item)


def pad_frames(frames: list, n_obs_steps: int) -> list:
    """The last ``n_obs_steps`` of ``frames`` (oldest first) with the oldest repeated at
    the front when there are fewer: :func:`observe`'s padding rule for a history given
    whole (a request that carries its earlier frames)."""
    n = int(n_obs_steps)
    if not frames:
        raise ValueError("no frames")
    frames = list(frames)[-n:]
    return [frames[0]] * (n - len(frames)) + frames
