"""Read demonstration HDF5 files into per-episode numpy arrays.

Two flavours of file are understood (the layout is in docs/architecture.md):

* focuspool files (written by training/collect.py): 10-d absolute actions
  ``pos | rot6d | gripper`` and a ``camera/<cam>`` group per demo with the
  intrinsics and the per-frame world -> camera extrinsics;
* robomimic / MimicGen files: the same ``obs`` keys, 7-d delta OSC actions
  ``dpos | daxisangle | gripper`` in [-1, 1], and no ``camera`` group.
  ``action_mode="delta"`` turns those actions into absolute 10-d targets (see
  :func:`delta_to_absolute`). Such files carry each frame's MuJoCo state and the
  model XML; replaying them (:mod:`training.data.replay`) gives the camera matrices
  the attention prior needs and the grip-site orientation the controller tracks
  (robosuite <= 1.5 reports the hand body's, 90 degrees from it: see
  :func:`eef_quat_frame`). Where neither exists, every target of the file is
  marked invalid and :attr:`Episode.geometry_source` says why.

Images are not read here: they are large and go through :mod:`training.data.cache`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Sequence

import h5py
import numpy as np

from clients import layout
from clients.rotation import axis_angle_to_matrix, matrix_to_quat, matrix_to_rot6d, quat_to_matrix, rotation_angle

from .replay import ARM_ORIGIN_SITE, ReplayError, replay_cached

DEFAULT_CAMERAS = layout.CAMERAS
ACTION_MODES = ("absolute", "delta")
ACTION_DIM = layout.ACTION_DIM
DELTA_ACTION_DIM = 7
# robosuite OSC_POSE defaults: input in [-1, 1] maps to +-0.05 m and +-0.5 rad.
DEFAULT_POS_SCALE = 0.05
DEFAULT_ROT_SCALE = 0.5
ROT6D_SLICE = slice(3, 9)


class DemoFileError(ValueError):
    """A demo file does not follow the documented layout."""


@dataclass
class Episode:
    """One demonstration, every per-frame array has T rows."""

    name: str
    state: np.ndarray  # (T, 10) float32: eef_pos | rot6d | gripper opening
    action: np.ndarray  # (T, 10) float32: absolute pos | rot6d | gripper command
    eef_pos: np.ndarray  # (T, 3) float64, world frame
    gripper_cmd: np.ndarray  # (T,) float64: the action's gripper column (-1 open, +1 closed)
    joint_vel: np.ndarray  # (T, J) float64
    intrinsics: dict[str, np.ndarray] = field(default_factory=dict)  # cam -> (3, 3)
    extrinsics: dict[str, np.ndarray] = field(default_factory=dict)  # cam -> (T, 4, 4)
    #: where the camera matrices came from: "file", "derived from MuJoCo states", or
    #: "none: <why>" (then no attention target can be built for this demo)
    geometry_source: str = "file"
    #: where the end-effector orientation came from (the grip-site frame in every case)
    orientation_source: str = "robot0_eef_quat (grip site)"
    #: what the actions were and, for deltas, the frame they were converted from
    action_source: str = "absolute 10-d targets"

    @property
    def length(self) -> int:
        return int(self.state.shape[0])

    def has_geometry(self, cam: str) -> bool:
        return cam in self.intrinsics and cam in self.extrinsics


def _demo_sort_key(name: str) -> tuple[int, str]:
    match = re.search(r"(\d+)$", name)
    return (int(match.group(1)) if match else -1, name)


def demo_names(f: h5py.File, split: str | None = "train") -> list[str]:
    """Demo names of a split, sorted by their number (demo_2 before demo_10).

    ``split`` names a dataset under ``mask/`` (``"train"``, ``"valid"``, or any
    other mask a robomimic file carries); ``None`` or ``"all"`` takes every demo.
    """
    if "data" not in f:
        raise DemoFileError(f"{f.filename}: missing group 'data'")
    present = set(f["data"].keys())
    if split is None or split == "all":
        names = list(present)
    else:
        key = f"mask/{split}"
        if key not in f:
            available = sorted(f["mask"].keys()) if "mask" in f else []
            raise DemoFileError(
                f"{f.filename}: missing key '{key}' (masks present: {available}); "
                "choose one of those (focuspool-train --set data_split=NAME) or all (data_split=all)"
            )
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f[key][()]]
        missing = [n for n in names if n not in present]
        if missing:
            raise DemoFileError(f"{f.filename}: '{key}' names demos not under 'data': {missing[:5]}")
    return sorted(names, key=_demo_sort_key)


def training_split(f: h5py.File, split: str) -> tuple[str | None, str | None]:
    """The split training reads, and a note when it is not the one asked for: a file
    without any ``mask/`` group (common for MimicGen and hand-made files) trains on all
    its demos when ``train`` was asked."""
    if split == "train" and "mask" not in f:
        return None, f"{f.filename} has no mask/ group: training on all its demos"
    return (None if split == "all" else split), None


def _read(group: h5py.Group, key: str, shape: tuple, dtype=None) -> np.ndarray:
    """Read ``group[key]`` and check its shape; ``None`` in ``shape`` matches anything."""
    if key not in group:
        raise DemoFileError(f"missing key '{group.name}/{key}'")
    arr = group[key][()]
    ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise DemoFileError(f"'{group.name}/{key}' has shape {arr.shape}, expected {want}")
    if dtype is not None:
        arr = arr.astype(dtype, copy=False)
    return require_finite(arr, f"{group.name}/{key}")


def require_finite(arr: np.ndarray, where: str) -> np.ndarray:
    """``arr`` unchanged, or a DemoFileError naming ``where`` and the first non-finite
    element's index and value: a NaN would otherwise train as a NaN loss from step 1."""
    if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        bad = int((~np.isfinite(arr)).sum())
        raise DemoFileError(f"'{where}' has a non-finite value ({arr[index]}) at index {index}"
                            + (f" and {bad - 1} more" if bad > 1 else "") + "; the demo cannot be trained on")
    return arr


def quat_to_rot6d_np(quat: np.ndarray) -> np.ndarray:
    """(T, 4) xyzw quaternions -> (T, 6) rot6d (first two rows of R), float64."""
    return matrix_to_rot6d(quat_to_matrix(np.asarray(quat, dtype=np.float64)))


def policy_state(eef_pos: np.ndarray, eef_quat: np.ndarray, gripper_qpos: np.ndarray) -> np.ndarray:
    """The 10-d policy state ``eef_pos | rot6d(eef_quat) | sum(|gripper_qpos|)``, float32
    (``clients.layout``, as the simulator and the xArm client build it)."""
    opening = np.abs(gripper_qpos).sum(axis=-1, keepdims=True)
    return layout.flat_state(layout.state_parts(eef_pos, quat_to_matrix(eef_quat), opening))


def delta_to_absolute(
    delta: np.ndarray,
    eef_pos: np.ndarray,
    eef_quat: np.ndarray,
    pos_scale: float = DEFAULT_POS_SCALE,
    rot_scale: float = DEFAULT_ROT_SCALE,
    frame_rot: np.ndarray | None = None,
) -> np.ndarray:
    """Turn 7-d delta OSC actions into absolute 10-d ``pos | rot6d | gripper`` targets.

    Mirrors what robosuite's OSC_POSE controller does with a delta command at the
    step it is given, using only frame t (no look at frame t+1): the input is
    clipped to [-1, 1], scaled by ``pos_scale`` / ``rot_scale``, then
    ``target_pos = eef_pos_t + dpos`` and ``R_target = R(daxisangle) @ R_t``
    (the rotation is applied in the world frame, on the left). The gripper
    command is clipped to [-1, 1] and kept.

    ``frame_rot`` (T, 3, 3): the orientation, in the world, of the frame the deltas were
    commanded in (robosuite 1.5's base frame, :func:`delta_ref_frame`); None is the world.
    Both delta parts are rotated out of it: ``dpos_w = F @ dpos`` and
    ``R_delta_w = F @ R(daxisangle) @ F^T``, which is what 1.5's OSC computes in its base
    frame and then maps to the world.
    """
    delta = np.asarray(delta, dtype=np.float64)
    clipped = np.clip(delta, -1.0, 1.0)
    dpos = clipped[:, 0:3] * pos_scale
    r_now = quat_to_matrix(np.asarray(eef_quat, dtype=np.float64))
    r_delta = axis_angle_to_matrix(clipped[:, 3:6] * rot_scale)
    if frame_rot is not None:
        frame_rot = np.asarray(frame_rot, dtype=np.float64)
        dpos = np.einsum("tij,tj->ti", frame_rot, dpos)
        r_delta = frame_rot @ r_delta @ np.swapaxes(frame_rot, -1, -2)
    target_pos = eef_pos + dpos
    rot6d = matrix_to_rot6d(r_delta @ r_now)
    return np.concatenate([target_pos, rot6d, clipped[:, 6:7]], axis=-1)


def env_args(f: h5py.File) -> dict:
    """``data.attrs["env_args"]`` parsed (robomimic's environment metadata), or {}."""
    raw = f["data"].attrs.get("env_args") if "data" in f else None
    if raw is None:
        return {}
    try:
        parsed = json.loads(raw if isinstance(raw, str) else bytes(raw).decode())
    except (ValueError, AttributeError, TypeError):
        return {}
    return parsed if isinstance(parsed, dict) else {}


def embodiment(f: h5py.File) -> dict:
    """The robot, the frame of the file's poses and actions, and the control rate they
    were recorded at: ``{"robot", "frame", "rate_hz"}``, each None where the file does not
    say. focuspool's own files say so in ``env_args["focuspool"]`` (a simulator
    collection acts in the world at the simulator's rate); robomimic files name the robot
    and control frequency in ``env_kwargs`` and act in the world."""
    args = env_args(f)
    fp = args.get("focuspool") if isinstance(args.get("focuspool"), dict) else {}
    kwargs = args.get("env_kwargs") if isinstance(args.get("env_kwargs"), dict) else {}
    robots = kwargs.get("robots")
    robot = fp.get("robot") or (robots[0] if isinstance(robots, list) and robots else robots)
    rate = fp.get("rate_hz", kwargs.get("control_freq"))
    return {"robot": None if robot is None else str(robot), "frame": str(fp.get("frame", "world")),
            "rate_hz": None if rate is None else float(rate)}


def _controller_configs(args: dict) -> dict:
    kwargs = args.get("env_kwargs", {})
    ctrl = kwargs.get("controller_configs", {}) if isinstance(kwargs, dict) else {}
    return ctrl if isinstance(ctrl, dict) else {}


def _arm_controller(args: dict) -> dict:
    """The arm's controller config from parsed ``env_args``: robosuite <= 1.4 keeps it as
    ``controller_configs`` itself, 1.5 under ``controller_configs.body_parts.right``."""
    ctrl = _controller_configs(args)
    if not ctrl:
        return {}
    parts = ctrl.get("body_parts")
    if isinstance(parts, dict):
        right = parts.get("right", {})
        return right if isinstance(right, dict) else {}
    return ctrl


def _declared_absolute(arm: dict) -> bool:
    """Whether the arm's controller config says it took absolute commands (robosuite <= 1.4
    ``control_delta: false``, 1.5 ``input_type: "absolute"``), as in Diffusion Policy's
    converted ``*_abs.hdf5`` files: 7-d but not deltas."""
    return arm.get("control_delta") is False or arm.get("input_type") == "absolute"


def _limits(value, n: int) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    return np.full(n, float(arr[0])) if arr.size == 1 else arr if arr.size == n else None


def delta_scales(f: h5py.File) -> tuple[float, float, str]:
    """``(pos_scale, rot_scale, where from)`` of a delta-OSC file: the controller's
    ``output_max`` in ``env_args`` where it says, else robosuite's defaults (0.05 m,
    0.5 rad). Limits this conversion cannot express (an input range other than [-1, 1],
    asymmetric or per-axis output limits) are refused, naming them."""
    return _delta_scales(_arm_controller(env_args(f)), f.filename)


def _delta_scales(arm: dict, filename: str) -> tuple[float, float, str]:
    try:
        out_max, out_min = _limits(arm.get("output_max"), 6), _limits(arm.get("output_min"), 6)
        in_max, in_min = _limits(arm.get("input_max"), 6), _limits(arm.get("input_min"), 6)
    except (TypeError, ValueError) as exc:
        raise DemoFileError(f"{filename}: its controller's limits in env_args are not numbers: {exc}") from None
    if out_max is None:
        return DEFAULT_POS_SCALE, DEFAULT_ROT_SCALE, "robosuite's defaults (env_args gives no output_max)"
    unsupported = []
    if (in_max is not None and not np.allclose(in_max, 1.0)) or (in_min is not None and not np.allclose(in_min, -1.0)):
        unsupported.append(f"input range {arm.get('input_min')}..{arm.get('input_max')} (only -1..1)")
    if out_min is not None and not np.allclose(out_min, -out_max):
        unsupported.append(f"asymmetric output limits {arm.get('output_min')}..{arm.get('output_max')}")
    if not (np.allclose(out_max[:3], out_max[0]) and np.allclose(out_max[3:], out_max[3])):
        unsupported.append(f"per-axis output limits {arm.get('output_max')}")
    if unsupported:
        raise DemoFileError(f"{filename}: its controller's {'; '.join(unsupported)}: the delta conversion "
                            "supports one position and one rotation limit, symmetric, for inputs in [-1, 1]")
    return float(out_max[0]), float(out_max[3]), "the controller's output_max in env_args"


DELTA_FRAMES = ("auto", "world", "base")


def delta_ref_frame(f: h5py.File, override: str = "auto") -> tuple[str, str]:
    """The frame a delta-OSC file's actions were commanded in: ``("world", why)`` or
    ``("base", why)``. robosuite <= 1.4 (robomimic's and MimicGen's files) takes deltas in
    the world frame, whatever else its config says; 1.5's OSC takes them in the arm's
    reference frame (its ``input_ref_frame``, "base" by default): the site
    ``robot0_right_center``, which sits on the base for most arms and on the link that
    joint 1 turns for some (IIWA, xArm7). ``env_version`` names the robosuite that wrote
    the file, which for a file re-processed under 1.5 is not the one that ran the
    actions: ``override`` ("world" or "base") then says which it was."""
    return _delta_ref_frame(env_args(f), f.filename, override)


def _delta_ref_frame(args: dict, filename: str, override: str = "auto") -> tuple[str, str]:
    if override not in DELTA_FRAMES:
        raise ValueError(f"delta frame must be one of {DELTA_FRAMES}, got {override!r}")
    if override != "auto":
        return override, "delta_frame set by the user"
    version = str(args.get("env_version") or "")
    m = re.match(r"(\d+)\.(\d+)", version)
    release = (int(m.group(1)), int(m.group(2))) if m else None
    if release is not None and release < (1, 5):  # no input_ref_frame before 1.5: always the world
        return "world", f"robosuite {version}"
    declared = _arm_controller(args).get("input_ref_frame")
    if declared is not None:
        if declared not in ("world", "base"):
            raise DemoFileError(f"{filename}: its controller's input_ref_frame {declared!r} is neither "
                                "'world' nor 'base'")
        return str(declared), "the controller's input_ref_frame in env_args"
    if isinstance(_controller_configs(args).get("body_parts"), dict):
        return "base", "robosuite 1.5's controller layout, whose OSC default is the base frame"
    if release is not None:
        return "base", f"robosuite {version}, whose OSC default is the base frame"
    return "world", "no env_version (taken as robosuite <= 1.4)"


# How far robot0_eef_quat may be from the grip site the states replay to before it is
# taken for another frame (robosuite's hand body sits 90 degrees away; rounding is ~1e-6).
SITE_CHECK_DEG = 5.0


def eef_quat_frame(f: h5py.File) -> tuple[str, str]:
    """Which frame ``obs/robot0_eef_quat`` describes: ``("site", why)`` or ``("body", why)``.

    The OSC controller tracks the gripper's grip *site*, and so do this project's
    simulator and files. robosuite up to 1.5 (every release so far) reports the hand
    *body's* orientation under ``robot0_eef_quat`` instead: for the Panda it sits 90
    degrees about the tool axis from the site. Files written by focuspool say so in
    ``env_args["focuspool"]``; other files are taken by their ``env_version``."""
    return _eef_quat_frame(env_args(f))


def _eef_quat_frame(args: dict) -> tuple[str, str]:
    if "focuspool" in args:
        return "site", "written by focuspool"
    if not args:
        return "site", "no env_args: provenance unknown, robot0_eef_quat taken as the grip site"
    version = str(args.get("env_version") or "")
    m = re.match(r"(\d+)\.(\d+)", version)
    if m and (int(m.group(1)), int(m.group(2))) > (1, 5):
        return "site", f"robosuite {version}"
    why = f"robosuite {version}" if version else "env_args without env_version (taken as robosuite <= 1.5)"
    return "body", why + ": robot0_eef_quat is the hand body's orientation, not the grip site's"


def _model_xml(demo: h5py.Group) -> str | None:
    """The demo's MuJoCo model XML: ``attrs["model_file"]`` (robomimic), or a dataset of
    that name (focuspool, for scenes over the 64 KiB attribute limit)."""
    raw = demo.attrs.get("model_file")
    if raw is None and "model_file" in demo:
        raw = demo["model_file"][()]
    if raw is None:
        return None
    return raw if isinstance(raw, str) else bytes(raw).decode()


def _image_hw(obs: h5py.Group, cam: str) -> tuple[int, int] | None:
    key = f"{cam}_image"
    if key not in obs or obs[key].ndim != 4:
        return None
    return int(obs[key].shape[1]), int(obs[key].shape[2])


def _replay_mismatch(replay, eef_pos: np.ndarray) -> str | None:
    """Why a replay does not belong to a demo's observations, or None."""
    if replay.site_pos is None:
        return "the model XML has no grip site (gripper0_[right_]grip_site)"
    if replay.site_pos.shape[0] != eef_pos.shape[0]:
        return f"its states have {replay.site_pos.shape[0]} frames, its obs {eef_pos.shape[0]}"
    err = float(np.abs(replay.site_pos - eef_pos).max())
    if err > 2e-3:  # eef_pos is the grip site in every robosuite version
        return (f"its states replay to a grip site up to {1000 * err:.1f} mm from robot0_eef_pos (a model XML "
                "that does not belong to these states?)")
    return None


def read_episode(
    f: h5py.File,
    name: str,
    action_mode: str = "absolute",
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    pos_scale: float | None = None,
    rot_scale: float | None = None,
    derive_geometry: bool = True,
    cache_dir: str | None = None,
    delta_frame: str = "auto",
) -> Episode:
    """One demo. ``derive_geometry``: for a demo without a ``camera`` group, replay its
    MuJoCo states through its model XML to recover the camera matrices (and, where
    needed, the grip-site orientation); False leaves such a demo without targets. A file
    that focuspool did not write has its grip-site orientation checked against such a
    replay too. ``cache_dir`` keeps replays (see :func:`replay.replay_cached`); a replay
    that fails leaves the demo without targets, saying why, unless the orientation
    needed it. ``pos_scale`` / ``rot_scale`` (delta actions): None takes them from the
    file (:func:`delta_scales`). ``delta_frame``: see :func:`delta_ref_frame`; base-frame
    deltas need the replay, and a demo whose replay cannot give that frame is refused."""
    if action_mode not in ACTION_MODES:
        raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
    key = f"data/{name}"
    if key not in f:
        raise DemoFileError(f"missing key '/{key}'")
    demo = f[key]
    if "obs" not in demo:
        raise DemoFileError(f"missing key '{demo.name}/obs'")
    obs = demo["obs"]
    eef_pos = _read(obs, "robot0_eef_pos", (None, 3), np.float64)
    T = eef_pos.shape[0]
    if T == 0:
        raise DemoFileError(f"'{demo.name}' has no frames")
    eef_quat = _read(obs, "robot0_eef_quat", (T, 4), np.float64)
    gripper_qpos = _read(obs, "robot0_gripper_qpos", (T, None), np.float64)
    joint_vel = _read(obs, "robot0_joint_vel", (T, None), np.float64)
    if "num_samples" in demo.attrs and int(demo.attrs["num_samples"]) != T:
        raise DemoFileError(
            f"'{demo.name}' attr num_samples={int(demo.attrs['num_samples'])} but obs have {T} frames"
        )

    args = env_args(f)  # parsed once: every provenance rule below reads it
    arm = _arm_controller(args)
    if action_mode == "delta" and _declared_absolute(arm):
        raise DemoFileError(
            f"{f.filename}: env_args declares an absolute controller, so the 7-d '{demo.name}/actions' "
            "are absolute pos | axis-angle | gripper, not deltas; that form is not supported"
        )
    # MuJoCo replay: needed for camera matrices the file lacks, or for the grip-site
    # orientation where the file reports the hand body's; and, where the site frame is only
    # inferred (no focuspool provenance), to check that inference against the states.
    # And for robosuite 1.5's base-frame deltas, the base's orientation.
    frame, frame_why = _eef_quat_frame(args)
    ref_frame, ref_why = (_delta_ref_frame(args, f.filename, delta_frame) if action_mode == "delta"
                          else ("world", ""))
    need_geometry = "camera" not in demo and derive_geometry
    need_site = frame == "body" and "robot0_eef_quat_site" not in obs
    check_site = frame == "site" and "focuspool" not in args
    need_origin = ref_frame == "base"
    if need_origin and arm.get("interpolation") not in (None, "null"):
        # robosuite 1.5 hands the interpolator the base-frame goal as if it were a world one
        raise DemoFileError(f"{f.filename}: base-frame deltas through the controller's interpolator "
                            f"({arm.get('interpolation')!r}) are not supported")
    # where the base frame is what makes a failed replay fatal, the refusal names the way out
    hint = "; if its deltas were commanded in the world frame (robosuite <= 1.4), set delta_frame=world"
    replay, replay_why = None, ""
    xml = _model_xml(demo)
    if need_geometry or need_site or check_site or need_origin:
        if "states" not in demo or xml is None:
            replay_why = "no MuJoCo states and model XML (data/<demo>/states, attrs['model_file']) to replay"
        else:
            hws = {c: hw for c in cameras if (hw := _image_hw(obs, c)) is not None} if need_geometry else {}
            try:
                replay = replay_cached(xml, require_finite(demo["states"][()], f"{demo.name}/states"), hws,
                                       cache_dir)
            except ReplayError as exc:
                if need_site or need_origin:  # the actions cannot be put in the controller's frame without it
                    raise DemoFileError(f"'{demo.name}': cannot replay its MuJoCo states: {exc}"
                                        f"{'' if need_site else hint}") from exc
                replay_why = f"cannot replay its MuJoCo states: {exc}"  # the targets (and the check) go
            problem = None if replay is None else _replay_mismatch(replay, eef_pos)
            if problem is not None:
                if need_geometry or need_site or need_origin:  # matrices or a frame from it would be wrong
                    # (matrices from a replay that does not fit would be wrong whatever the frame)
                    raise DemoFileError(f"'{demo.name}': {problem}"
                                        f"{hint if need_origin and not (need_geometry or need_site) else ''}")
                replay, replay_why = None, problem  # only the check wanted it: the check goes
    if (need_origin and delta_frame == "auto" and replay is not None and replay.origin_rot is None
            and replay.site_name == "gripper0_grip_site"):
        # robosuite <= 1.4's model (its grip site's name, no arm frame site) re-processed under
        # 1.5, which wrote 1.5's env_args: its actions ran under 1.4, in the world frame
        ref_frame, need_origin = "world", False
        ref_why = (f"{ref_why} by env_args, but the model XML is robosuite <= 1.4's (gripper0_grip_site, no "
                   f"{ARM_ORIGIN_SITE}), whose OSC takes world-frame deltas")

    orientation_source = f"robot0_eef_quat (grip site; {frame_why})"
    if check_site and replay is not None:
        off = float(np.degrees(rotation_angle(quat_to_matrix(eef_quat), replay.site_rot).max()))
        if off > SITE_CHECK_DEG:  # the inference was wrong: the states say where the site is
            eef_quat = matrix_to_quat(replay.site_rot)
            orientation_source = (f"grip site from the MuJoCo states (robot0_eef_quat is up to {off:.0f} degrees "
                                  f"from it, although {frame_why})")
        else:
            orientation_source = f"robot0_eef_quat (grip site; {frame_why}; checked against the MuJoCo states)"
    elif check_site:
        orientation_source = f"robot0_eef_quat (grip site; {frame_why}; not checked: {replay_why})"
    elif frame == "body":
        if "robot0_eef_quat_site" in obs:
            eef_quat = _read(obs, "robot0_eef_quat_site", (T, 4), np.float64)
            orientation_source = f"robot0_eef_quat_site ({frame_why})"
        elif replay is not None:
            eef_quat = matrix_to_quat(replay.site_rot)
            orientation_source = f"grip site from the MuJoCo states ({frame_why})"
        else:
            raise DemoFileError(
                f"{f.filename}: {frame_why}; the controller tracks the grip site, and '{demo.name}' has neither "
                f"robot0_eef_quat_site nor MuJoCo states and a model XML to convert it")

    if "actions" not in demo:
        raise DemoFileError(f"missing key '{demo.name}/actions'")
    raw = require_finite(demo["actions"][()], f"{demo.name}/actions")
    if action_mode == "absolute":
        if raw.shape != (T, ACTION_DIM):
            hint = " (7-d delta OSC actions: use action_mode='delta')" if raw.shape == (T, DELTA_ACTION_DIM) else ""
            raise DemoFileError(f"'{demo.name}/actions' has shape {raw.shape}, expected ({T}, {ACTION_DIM}){hint}")
        action = raw.astype(np.float64)
        action_source = "absolute 10-d targets"
    else:
        if raw.shape != (T, DELTA_ACTION_DIM):
            raise DemoFileError(
                f"'{demo.name}/actions' has shape {raw.shape}, expected ({T}, {DELTA_ACTION_DIM}) for action_mode='delta'"
            )
        scale_why = "given"
        if pos_scale is None or rot_scale is None:  # given ones win, even over limits the file could not give
            file_pos, file_rot, scale_why = _delta_scales(arm, f.filename)
            pos_scale = file_pos if pos_scale is None else pos_scale
            rot_scale = file_rot if rot_scale is None else rot_scale
        frame_rot = None
        if ref_frame == "world":
            where = f"in the world frame ({ref_why})"
        else:
            # Which pose the arm's frame has is the model's business (a turned base; a site on
            # the link joint 1 turns): only the replay knows, and a guess would be silently wrong.
            why_not = (replay_why if replay is None else
                       f"the model XML has no site {ARM_ORIGIN_SITE}" if replay.origin_rot is None else "")
            if why_not:
                raise DemoFileError(
                    f"'{demo.name}': its delta actions are in the arm's base frame ({ref_why}), whose orientation "
                    f"comes from replaying the MuJoCo states, and {why_not}; if they were commanded in the world "
                    "frame (robosuite <= 1.4), set delta_frame=world")
            frame_rot = replay.origin_rot
            turned = float(np.degrees(rotation_angle(frame_rot, np.eye(3)).max())) > 0.1
            where = (f"in the base frame ({ref_why}), rotated into the world by {ARM_ORIGIN_SITE} replayed from the "
                     "MuJoCo states" + ("" if turned else ", which has the world's orientation here"))
        action = delta_to_absolute(raw, eef_pos, eef_quat, pos_scale, rot_scale, frame_rot)
        action_source = f"delta OSC {where}; limits {pos_scale:g} m, {rot_scale:g} rad ({scale_why})"

    intrinsics: dict[str, np.ndarray] = {}
    extrinsics: dict[str, np.ndarray] = {}
    geometry_source = "file"
    if "camera" in demo:
        for cam in cameras:
            if cam not in demo["camera"]:
                raise DemoFileError(f"missing key '{demo.name}/camera/{cam}'")
            g = demo["camera"][cam]
            intrinsics[cam] = _read(g, "intrinsics", (3, 3), np.float64)
            extrinsics[cam] = _read(g, "extrinsics", (T, 4, 4), np.float64)
    elif replay is not None and replay.extrinsics and need_geometry:
        intrinsics, extrinsics = replay.intrinsics, replay.extrinsics
        geometry_source = "derived from MuJoCo states"
        if replay.missing_assets:
            geometry_source += (f" (model compiled without {len(replay.missing_assets)} asset file(s) missing "
                                "here; cameras and the grip site do not depend on them)")
    else:  # robomimic / MimicGen files without states, recordings from an uncalibrated camera
        if not derive_geometry:
            replay_why = "derivation from MuJoCo states turned off"
        geometry_source = "none: " + (replay_why or "no camera group and no images to size the cameras by")

    return Episode(
        name=name,
        state=policy_state(eef_pos, eef_quat, gripper_qpos),
        action=action.astype(np.float32),
        eef_pos=eef_pos,
        gripper_cmd=action[:, 9].copy(),
        joint_vel=joint_vel,
        intrinsics=intrinsics,
        extrinsics=extrinsics,
        geometry_source=geometry_source,
        orientation_source=orientation_source,
        action_source=action_source,
    )


def read_episodes(
    path: str,
    split: str | None = "train",
    action_mode: str = "absolute",
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    pos_scale: float | None = None,
    rot_scale: float | None = None,
    cache_dir: str | None = None,
    delta_frame: str = "auto",
) -> list[Episode]:
    """Every episode of ``split`` (see :func:`demo_names`), images excluded."""
    with h5py.File(path, "r") as f:
        return [
            read_episode(f, name, action_mode, cameras, pos_scale, rot_scale, cache_dir=cache_dir,
                         delta_frame=delta_frame)
            for name in demo_names(f, split)
        ]


def check_images(f: h5py.File, names: Sequence[str], cam: str, min_hw: int = 0) -> tuple[int, int]:
    """Check ``obs/<cam>_image`` of every demo: (T, H, W, 3) uint8 with one (H, W)."""
    hw = None
    for name in names:
        obs = f[f"data/{name}/obs"]
        key = f"{cam}_image"
        if key not in obs:
            raise DemoFileError(f"missing key '{obs.name}/{key}'")
        ds = obs[key]
        T = obs["robot0_eef_pos"].shape[0]
        if ds.ndim != 4 or ds.shape[0] != T or ds.shape[3] != 3:
            raise DemoFileError(f"'{ds.name}' has shape {ds.shape}, expected ({T}, H, W, 3)")
        if ds.dtype != np.uint8:
            raise DemoFileError(f"'{ds.name}' has dtype {ds.dtype}, expected uint8")
        if hw is None:
            hw = (int(ds.shape[1]), int(ds.shape[2]))
        elif hw != (ds.shape[1], ds.shape[2]):
            raise DemoFileError(f"'{ds.name}' is {ds.shape[1:3]}, other demos are {hw}")
        if min(hw) < min_hw:
            raise DemoFileError(f"'{ds.name}' is {hw}, smaller than the crop {min_hw}")
    if hw is None:
        raise DemoFileError("no demos to read images from")
    return hw
