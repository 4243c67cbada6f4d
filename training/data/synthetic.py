"""Small synthetic demo files in the documented layout, for tests and examples.

No simulator: a scripted pick-and-place path of the end effector (move, stop,
close, lift, move, stop, open, hold), finger positions that follow the gripper
command, joint velocities that are large while moving and zero while holding,
a fixed third-person camera and an eye-in-hand camera riding on the gripper,
both with hand-built pinhole geometry (K, per-frame world -> camera E in
OpenCV axes). ``robomimic=True`` writes the robomimic / MimicGen flavour
instead: 7-d delta OSC actions and no ``camera`` group.

Image content, ``image_mode``:
  ``"render"``: a grey background with the object (red) and the end effector
  (white) drawn where they project; ``"coords"``: channel 0 = pixel row,
  channel 1 = pixel column, channel 2 = frame index (mod 256), so a crop's
  offset and frame can be read back from its pixels.
"""

from __future__ import annotations

import json
from typing import Sequence

import h5py
import numpy as np

from clients.rotation import matrix_to_axis_angle, matrix_to_quat, matrix_to_rot6d

IMAGE_HW = (84, 84)
FOVY_DEG = 45.0
DT = 0.05


def pinhole_intrinsics(h: int = IMAGE_HW[0], w: int = IMAGE_HW[1], fovy_deg: float = FOVY_DEG) -> np.ndarray:
    f = 0.5 * h / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def world_to_camera(position: np.ndarray, cam_to_world_rot: np.ndarray) -> np.ndarray:
    """4x4 world -> camera from the camera's position and its axes (columns x right, y down, z forward)."""
    E = np.eye(4)
    E[:3, :3] = cam_to_world_rot.T
    E[:3, 3] = -cam_to_world_rot.T @ position
    return E


def look_at(position: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World -> camera E of a camera at ``position`` looking at ``target`` (OpenCV axes)."""
    fwd = np.asarray(target, float) - np.asarray(position, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, float))
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    return world_to_camera(np.asarray(position, float), np.stack([right, down, fwd], axis=1))


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])  # 180 degrees about x: the gripper's z axis points down


def _segments(length: int) -> list[tuple[str, int]]:
    """Phase lengths summing to ``length`` (at least 20)."""
    if length < 20:
        raise ValueError("synthetic demos need at least 20 frames")
    move = (length - 14) // 2
    return [("move1", move), ("hold1", 3), ("close", 3), ("move2", length - 14 - move), ("hold2", 3), ("open", 5)]


def synthetic_episode(length: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    start = np.array([-0.10, 0.00, 1.00]) + rng.uniform(-0.03, 0.03, 3)
    obj = np.array([0.05, 0.05, 0.83]) + np.r_[rng.uniform(-0.04, 0.04, 2), 0.0]
    place = np.array([0.02, -0.15, 0.90]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0.0]
    yaw0, yaw1 = rng.uniform(-0.3, 0.3, 2)
    pos, yaw, cmd = [], [], []
    cur, cur_yaw, closed = start, yaw0, False
    for phase, n in _segments(length):
        for k in range(n):
            if phase == "move1":
                s = (k + 1) / n
                cur = start + (obj - start) * s
                cur_yaw = yaw0 + (yaw1 - yaw0) * s
            elif phase == "move2":
                s = (k + 1) / n
                cur = obj + (place - obj) * s
                cur_yaw = yaw1 * (1 - s)
            elif phase == "close":
                closed = True
            elif phase == "open":
                closed = False
            pos.append(cur.copy())
            yaw.append(cur_yaw)
            cmd.append(1.0 if closed else -1.0)
    pos, yaw, cmd = np.array(pos), np.array(yaw), np.array(cmd)
    rot = np.stack([_rz(a) @ GRIPPER_DOWN for a in yaw])
    # Fingers follow the command with a 2-frame lag and stop on the object (width 0.02 each side).
    finger = np.empty(length)
    level = 0.04
    for t in range(length):
        goal = 0.02 if cmd[max(t - 2, 0)] > 0 else 0.04
        level = level + np.clip(goal - level, -0.01, 0.01)
        finger[t] = level
    vel = np.zeros((length, 7))
    step = np.diff(pos, axis=0, prepend=pos[:1]) / DT
    vel[:, :3] = step
    vel[:, 3:6] = step[:, ::-1] * 0.5
    vel[:, 6] = np.diff(yaw, prepend=yaw[:1]) / DT
    return {"pos": pos, "rot": rot, "cmd": cmd, "finger": finger, "joint_vel": vel, "object": obj, "place": place}


def _render(K: np.ndarray, E: np.ndarray, points: Sequence[tuple[np.ndarray, tuple[int, int, int], int]],
            background: tuple[int, int, int]) -> np.ndarray:
    h, w = IMAGE_HW
    img = np.empty((h, w, 3), np.uint8)
    img[:] = background
    for X, colour, half in points:
        cam = E[:3, :3] @ X + E[:3, 3]
        if cam[2] <= 1e-6:
            continue
        p = K @ cam
        c, r = int(round(p[0] / p[2])), int(round(p[1] / p[2]))
        img[max(r - half, 0) : max(r + half + 1, 0), max(c - half, 0) : max(c + half + 1, 0)] = colour
    return img


def write_synthetic_file(
    path: str,
    n_demos: int = 4,
    length: int | Sequence[int] = 40,
    n_valid: int = 1,
    image_mode: str = "render",
    robomimic: bool = False,
    masks: bool = True,
    seed: int = 0,
) -> dict:
    """Write a demo file; returns ``{"names", "train", "valid", "episodes"}`` (the raw per-demo arrays)."""
    if image_mode not in ("render", "coords"):
        raise ValueError(f"image_mode must be 'render' or 'coords', got {image_mode!r}")
    rng = np.random.default_rng(seed)
    lengths = [length] * n_demos if isinstance(length, int) else list(length)
    K = pinhole_intrinsics()
    E_agent = look_at(np.array([0.75, 0.0, 1.35]), np.array([0.0, 0.0, 0.88]))
    names = [f"demo_{i}" for i in range(n_demos)]
    info = {"names": names, "train": names[: n_demos - n_valid], "valid": names[n_demos - n_valid :], "episodes": {}}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        # written by focuspool: robot0_eef_quat is the grip-site frame (reader.eef_quat_frame)
        data.attrs["env_args"] = json.dumps({"env_name": "Synthetic", "type": 1, "env_kwargs": {},
                                             "focuspool": {"synthetic": True}})
        data.attrs["total"] = int(sum(lengths))
        for name, T in zip(names, lengths):
            ep = synthetic_episode(T, rng)
            info["episodes"][name] = ep
            pos, rot, cmd = ep["pos"], ep["rot"], ep["cmd"]
            quat = matrix_to_quat(rot)
            rot6d = matrix_to_rot6d(rot)
            # The eye-in-hand camera sits 8 cm up the gripper's z axis, looking along it.
            cam_pos = pos - 0.08 * rot[:, :, 2]
            E_hand = np.stack([world_to_camera(c, R) for c, R in zip(cam_pos, rot)])
            E_fixed = np.repeat(E_agent[None], T, axis=0)
            if image_mode == "coords":
                rr, cc = np.meshgrid(np.arange(84), np.arange(84), indexing="ij")
                base = np.stack([rr, cc, np.zeros_like(rr)], axis=-1).astype(np.uint8)
                img_a = np.repeat(base[None], T, axis=0)
                img_a[..., 2] = (np.arange(T) % 256)[:, None, None]
                img_h = img_a.copy()
                img_h[..., 2] = 255 - img_h[..., 2]
            else:
                img_a = np.stack([
                    _render(K, E_fixed[t], [(ep["object"], (200, 30, 30), 2), (pos[t], (255, 255, 255), 1)], (90, 90, 90))
                    for t in range(T)
                ])
                img_h = np.stack([
                    _render(K, E_hand[t], [(ep["object"], (200, 30, 30), 3)], (60, 70, 60)) for t in range(T)
                ])
            g = data.create_group(name)
            g.attrs["num_samples"] = T
            g.attrs["seed"] = int(seed)
            obs = g.create_group("obs")
            obs["agentview_image"] = img_a
            obs["robot0_eye_in_hand_image"] = img_h
            obs["robot0_eef_pos"] = pos
            obs["robot0_eef_quat"] = quat
            obs["robot0_gripper_qpos"] = np.stack([ep["finger"], -ep["finger"]], axis=1)
            obs["robot0_joint_pos"] = np.cumsum(ep["joint_vel"], axis=0) * DT
            obs["robot0_joint_vel"] = ep["joint_vel"]
            obs["object"] = np.repeat(np.r_[ep["object"], 0, 0, 0, 1.0][None], T, axis=0)
            nxt = np.r_[np.arange(1, T), T - 1]
            if robomimic:
                dpos = (pos[nxt] - pos) / 0.05
                rel = rot[nxt] @ np.transpose(rot, (0, 2, 1))
                daa = matrix_to_axis_angle(rel) / 0.5
                g["actions"] = np.concatenate([dpos, daa, cmd[:, None]], axis=1)
            else:
                g["actions"] = np.concatenate([pos[nxt], rot6d[nxt], cmd[:, None]], axis=1)
                cams = g.create_group("camera")
                for cam, E in (("agentview", E_fixed), ("robot0_eye_in_hand", E_hand)):
                    cams[f"{cam}/intrinsics"] = K
                    cams[f"{cam}/extrinsics"] = E
            g["states"] = np.zeros((T, 8))
            g["rewards"] = np.r_[np.zeros(T - 1), 1.0]
            g["dones"] = np.r_[np.zeros(T - 1, np.int64), 1]
        if masks:
            f["mask/train"] = np.array([n.encode() for n in info["train"]], dtype="S")
            f["mask/valid"] = np.array([n.encode() for n in info["valid"]], dtype="S")
    return info
