"""The simulated twin: robosuite's XArm7 in a tabletop scene behind the same
:class:`clients.xarm.backend.ArmBackend` interface as the real arm, with the same
two camera roles (a fixed third-person view, ``agentview``, and the eye-in-hand
view, ``robot0_eye_in_hand``).

Each :meth:`SimXArmBackend.servo` call is one robosuite control step (1/20 s of
simulated time, robosuite's control rate, which is therefore this backend's
servo rate), so with the streamer calling it at that rate in wall-clock time the
simulation runs in real time and the whole loop (executor, safety layer,
watchdog) meets the same timing as on the arm. Poses are in robosuite's world
frame and observations follow ``clients.sim.env`` exactly, so a policy trained on
``focuspool-collect --robot XArm7`` demonstrations runs here unchanged.

MuJoCo's offscreen GL context belongs to one thread, so every call into the
simulator runs on this backend's own worker thread; readers get the state and
frames cached after the last step.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .. import rotation
from ..frames import RigidFrame
from ..sim.env import CAMERAS, CONTROL_FREQ, SimEnv, make_env, policy_state_dict
from .backend import ArmBackend, ArmError, ArmState, CameraFrame


class SimXArmBackend(ArmBackend):
    name = "xarm7-sim"
    servo_rate_hz = float(CONTROL_FREQ)
    robot = "XArm7"
    frame = "base"
    gripper_state = "sum of |finger joint positions| (robosuite XArm7 gripper)"

    def __init__(self, task: str = "lift", image_size: int = 84, seed: int = 0, horizon: int | None = None):
        self.task = task
        self.image_size = int(image_size)
        self.seed = int(seed)
        self.horizon = horizon
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="xarm-sim")
        self._lock = threading.Lock()
        self.env: SimEnv | None = None
        #: the arm's base in robosuite's world (read from the scene at connect)
        self.base = RigidFrame.identity()
        self._obs: dict | None = None
        self._geometry: dict = {}
        self._gripper = -1.0
        self._stopped = False
        self._frame_id = 0
        self.steps = 0
        self.success = False

    def _on_sim(self, fn, *args):
        return self._pool.submit(fn, *args).result()

    def run_in_sim(self, fn, *args):
        """``fn(*args)`` on the simulator's own thread, between two steps (a scripted
        driver reading the scene must not race a step under way)."""
        return self._on_sim(fn, *args)

    # -- ArmBackend --------------------------------------------------------------------------
    def connect(self) -> None:
        if self.env is None:
            self.env = self._on_sim(lambda: make_env(self.task, "XArm7", image_size=self.image_size,
                                                     horizon=self.horizon))
            robot = self.env.raw.robots[0]
            self.base = RigidFrame(np.array(robot.base_pos, dtype=np.float64),
                                   np.array(robot.base_ori, dtype=np.float64))
        self.reset(self.seed)

    def reset(self, seed: int) -> None:
        """A new scene from ``seed`` (the same seed gives the same scene)."""
        def run():
            obs = self.env.reset(seed)
            self._cache(obs)

        self.seed = int(seed)
        self._on_sim(run)
        with self._lock:
            self._stopped = False
            self._gripper = -1.0
            self.steps, self.success = 0, False

    def enable(self) -> None:
        if self.env is None:
            raise ArmError("connect() first")
        with self._lock:
            self._stopped = False

    def _cache(self, obs: dict) -> None:
        geometry = self.env.camera_geometry()
        with self._lock:
            self._obs = obs
            self._geometry = geometry
            self._frame_id += 1

    def state(self) -> ArmState:
        return self._state_of(self.world_observation(), time.time())

    #: the xArm7's reach (m) from its shoulder, joint 2's axis SHOULDER_M above the base
    REACH_M, SHOULDER_M = 0.70, 0.267

    @property
    def controller(self) -> dict:
        """What the twin reports in place of a controller's identity."""
        import robosuite

        return {"firmware": f"simulated (robosuite {robosuite.__version__})", "serial_number": "sim", "axes": 7}

    def reachable(self, pos: np.ndarray, rot: np.ndarray) -> str | None:
        """Why a pose is out of reach (None when it is not): beyond REACH_M of the shoulder."""
        dist = float(np.linalg.norm(np.asarray(pos) - [0.0, 0.0, self.SHOULDER_M]))
        return None if dist <= self.REACH_M else f"{dist:.3f} m from the shoulder, beyond {self.REACH_M:g} m"

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The arm's joint ranges (rad), from the simulated model."""
        model, robot = self.env.raw.sim.model, self.env.raw.robots[0]
        ranges = np.array([model.jnt_range[model.joint_name2id(n)] for n in robot.robot_joints], dtype=np.float64)
        return ranges[:, 0], ranges[:, 1]

    def world_observation(self) -> dict:
        """The last step's observation as ``clients.sim.env`` gives it, in robosuite's
        world frame (for a scripted driver that reads the scene; a policy gets
        :meth:`state` and the cameras, in the base frame)."""
        with self._lock:
            obs = self._obs
        if obs is None:
            raise ArmError("connect() first")
        return obs

    def _state_of(self, obs: dict, stamp: float) -> ArmState:
        parts = policy_state_dict(obs)
        pos, rot = self.base.pose_to_child(obs["robot0_eef_pos"], rotation.quat_to_matrix(obs["robot0_eef_quat"]))
        return ArmState(pos=pos, rot=rot, gripper=float(parts["gripper"][0]),
                        joint_pos=np.asarray(obs["robot0_joint_pos"]).copy(),
                        joint_vel=np.asarray(obs["robot0_joint_vel"]).copy(),
                        timestamp=stamp)

    def servo(self, pos: np.ndarray, rot: np.ndarray) -> None:
        with self._lock:
            if self._stopped:
                raise ArmError("the arm is stopped; enable() it first")
            grip = self._gripper
        pos, rot = self.base.pose_to_parent(pos, rot)
        action = np.concatenate([pos, rotation.matrix_to_axis_angle(rot), [grip]])

        def run():
            obs, _, _, info = self.env.step_raw7(action)
            self._cache(obs)
            return bool(info["success"])

        success = self._on_sim(run)
        with self._lock:
            self.steps += 1
            self.success = self.success or success

    def gripper(self, command: float) -> None:
        with self._lock:
            self._gripper = float(np.clip(command, -1.0, 1.0))

    def stop(self) -> None:
        # The simulated arm stops where it is: no further steps are taken.
        with self._lock:
            self._stopped = True

    @property
    def is_stopped(self) -> bool:
        with self._lock:
            return self._stopped

    def teach(self, on: bool) -> None:
        if on:
            raise ArmError("hand guiding (teach mode) needs the real arm; in simulation drive the arm with "
                           "--driver waypoints or a policy")

    def close(self) -> None:
        if self.env is not None:
            env, self.env = self.env, None
            self._on_sim(env.close)
        self._pool.shutdown(wait=True)

    # -- cameras -----------------------------------------------------------------------------
    def cameras(self) -> dict[str, "SimCamera"]:
        return {role: SimCamera(self, role) for role in CAMERAS}

    def snapshot(self, roles) -> tuple[dict[str, CameraFrame], ArmState]:
        """Every camera's frame and the arm state of one and the same simulation step."""
        with self._lock:
            obs, geometry, frame_id = self._obs, self._geometry, self._frame_id
        # Stamped when read: between steps the simulated world does not move, so what
        # is read is the world as it is now (also in a dry run, where nothing steps).
        stamp = time.time()
        if obs is None:
            raise ArmError("connect() first")
        frames = {r: CameraFrame(image=obs[f"{r}_image"], timestamp=stamp, frame_id=frame_id,
                                 intrinsics=geometry[r][0], extrinsics=self.base.extrinsics_to_child(geometry[r][1]))
                  for r in roles}
        return frames, self._state_of(obs, stamp)


class SimCamera:
    """One of the simulator's two camera roles, rendered after every step."""

    def __init__(self, backend: SimXArmBackend, role: str):
        self.backend, self.role = backend, role

    def read(self) -> CameraFrame:
        frames, _ = self.backend.snapshot((self.role,))
        return frames[self.role]

    def intrinsics(self) -> np.ndarray | None:
        return self.read().intrinsics

    def extrinsics(self, state: ArmState) -> np.ndarray | None:
        return self.read().extrinsics

    def close(self) -> None:
        pass
