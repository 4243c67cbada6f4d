"""Keyframes of a demonstration (the PerAct / RVT rule, as the reference states it).

Frame i > 0 is a keyframe when

* ``"close"`` / ``"open"``: the binary gripper state changes between i - 1 and i;
* ``"stop"``: the robot has stopped: every ``|joint_vel[i]| <= stop_threshold``
  (0.1 in simulation, 0.025 on the real robot), the binary gripper state is the
  same at i - 2, i - 1, i and i + 1 (neighbours outside the episode are left out,
  there is no wrap-around), i is not one of the last two frames, and no stop was
  detected in the previous ``stop_buffer`` (4) frames;
* ``"last"``: i is the last frame.

A stop detected at frame 0 is not a keyframe but still starts the buffer (a
robot at rest at the start does not make frames 1-4 keyframes).

``release_rules=True`` adds the authors' release's two drops, in this order:
the first keyframe whose only reason is ``"open"`` is dropped; then the
second-to-last keyframe is dropped when it is adjacent to the last.

The binary gripper state is the action's gripper command (> 0 = closed), not
the finger positions; see docs/data.md for why.
"""

from __future__ import annotations

import numpy as np

SIM_STOP_THRESHOLD = 0.1
REAL_STOP_THRESHOLD = 0.025
STOP_BUFFER = 4


def gripper_closed(gripper_cmd: np.ndarray) -> np.ndarray:
    return np.asarray(gripper_cmd).reshape(-1) > 0


def keyframe_reasons(
    gripper_cmd: np.ndarray,
    joint_vel: np.ndarray,
    stop_threshold: float = SIM_STOP_THRESHOLD,
    stop_buffer: int = STOP_BUFFER,
) -> list[tuple[int, frozenset[str]]]:
    """Every keyframe before the release's drops, with the reasons it is one."""
    closed = gripper_closed(gripper_cmd)
    joint_vel = np.asarray(joint_vel)
    T = closed.shape[0]
    if joint_vel.shape[0] != T:
        raise ValueError(f"gripper_cmd has {T} frames, joint_vel {joint_vel.shape[0]}")
    small = np.all(np.abs(joint_vel.reshape(T, -1)) <= stop_threshold, axis=1)
    out: list[tuple[int, frozenset[str]]] = []
    buffer = 0
    for i in range(T):
        around = closed[max(i - 2, 0) : min(i + 2, T)]
        stable = bool(np.all(around == closed[i]))
        stopped = buffer <= 0 and bool(small[i]) and stable and i < T - 2
        buffer = stop_buffer if stopped else buffer - 1
        if i == 0:
            continue
        reasons = set()
        if closed[i] and not closed[i - 1]:
            reasons.add("close")
        if closed[i - 1] and not closed[i]:
            reasons.add("open")
        if stopped:
            reasons.add("stop")
        if i == T - 1:
            reasons.add("last")
        if reasons:
            out.append((i, frozenset(reasons)))
    return out


def keyframes(
    gripper_cmd: np.ndarray,
    joint_vel: np.ndarray,
    stop_threshold: float = SIM_STOP_THRESHOLD,
    stop_buffer: int = STOP_BUFFER,
    release_rules: bool = True,
) -> np.ndarray:
    """Sorted keyframe indices (int64) of one episode; the last frame is always one (T > 1)."""
    found = keyframe_reasons(gripper_cmd, joint_vel, stop_threshold, stop_buffer)
    if release_rules:
        for k, (_, reasons) in enumerate(found):
            if reasons == {"open"}:
                del found[k]
                break
        if len(found) >= 2 and found[-1][0] - found[-2][0] == 1:
            del found[-2]
    return np.array([i for i, _ in found], dtype=np.int64)


def next_keyframe(keyframe_idx: np.ndarray, length: int) -> np.ndarray:
    """(T,) int64: for each frame t the first keyframe strictly after t; the last frame maps to itself."""
    kf = np.asarray(keyframe_idx, dtype=np.int64)
    t = np.arange(length)
    if len(kf) == 0:
        return np.full(length, length - 1, dtype=np.int64)
    pos = np.searchsorted(kf, t, side="right")
    return np.where(pos < len(kf), kf[np.minimum(pos, len(kf) - 1)], length - 1).astype(np.int64)
