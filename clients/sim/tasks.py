"""Tasks the project defines on top of robosuite.

``StackThree``: three cubes on a table; success is cube A (red, smallest) resting
on cube B (green) resting on cube C (blue, largest), with the gripper holding
neither. It follows the idea of MimicGen's Stack Three; the sizes, colours and
placement ranges are this project's choices.

Defining a ``MujocoEnv`` subclass registers it with robosuite (its metaclass adds
every subclass to ``robosuite.environments.base.REGISTERED_ENVS``), so after this
module is imported ``robosuite.make("StackThree", ...)`` works.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from collections import OrderedDict  # noqa: E402

import numpy as np  # noqa: E402
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv  # noqa: E402
from robosuite.models.arenas import TableArena  # noqa: E402
from robosuite.models.objects import BoxObject  # noqa: E402
from robosuite.models.tasks import ManipulationTask  # noqa: E402
from robosuite.utils.mjcf_utils import CustomMaterial  # noqa: E402
from robosuite.utils.observables import Observable, sensor  # noqa: E402
from robosuite.utils.placement_samplers import UniformRandomSampler  # noqa: E402
from robosuite.utils.transform_utils import convert_quat  # noqa: E402

# Half edge lengths (m): the tower gets wider towards the bottom, which keeps it stable.
CUBE_HALF_SIZES = {"cubeA": 0.02, "cubeB": 0.025, "cubeC": 0.03}
_CUBE_LOOK = {
    "cubeA": ("WoodRed", (1, 0, 0, 1)),
    "cubeB": ("WoodGreen", (0, 1, 0, 1)),
    "cubeC": ("WoodBlue", (0, 0, 1, 1)),
}


class StackThree(ManipulationEnv):
    """Stack cube A on cube B on cube C (single arm).

    Accepts every keyword that robosuite's ``ManipulationEnv`` accepts, plus the
    table and reward settings below.
    """

    def __init__(
        self,
        robots,
        table_full_size=(0.8, 0.8, 0.05),
        table_friction=(1.0, 5e-3, 1e-4),
        use_object_obs=True,
        reward_scale=1.0,
        reward_shaping=False,
        placement_initializer=None,
        placement_range=0.1,
        initialization_noise="default",
        **kwargs,
    ):
        self.table_full_size = table_full_size
        self.table_friction = table_friction
        self.table_offset = np.array((0.0, 0.0, 0.8))
        self.use_object_obs = use_object_obs
        self.reward_scale = reward_scale
        self.reward_shaping = reward_shaping
        self.placement_initializer = placement_initializer
        self.placement_range = float(placement_range)
        super().__init__(robots=robots, initialization_noise=initialization_noise, **kwargs)

    # ------------------------------------------------------------------ model
    def _load_model(self):
        super()._load_model()
        robot = self.robots[0]
        robot.robot_model.set_base_xpos(robot.robot_model.base_xpos_offset["table"](self.table_full_size[0]))

        arena = TableArena(
            table_full_size=self.table_full_size,
            table_friction=self.table_friction,
            table_offset=self.table_offset,
        )
        arena.set_origin([0, 0, 0])

        self.cubes = OrderedDict()
        for name, half in CUBE_HALF_SIZES.items():
            texture, rgba = _CUBE_LOOK[name]
            material = CustomMaterial(
                texture=texture,
                tex_name=f"{name}_tex",
                mat_name=f"{name}_mat",
                tex_attrib={"type": "cube"},
                mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"},
            )
            self.cubes[name] = BoxObject(
                name=name, size_min=[half] * 3, size_max=[half] * 3, rgba=list(rgba), material=material
            )
        self.cubeA, self.cubeB, self.cubeC = self.cubes.values()

        objects = list(self.cubes.values())
        if self.placement_initializer is not None:
            self.placement_initializer.reset()
            self.placement_initializer.add_objects(objects)
        else:
            r = self.placement_range
            self.placement_initializer = UniformRandomSampler(
                name="StackThreeSampler",
                mujoco_objects=objects,
                x_range=[-r, r],
                y_range=[-r, r],
                rotation=None,
                ensure_object_boundary_in_range=False,
                ensure_valid_placement=True,
                reference_pos=self.table_offset,
                z_offset=0.01,
                rng=self.rng,
            )

        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[r.robot_model for r in self.robots],
            mujoco_objects=objects,
        )

    def _setup_references(self):
        super()._setup_references()
        self.cube_body_ids = {name: self.sim.model.body_name2id(cube.root_body) for name, cube in self.cubes.items()}

    def _reset_internal(self):
        super()._reset_internal()
        if not self.deterministic_reset:
            for pos, quat, obj in self.placement_initializer.sample().values():
                self.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([np.array(pos), np.array(quat)]))

    # ----------------------------------------------------------- observables
    def _setup_observables(self):
        observables = super()._setup_observables()
        if not self.use_object_obs:
            return observables
        modality = "object"
        sensors = []

        def make_pos(body_name):
            @sensor(modality=modality)
            def fn(obs_cache):
                return np.array(self.sim.data.body_xpos[self.cube_body_ids[body_name]])

            fn.__name__ = f"{body_name}_pos"
            return fn

        def make_quat(body_name):
            @sensor(modality=modality)
            def fn(obs_cache):
                return convert_quat(np.array(self.sim.data.body_xquat[self.cube_body_ids[body_name]]), to="xyzw")

            fn.__name__ = f"{body_name}_quat"
            return fn

        def make_rel(a, b):
            @sensor(modality=modality)
            def fn(obs_cache):
                ka, kb = f"{a}_pos", f"{b}_pos"
                return obs_cache[kb] - obs_cache[ka] if ka in obs_cache and kb in obs_cache else np.zeros(3)

            fn.__name__ = f"{a}_to_{b}"
            return fn

        for name in self.cubes:
            sensors += [make_pos(name), make_quat(name)]
        sensors += [make_rel("cubeA", "cubeB"), make_rel("cubeB", "cubeC")]
        arm_prefixes = self._get_arm_prefixes(self.robots[0], include_robot_name=False)
        full_prefixes = self._get_arm_prefixes(self.robots[0])
        for arm_pf, full_pf in zip(arm_prefixes, full_prefixes):
            for name in self.cubes:
                sensors.append(self._get_obj_eef_sensor(full_pf, f"{name}_pos", f"{arm_pf}gripper_to_{name}", modality))
        for s in sensors:
            observables[s.__name__] = Observable(name=s.__name__, sensor=s, sampling_rate=self.control_freq)
        return observables

    # ------------------------------------------------------------ task logic
    def _resting_on(self, top: str, bottom: str) -> bool:
        """``top`` touches ``bottom``, sits above it and is roughly centred on it."""
        p_top = self.sim.data.body_xpos[self.cube_body_ids[top]]
        p_bot = self.sim.data.body_xpos[self.cube_body_ids[bottom]]
        gap = CUBE_HALF_SIZES[top] + CUBE_HALF_SIZES[bottom]
        above = p_top[2] - p_bot[2] > 0.8 * gap
        centred = np.linalg.norm(p_top[:2] - p_bot[:2]) < CUBE_HALF_SIZES[bottom]
        return bool(above and centred and self.check_contact(self.cubes[top], self.cubes[bottom]))

    def _grasping_any(self) -> bool:
        gripper = self.robots[0].gripper
        return any(self._check_grasp(gripper=gripper, object_geoms=self.cubes[n]) for n in ("cubeA", "cubeB"))

    def staged_rewards(self):
        """(B resting on C, A resting on B, gripper free) as 0/1 floats."""
        b_on_c = float(self._resting_on("cubeB", "cubeC"))
        a_on_b = float(self._resting_on("cubeA", "cubeB"))
        free = float(not self._grasping_any())
        return b_on_c, a_on_b, free

    def reward(self, action=None):
        b_on_c, a_on_b, free = self.staged_rewards()
        if b_on_c and a_on_b and free:
            reward = 1.0
        else:
            # Shaped: half credit once the bottom pair is stacked.
            reward = 0.5 * b_on_c if self.reward_shaping else 0.0
        return reward * (self.reward_scale if self.reward_scale is not None else 1.0)

    def _check_success(self):
        b_on_c, a_on_b, free = self.staged_rewards()
        return bool(b_on_c and a_on_b and free)
