"""The one simulator environment factory: collection, evaluation and the simulator
client all build their robosuite environments through :func:`make_env`.

Control is robosuite's BASIC composite controller with the right arm's OSC set to
absolute world-frame targets, so the 7-d robosuite action is
``pos (3) | axis-angle (3) | gripper (1)`` in the world frame. The policy speaks the
project's 10-d action ``pos (3) | rot6d (6) | gripper (1)`` (docs/architecture.md);
:meth:`SimEnv.step` converts with ``clients.rotation`` (numpy: the simulator needs no
torch, so a simulated robot runs with the client package and its ``sim`` extra).

Observations are exactly the ``obs`` keys of the demonstration file. Images are
rendered by this module (not by robosuite's camera observables) right after the
state they show has been computed, so an image, ``robot0_eef_*`` and
:meth:`SimEnv.camera_geometry` always describe the same instant.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import copy  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402

#: what robosuite says on every import and every env built that means nothing to a user
#: of this project (a private macro file, optional robot models and IK it does not use,
#: the controller file it loads): dropped unless FOCUSPOOL_DEBUG=1 (the commands' --debug
#: shows tracebacks; this needs the variable, since robosuite logs it at import). Its other
#: warnings still show.
ROBOSUITE_NOISE = ("No private macro file found", "It is recommended to use a private macro file",
                   "To setup, run:", "Could not import robosuite_models", "Could not load the mink-based",
                   "Loading controller configuration from")


def _quiet_robosuite(record: logging.LogRecord) -> bool:
    debug = os.environ.get("FOCUSPOOL_DEBUG", "") not in ("", "0")
    return debug or not str(record.msg).startswith(ROBOSUITE_NOISE)


# a filter on robosuite's own logger, set before its import logs anything
logging.getLogger("robosuite_logs").addFilter(_quiet_robosuite)
from typing import Any  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import robosuite  # noqa: E402
import robosuite.macros as macros  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402
from robosuite.models.grippers import XArm7Gripper  # noqa: E402
from robosuite.utils import transform_utils as T  # noqa: E402

from clients import layout, rotation  # noqa: E402
from clients.sim import geometry  # noqa: E402
from clients.sim import tasks as _tasks  # noqa: E402,F401  (registers StackThree with robosuite)

# Upright images for anything that still uses robosuite's own camera observables
# (e.g. the simulator client); this module flips its own renders explicitly.
macros.IMAGE_CONVENTION = "opencv"

#: project task name -> robosuite environment name
TASKS: dict[str, str] = {
    "lift": "Lift",
    "stack": "Stack",
    "pickplacecan": "PickPlaceCan",
    "square": "NutAssemblySquare",
    "stack_three": "StackThree",
}
ROBOTS: tuple[str, ...] = ("Panda", "XArm7")
CAMERAS = layout.CAMERAS
#: steps at 20 Hz; generous for the scripted experts, which finish well inside them
DEFAULT_HORIZONS: dict[str, int] = {
    "lift": 200,
    "stack": 400,
    "pickplacecan": 400,
    "square": 400,
    "stack_three": 600,
}
CONTROL_FREQ = 20
#: seed used when the robosuite model is built (fixes model-level randomness such
#: as Lift's cube size); the per-episode scene comes from ``reset(seed)``
MODEL_SEED = 0

OBS_STATE_KEYS: tuple[str, ...] = (
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
    "robot0_joint_pos",
    "robot0_joint_vel",
    "object",
)
IMAGE_KEYS: tuple[str, ...] = tuple(f"{cam}_image" for cam in CAMERAS)


# --------------------------------------------------------------------- names
def canonical_task(task: str) -> str:
    """Project task key for a case-insensitive project or robosuite task name."""
    key = task.strip().lower().replace("-", "_")
    if key in TASKS:
        return key
    for name, env_name in TASKS.items():
        if key in (env_name.lower(), name.replace("_", "")):
            return name
    raise ValueError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")


def canonical_robot(robot: str) -> str:
    for name in ROBOTS:
        if robot.strip().lower() == name.lower():
            return name
    raise ValueError(f"unknown robot {robot!r}; choose one of {', '.join(ROBOTS)}")


# ------------------------------------------------------------- controllers
def controller_config(robot: str) -> dict:
    """BASIC composite controller, right arm OSC with absolute world-frame input."""
    cfg = load_composite_controller_config(controller="BASIC", robot=canonical_robot(robot))
    # Single-arm fixed-base robots only use the right arm; dropping the other parts
    # keeps robosuite from warning about each of them on every construction.
    cfg["body_parts"] = {"right": cfg["body_parts"]["right"]}
    arm = cfg["body_parts"]["right"]
    arm["input_type"] = "absolute"
    arm["input_ref_frame"] = "world"
    return cfg


# ------------------------------------------------------ action conversions
def action10_to_raw7(action10) -> np.ndarray:
    """``pos | rot6d | gripper`` (..., 10) -> ``pos | axis-angle | gripper`` (..., 7)."""
    a = np.asarray(action10, dtype=np.float64)
    if a.shape[-1] != 10:
        raise ValueError(f"expected a 10-d action, got shape {tuple(a.shape)}")
    return rotation.action10_to_sim7(a)


def raw7_to_action10(raw7) -> np.ndarray:
    """``pos | axis-angle | gripper`` (..., 7) -> ``pos | rot6d | gripper`` (..., 10)."""
    a = np.asarray(raw7, dtype=np.float64)
    if a.shape[-1] != 7:
        raise ValueError(f"expected a 7-d action, got shape {tuple(a.shape)}")
    rot6d = rotation.matrix_to_rot6d(rotation.axis_angle_to_matrix(a[..., 3:6]))
    return np.concatenate((a[..., :3], rot6d, a[..., 6:7]), axis=-1)


def pose_to_action10(pos, rot_matrix, gripper: float) -> np.ndarray:
    """Absolute world-frame target (position, 3x3 rotation, gripper -1..1) as a 10-d action."""
    rot6d = rotation.matrix_to_rot6d(np.asarray(rot_matrix, dtype=np.float64))
    return np.concatenate([np.asarray(pos, dtype=np.float64), rot6d, [float(gripper)]])


def policy_state_dict(obs: dict) -> dict[str, np.ndarray]:
    """The policy's state by key (``clients.layout.state_parts``) from a simulator
    observation: the grip-site pose and the summed finger opening."""
    gripper = np.abs(np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64)).sum(axis=-1, keepdims=True)
    return layout.state_parts(obs["robot0_eef_pos"], rotation.quat_to_matrix(obs["robot0_eef_quat"]), gripper)


def policy_state(obs: dict) -> np.ndarray:
    """The policy's 10-d state vector ``eef_pos | rot6d(eef_quat) | gripper``, float32."""
    return layout.flat_state(policy_state_dict(obs))


# ------------------------------------------------------------ XArm7 fix-up
class _XArm7GripperWithPads(XArm7Gripper):
    """robosuite 1.5.2's XArm7 gripper names finger-pad geoms that its XML does not
    have, so ``_check_grasp`` is always False with it (Stack would then count a cube
    still held above the other as stacked). Same gripper, real pad geom names."""

    @property
    def _important_geoms(self):
        return {
            "left_fingerpad": ["left_finger_pad_1", "left_finger_pad_2"],
            "right_fingerpad": ["right_finger_pad_1", "right_finger_pad_2"],
        }


#: Where the twin's XArm7 wrist camera sits, in the hand frame (``right_hand``: z along the
#: tool axis, the fingers closing along y). robosuite mounts it 5 cm off the axis looking
#: straight along it, where the xArm Gripper's body hides everything but the fingertips
#: (the cube shows as a sliver only once the fingers are around it). The twin puts it on
#: a bracket 10 cm beside the tool axis, across the closing direction, 5 cm down from the
#: flange, looking at the axis 30 cm out: the object sits between the fingers from the
#: hover on, as in the Panda's hand view. docs/xarm.md ("Where the wrist camera goes") says how to mount the real one.
XARM7_WRIST_CAMERA = {"pos": (0.10, 0.0, 0.05), "look_at": (0.0, 0.0, 0.30), "up": (1.0, 0.0, 0.0)}


def look_at_quat(pos, look_at, up) -> np.ndarray:
    """MuJoCo camera orientation (w, x, y, z) in its parent's frame that looks from
    ``pos`` at ``look_at`` (a MuJoCo camera looks along its -z, image up along +y),
    with ``up`` as near the image's up as the view direction allows."""
    forward = np.asarray(look_at, dtype=np.float64) - np.asarray(pos, dtype=np.float64)
    z = -forward / np.linalg.norm(forward)
    x = np.cross(np.asarray(up, dtype=np.float64), z)
    x /= np.linalg.norm(x)
    xyzw = rotation.matrix_to_quat(np.stack([x, np.cross(z, x), z], axis=1))
    return np.concatenate([xyzw[3:], xyzw[:3]])


def _mount_xarm7_wrist_camera(env) -> None:
    model = env.sim.model
    cam = model.camera_name2id("robot0_eye_in_hand")
    model.cam_pos[cam] = XARM7_WRIST_CAMERA["pos"]
    model.cam_quat[cam] = look_at_quat(**XARM7_WRIST_CAMERA)


def _fix_xarm7_grasp_geoms(env) -> None:
    for gripper in env.robots[0].gripper.values():
        if type(gripper) is XArm7Gripper:
            gripper.__class__ = _XArm7GripperWithPads
            names = set(env.sim.model.geom_names)
            missing = [g for group in gripper.important_geoms.values() for g in group if g not in names]
            if missing:  # a different robosuite: leave its gripper as it was
                gripper.__class__ = XArm7Gripper


# ---------------------------------------------------------------- settings
def robosuite_kwargs(task: str, robot: str, *, render: bool, image_size: int, horizon: int) -> dict:
    """The ``robosuite.make`` keyword arguments behind :func:`make_env`."""
    task, robot = canonical_task(task), canonical_robot(robot)
    return dict(
        env_name=TASKS[task],
        robots=robot,
        controller_configs=controller_config(robot),
        has_renderer=False,
        has_offscreen_renderer=bool(render),
        use_camera_obs=False,  # SimEnv renders the cameras itself
        use_object_obs=True,
        reward_shaping=False,
        control_freq=CONTROL_FREQ,
        horizon=int(horizon),
        ignore_done=True,  # SimEnv counts steps against the horizon
        hard_reset=False,  # one model and render context: resets take ms, not seconds
        camera_names=list(CAMERAS),
        camera_heights=int(image_size),
        camera_widths=int(image_size),
        renderer="mujoco",
        seed=MODEL_SEED,
    )


def describe_env(
    task: str,
    robot: str = "Panda",
    *,
    image_size: int = 84,
    fast_render: bool = True,
    horizon: int | None = None,
) -> dict[str, Any]:
    """JSON-ready ``env_args`` for a demo file, without building the env:
    robomimic's ``env_name`` / ``type`` / ``env_kwargs`` plus ``focuspool``, the
    :func:`make_env` arguments that rebuild the environment."""
    task, robot = canonical_task(task), canonical_robot(robot)
    horizon = int(horizon) if horizon else DEFAULT_HORIZONS[task]
    kwargs = robosuite_kwargs(task, robot, render=True, image_size=image_size, horizon=horizon)
    env_name = kwargs.pop("env_name")
    return {
        "env_name": env_name,
        "type": 1,  # robomimic EnvType.ROBOSUITE_TYPE
        "env_kwargs": json.loads(json.dumps(kwargs)),
        "focuspool": {
            "task": task,
            "robot": robot,
            "image_size": int(image_size),
            "fast_render": bool(fast_render),
            "horizon": horizon,
            "cameras": list(CAMERAS),
            "action": "absolute world-frame pos(3) | rot6d(6) | gripper(1)",
            "obs_eef_quat": "grip site (robosuite eef_quat_site), xyzw",
            "model_seed": MODEL_SEED,
            **({"wrist_camera": {k: list(v) for k, v in XARM7_WRIST_CAMERA.items()}} if robot == "XArm7" else {}),
        },
    }


# ------------------------------------------------------------- environment
class SimEnv:
    """A robosuite task behind the project's observation and action conventions.

    Use :func:`make_env` to build one. ``raw`` is the underlying robosuite env.
    """

    def __init__(
        self,
        task: str,
        robot: str = "Panda",
        *,
        render: bool = True,
        image_size: int = 84,
        fast_render: bool = True,
        horizon: int | None = None,
    ):
        self.task = canonical_task(task)
        self.robot = canonical_robot(robot)
        self.render = bool(render)
        self.image_size = int(image_size)
        self.fast_render = bool(fast_render)
        self.horizon = int(horizon) if horizon else DEFAULT_HORIZONS[self.task]
        self.env_name = TASKS[self.task]
        self.robosuite_kwargs = robosuite_kwargs(
            self.task, self.robot, render=self.render, image_size=self.image_size, horizon=self.horizon
        )
        self.raw = robosuite.make(**copy.deepcopy(self.robosuite_kwargs))
        _fix_xarm7_grasp_geoms(self.raw)
        if self.robot == "XArm7":
            _mount_xarm7_wrist_camera(self.raw)
        # robosuite hides its debug sites (grip-site sphere, ...) only on reset();
        # hide them now so a state set before any reset renders like the demos do
        self.raw.visualize(vis_settings={vis: False for vis in self.raw._visualizations})
        self._eef_site = self.raw.robots[0].eef_site_id["right"]
        sim = self.raw.sim
        self._cam_ids = {cam: sim.model.camera_name2id(cam) for cam in CAMERAS}
        if self.render:
            self._setup_rendering()
        self.t = 0
        self.seed: int | None = None

    # -------------------------------------------------------------- render
    def _setup_rendering(self) -> None:
        ctx = self.raw.sim._render_context_offscreen
        if not self.fast_render:
            return  # robosuite's defaults: 640x480 buffer, 4x MSAA, shadows, reflections
        model = self.raw.sim.model
        # Buffer no larger than the image and no multisampling: with a software
        # rasteriser (llvmpipe) these dominate the cost of an 84x84 render.
        model.vis.quality.offsamples = 0
        ctx.gl_ctx.make_current()
        ctx.con.free()
        model.vis.global_.offwidth = self.image_size
        model.vis.global_.offheight = self.image_size
        ctx._set_mujoco_context_and_buffers()
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0  # hidden behind the arena's walls anyway

    def _make_current(self) -> None:
        # robosuite makes a render context current only when creating it: with
        # two rendering envs in one process, the second would otherwise draw the
        # first one's frames with its own context (garbage)
        self.raw.sim._render_context_offscreen.gl_ctx.make_current()

    def _render(self, camera: str) -> np.ndarray:
        self._make_current()
        img = self.raw.sim.render(width=self.image_size, height=self.image_size, camera_name=camera)
        return np.ascontiguousarray(img[::-1])  # OpenGL rows run bottom-up; store upright

    def render_segmentation(self, camera: str) -> np.ndarray:
        """(S, S) int array: MuJoCo geom id per pixel (upright), -1 where no geom."""
        if not self.render:
            raise RuntimeError("render_segmentation needs make_env(..., render=True)")
        self._make_current()
        seg = self.raw.sim.render(
            width=self.image_size, height=self.image_size, camera_name=camera, segmentation=True
        )[::-1]
        ids = np.where(seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 1], -1)
        return np.ascontiguousarray(ids)

    # ---------------------------------------------------------------- core
    def reset(self, seed: int | None = None) -> dict:
        """Start an episode. The same ``seed`` gives the same initial scene (robot
        joint noise and object placement come from the env's seeded generator)."""
        self.seed = None if seed is None else int(seed)
        # Every robosuite sampler holds this very Generator, so reseed it in place.
        self.raw.rng.bit_generator.state = np.random.default_rng(self.seed).bit_generator.state
        self.raw.reset()
        self.t = 0
        return self._observe()

    def step(self, action10) -> tuple[dict, float, bool, dict]:
        """Apply the policy's absolute 10-d action ``pos | rot6d | gripper``."""
        a = np.asarray(action10, dtype=np.float64)
        if a.shape != (10,):
            raise ValueError(f"expected a (10,) action, got {a.shape}")
        return self.step_raw7(action10_to_raw7(a))

    def step_raw7(self, action7) -> tuple[dict, float, bool, dict]:
        """Apply robosuite's absolute 7-d action ``pos | axis-angle | gripper``.

        Returns ``(obs, reward, done, info)``; ``done`` is True once the horizon is
        reached; ``info["success"]`` is the task's success check."""
        a = np.asarray(action7, dtype=np.float64)
        if a.shape != (7,):
            raise ValueError(f"expected a (7,) action, got {a.shape}")
        a = a.copy()
        a[6] = np.clip(a[6], -1.0, 1.0)
        _, reward, _, _ = self.raw.step(a)
        self.t += 1
        obs = self._observe()
        return obs, float(reward), self.t >= self.horizon, {"success": self.is_success()}

    def _observe(self) -> dict:
        sim = self.raw.sim
        # robosuite's lite physics leaves positions one substep stale after
        # mj_step2; recompute kinematics so state, images and cameras agree.
        sim.forward()
        raw = self.raw._get_observations(force_update=True)
        obs: dict[str, np.ndarray] = {}
        if self.render:
            for cam in CAMERAS:
                obs[f"{cam}_image"] = self._render(cam)
        obs["robot0_eef_pos"] = np.array(raw["robot0_eef_pos"], dtype=np.float64)
        # The grip-site orientation is the frame the absolute OSC controller tracks.
        obs["robot0_eef_quat"] = np.array(raw["robot0_eef_quat_site"], dtype=np.float64)
        obs["robot0_gripper_qpos"] = np.array(raw["robot0_gripper_qpos"], dtype=np.float64)
        obs["robot0_joint_pos"] = np.array(raw["robot0_joint_pos"], dtype=np.float64)
        obs["robot0_joint_vel"] = np.array(raw["robot0_joint_vel"], dtype=np.float64)
        obs["object"] = np.array(raw["object-state"], dtype=np.float64)
        return obs

    def is_success(self) -> bool:
        return bool(self.raw._check_success())

    # ------------------------------------------------------------ geometry
    def camera_geometry(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``{camera: (K 3x3, E 4x4)}`` for the current frame and ``image_size``, in the
        convention of :mod:`clients.sim.geometry` (world -> OpenCV camera; integer pixel
        centres in the upright image)."""
        model, data = self.raw.sim.model, self.raw.sim.data
        return {cam: geometry.camera_matrices(model, data, self._cam_ids[cam], self.image_size, self.image_size)
                for cam in CAMERAS}

    def model_xml(self) -> str:
        """The scene's MuJoCo model XML (with :meth:`sim_state` it replays any frame)."""
        return self.raw.sim.model.get_xml()

    def sim_state(self) -> np.ndarray:
        """Flattened MuJoCo state ``[time, qpos, qvel]``."""
        return np.array(self.raw.sim.get_state().flatten(), dtype=np.float64)

    def set_sim_state(self, state) -> dict:
        """Restore a state from :meth:`sim_state` and return its observation."""
        self.raw.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        return self._observe()

    def eef_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Grip-site position and 3x3 rotation (world frame)."""
        data = self.raw.sim.data
        return np.array(data.site_xpos[self._eef_site]), np.array(data.site_xmat[self._eef_site]).reshape(3, 3)

    def _body_pose(self, body_id: int) -> np.ndarray:
        data = self.raw.sim.data
        quat = T.convert_quat(np.array(data.body_xquat[body_id]), to="xyzw")
        return np.concatenate([np.array(data.body_xpos[body_id]), quat])

    def object_poses(self) -> dict[str, np.ndarray]:
        """Ground-truth poses ``pos (3) | quat xyzw (4)`` of the task's objects and
        fixed targets, for scripted experts (never a policy input).

        lift: ``cube``; stack: ``cubeA``, ``cubeB``; stack_three: ``cubeA``,
        ``cubeB``, ``cubeC``; pickplacecan: ``can``, ``target`` (centre of the can's
        bin at the bin floor); square: ``nut``, ``handle`` (grasp site on the nut's
        handle, with the nut's orientation), ``peg``."""
        env, sim = self.raw, self.raw.sim
        if self.task == "lift":
            return {"cube": self._body_pose(env.cube_body_id)}
        if self.task == "stack":
            return {"cubeA": self._body_pose(env.cubeA_body_id), "cubeB": self._body_pose(env.cubeB_body_id)}
        if self.task == "stack_three":
            return {name: self._body_pose(i) for name, i in env.cube_body_ids.items()}
        if self.task == "pickplacecan":
            can = self._body_pose(env.obj_body_id["Can"])
            target = np.concatenate([env.target_bin_placements[env.object_id], [0.0, 0.0, 0.0, 1.0]])
            return {"can": can, "target": target}
        if self.task == "square":
            nut_obj = env.nuts[env.nut_id]
            nut = self._body_pose(env.obj_body_id[nut_obj.name])
            site = sim.model.site_name2id(nut_obj.important_sites["handle"])
            handle = np.concatenate([np.array(sim.data.site_xpos[site]), nut[3:]])
            peg = self._body_pose(env.peg1_body_id)
            return {"nut": nut, "handle": handle, "peg": peg}
        raise AssertionError(self.task)

    def object_half_extents(self) -> dict[str, np.ndarray]:
        """Half sizes (x, y, z) of the boxes the experts stack or lift."""
        env = self.raw
        if self.task == "lift":
            return {"cube": np.array(env.cube.size, dtype=np.float64)}
        if self.task == "stack":
            return {"cubeA": np.array(env.cubeA.size), "cubeB": np.array(env.cubeB.size)}
        if self.task == "stack_three":
            return {n: np.full(3, h) for n, h in _tasks.CUBE_HALF_SIZES.items()}
        return {}

    # ------------------------------------------------------------ metadata
    def env_args(self) -> dict[str, Any]:
        """JSON-ready description of this environment (see :func:`describe_env`)."""
        return describe_env(
            self.task, self.robot, image_size=self.image_size, fast_render=self.fast_render, horizon=self.horizon
        )

    def close(self) -> None:
        if self.raw is None:
            return
        sim = self.raw.sim
        ctx = getattr(sim, "_render_context_offscreen", None) if sim is not None else None
        if ctx is not None:
            # Free the GL objects in our own context, now: robosuite frees them when
            # the render context is garbage-collected, under whatever context is
            # current then, which deletes another live env's textures and buffers.
            ctx.gl_ctx.make_current()
            ctx.con.free()
            ctx.gl_ctx.free()
        self.raw.close()
        self.raw = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __enter__(self) -> "SimEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_env(
    task: str,
    robot: str = "Panda",
    *,
    render: bool = True,
    image_size: int = 84,
    fast_render: bool = True,
    horizon: int | None = None,
) -> SimEnv:
    """Build a :class:`SimEnv` for ``task`` (lift, stack, pickplacecan, square,
    stack_three; case-insensitive) and ``robot`` (Panda, XArm7)."""
    return SimEnv(task, robot, render=render, image_size=image_size, fast_render=fast_render, horizon=horizon)


def make_env_from_args(env_args: dict | str, **overrides) -> SimEnv:
    """Rebuild the environment described by a demo file's ``env_args``."""
    if isinstance(env_args, str):
        env_args = json.loads(env_args)
    fp = env_args["focuspool"]
    kwargs = dict(
        task=fp["task"],
        robot=fp["robot"],
        image_size=fp["image_size"],
        fast_render=fp["fast_render"],
        horizon=fp["horizon"],
    )
    kwargs.update(overrides)
    return make_env(**kwargs)
