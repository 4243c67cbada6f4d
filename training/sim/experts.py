"""Scripted experts for the five tasks.

An expert reads ground-truth object poses from the simulator (``SimEnv.object_poses``,
never a policy input) and returns, every step, the project's absolute 10-d action
``pos | rot6d | gripper`` in the world frame:

* the commanded position is a "carrot" that moves towards the current waypoint by
  at most ``speed`` (about 2.5 cm) per step, and the commanded yaw turns by at most
  ``yaw_speed`` per step;
* the gripper always points down; its yaw is matched to the object (a cube's
  faces, the nut's handle), picking the symmetric equivalent nearest the robot's
  rest yaw;
* each episode draws its own speed, hover height, approach offsets, grasp depth
  and pauses from a generator seeded with the episode seed, so demos differ.

Usage::

    env = make_env("lift", render=False)
    obs = env.reset(seed)
    expert = make_expert(env, seed)
    while not done:
        obs, reward, done, info = env.step(expert.act(obs))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from training.sim.env import SimEnv, pose_to_action10

#: Grip-site orientation with the fingers pointing straight down at the robot's
#: rest yaw (columns are the site axes in world coordinates).
DOWN_ROTATION = {
    "Panda": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
    "XArm7": np.diag([-1.0, 1.0, -1.0]),
}
#: Which grip-site axis the fingers close along.
CLOSING_AXIS = {"Panda": 0, "XArm7": 1}
OPEN, CLOSED = -1.0, 1.0


def _wrap(angle: float, period: float) -> float:
    """Equivalent of ``angle`` in [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


def _yaw_of_quat(quat_xyzw) -> float:
    """Heading of the body's x axis projected on the table."""
    x, y, z, w = quat_xyzw
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Style:
    """Per-episode randomisation of an expert's motion."""

    speed: float  # carrot step in free space (m/step)
    slow: float  # carrot step near objects (m/step)
    yaw_speed: float  # rad/step
    hover: float  # height of the pre-grasp / pre-place hover above the object (m)
    approach: np.ndarray  # horizontal offset of the hover point (m)
    grasp_dz: float  # grasp height relative to the nominal grasp point (m)
    lift: float  # lift height after a grasp (m)
    pause: int  # extra steps spent at grasp / release
    place_dz: float  # extra clearance when placing on a surface (m)

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "Style":
        return cls(
            speed=float(rng.uniform(0.018, 0.025)),
            slow=float(rng.uniform(0.008, 0.012)),
            yaw_speed=float(rng.uniform(0.10, 0.16)),
            hover=float(rng.uniform(0.06, 0.10)),
            approach=rng.uniform(-0.015, 0.015, size=2),
            grasp_dz=float(rng.uniform(-0.003, 0.003)),
            lift=float(rng.uniform(0.08, 0.12)),
            pause=int(rng.integers(0, 3)),
            place_dz=float(rng.uniform(0.004, 0.010)),
        )


class ScriptedExpert:
    """Base class: waypoint-following with a rate-limited carrot.

    Subclasses implement :meth:`plan`, a generator that yields once per control
    step (after setting ``self.cmd_*`` through the motion helpers)."""

    task = ""

    def __init__(self, env: SimEnv, seed: int | None = None):
        self.env = env
        self.robot = env.robot
        self.down = DOWN_ROTATION[self.robot]
        # Angle (world) of the finger-closing direction at yaw 0.
        close_dir = self.down[:, CLOSING_AXIS[self.robot]]
        self.close_angle0 = float(np.arctan2(close_dir[1], close_dir[0]))
        self.rng = np.random.default_rng(None if seed is None else [int(seed), 0x5EED])
        self.style = Style.sample(self.rng)
        self._plan: Iterator[None] | None = None
        self.done = False
        self.obs: dict | None = None
        self.steps = 0
        #: (step, phase) each time a motion starts: for debugging an expert
        self.trace: list[tuple[int, str]] = []

    # ------------------------------------------------------------- public
    def act(self, obs: dict) -> np.ndarray:
        """10-d absolute action for the current observation."""
        self.obs = obs
        if self._plan is None:
            pos, _ = self.env.eef_pose()
            self.cmd_pos = pos.copy()
            self.cmd_yaw = 0.0
            self.cmd_grip = OPEN
            self._plan = self.plan()
        if not self.done:
            try:
                next(self._plan)
            except StopIteration:
                self.done = True
        self.steps += 1
        return self.action()

    def action(self) -> np.ndarray:
        return pose_to_action10(self.cmd_pos, _rot_z(self.cmd_yaw) @ self.down, self.cmd_grip)

    def plan(self) -> Iterator[None]:
        raise NotImplementedError

    # ----------------------------------------------------------- queries
    def poses(self) -> dict[str, np.ndarray]:
        return self.env.object_poses()

    def eef(self) -> np.ndarray:
        return self.env.eef_pose()[0]

    def eef_yaw(self) -> float:
        """Yaw of the actual grip site relative to ``self.down``."""
        rot = self.env.eef_pose()[1] @ self.down.T
        return float(np.arctan2(rot[1, 0], rot[0, 0]))

    def grasp_yaw(self, object_yaw: float, symmetry: float) -> float:
        """Gripper yaw that closes the fingers along ``object_yaw`` (mod ``symmetry``),
        nearest the rest yaw."""
        return _wrap(object_yaw - self.close_angle0, symmetry)

    # ---------------------------------------------------------- motions
    def move(
        self,
        goal: np.ndarray | Callable[[], np.ndarray],
        yaw: float | None = None,
        *,
        speed: float | None = None,
        tol: float = 0.01,
        yaw_tol: float = 0.08,
        max_steps: int = 80,
        label: str = "move",
    ) -> Iterator[None]:
        """Move the carrot to ``goal`` (a point or a function giving a fresh point
        each step), turning to ``yaw``; finish once the real grip site is within
        ``tol`` of the goal and within ``yaw_tol`` of the yaw."""
        self.trace.append((self.steps, label))
        speed = self.style.speed if speed is None else speed
        target_yaw = self.cmd_yaw if yaw is None else yaw
        for _ in range(max_steps):
            g = np.asarray(goal() if callable(goal) else goal, dtype=np.float64)
            delta = g - self.cmd_pos
            dist = np.linalg.norm(delta)
            self.cmd_pos = g.copy() if dist <= speed else self.cmd_pos + delta * (speed / dist)
            dyaw = target_yaw - self.cmd_yaw
            self.cmd_yaw += float(np.clip(dyaw, -self.style.yaw_speed, self.style.yaw_speed))
            yield
            reached = np.linalg.norm(self.eef() - g) < tol and np.allclose(self.cmd_pos, g)
            turned = abs(_wrap(self.eef_yaw() - target_yaw, 2 * np.pi)) < yaw_tol and abs(self.cmd_yaw - target_yaw) < 1e-9
            if reached and turned:
                return

    def grip(self, value: float, min_steps: int = 4, max_steps: int = 16) -> Iterator[None]:
        """Command the gripper and wait until the fingers stop moving."""
        self.trace.append((self.steps, "close" if value > 0 else "open"))
        self.cmd_grip = value
        last = None
        for i in range(max_steps):
            yield
            q = np.abs(self.obs["robot0_gripper_qpos"]).sum()
            if i >= min_steps and last is not None and abs(q - last) < 2e-4:
                break
            last = q
        for _ in range(self.style.pause):
            yield

    def hold(self, steps: int) -> Iterator[None]:
        for _ in range(steps):
            yield

    # --------------------------------------------------- shared routines
    def pick(self, name: str, yaw: float, grasp_height: float, extra_clear: float = 0.0) -> Iterator[None]:
        """Hover above object ``name``, descend, close, lift."""
        st = self.style

        def above() -> np.ndarray:
            p = self.poses()[name][:3]
            return np.array([p[0] + st.approach[0], p[1] + st.approach[1], p[2] + st.hover + extra_clear])

        def at_grasp() -> np.ndarray:
            p = self.poses()[name][:3]
            return np.array([p[0], p[1], p[2] + grasp_height + st.grasp_dz])

        yield from self.move(above, yaw, tol=0.02, label="hover")
        yield from self.move(
            lambda: at_grasp() + np.array([0, 0, 0.03]), yaw, speed=st.speed, tol=0.01, yaw_tol=0.05
, label="pre-grasp")
        yield from self.move(at_grasp, yaw, speed=st.slow, tol=0.006, yaw_tol=0.05, max_steps=40, label="descend")
        yield from self.grip(CLOSED)
        top = self.eef() + np.array([0, 0, st.lift + extra_clear])
        yield from self.move(top, speed=st.slow * 1.5, tol=0.02, max_steps=40, label="lift")

    def place_on(
        self, held: str, support: Callable[[], np.ndarray], height: float, yaw: float | None = None
    ) -> Iterator[None]:
        """Carry ``held`` so its centre ends ``height`` above ``support()`` (a point),
        correcting for where the object actually sits in the hand, then release."""
        st = self.style

        def eef_goal(dz: float) -> np.ndarray:
            obj = self.poses()[held][:3]
            offset = self.eef() - obj  # object in hand: keep this offset
            target = support() + np.array([0, 0, height + dz])
            return target + offset

        yield from self.move(lambda: eef_goal(st.hover), yaw, tol=0.02, label="carry")
        yield from self.move(lambda: eef_goal(st.hover * 0.4), yaw, speed=st.slow * 1.5, tol=0.008, yaw_tol=0.06, label="approach-place")
        yield from self.move(lambda: eef_goal(st.place_dz), yaw, speed=st.slow, tol=0.005, max_steps=40, label="place")
        yield from self.grip(OPEN)
        yield from self.move(self.eef() + np.array([0, 0, st.hover]), speed=st.slow * 1.5, tol=0.02, max_steps=30, label="retreat")


class LiftExpert(ScriptedExpert):
    task = "lift"

    def plan(self):
        cube = self.poses()["cube"]
        yaw = self.grasp_yaw(_yaw_of_quat(cube[3:]), np.pi / 2)
        yield from self.pick("cube", yaw, grasp_height=0.0)
        while True:  # keep lifting a little more until the episode ends
            yield from self.move(self.cmd_pos + np.array([0, 0, 0.05]), speed=self.style.slow, max_steps=10, label="lift-more")


class StackExpert(ScriptedExpert):
    """Cube A (red) onto cube B (green)."""

    task = "stack"
    order = (("cubeA", "cubeB"),)

    def plan(self):
        half = self.env.object_half_extents()
        for top, bottom in self.order:
            obj = self.poses()[top]
            yaw = self.grasp_yaw(_yaw_of_quat(obj[3:]), np.pi / 2)
            yield from self.pick(top, yaw, grasp_height=0.0)
            # turn the held cube so its faces line up with the support cube
            held_yaw = _yaw_of_quat(self.poses()[top][3:])
            bottom_yaw = _yaw_of_quat(self.poses()[bottom][3:])
            place_yaw = self.cmd_yaw + _wrap(bottom_yaw - held_yaw, np.pi / 2)
            yield from self.place_on(
                top,
                lambda b=bottom: self.poses()[b][:3],
                height=half[top][2] + half[bottom][2],
                yaw=place_yaw,
            )
        yield from self.hold(1000)


class StackThreeExpert(StackExpert):
    """Cube B onto cube C, then cube A onto cube B."""

    task = "stack_three"
    order = (("cubeB", "cubeC"), ("cubeA", "cubeB"))


class PickPlaceCanExpert(ScriptedExpert):
    task = "pickplacecan"
    carry_z = 1.02  # grip-site height that keeps the can clear of the bin walls

    def plan(self):
        st = self.style
        yaw = 0.0  # the can is round
        yield from self.pick("can", yaw, grasp_height=0.0, extra_clear=0.02)
        up = self.eef().copy()
        up[2] = max(up[2], self.carry_z)
        yield from self.move(up, tol=0.02, label="raise")
        target = self.poses()["target"][:3]
        jitter = self.rng.uniform(-0.02, 0.02, size=2)

        def over_bin(z: float) -> np.ndarray:
            return np.array([target[0] + jitter[0], target[1] + jitter[1], z])

        yield from self.move(over_bin(self.carry_z), tol=0.02, label="over-bin")
        # lower until the can's centre is a little above its resting height
        can_rest = 0.86 + 0.02

        def lowered() -> np.ndarray:
            can = self.poses()["can"][:3]
            return over_bin(self.eef()[2] + (can_rest - can[2]))

        yield from self.move(lowered, speed=st.slow * 1.5, tol=0.01, max_steps=40, label="lower")
        yield from self.grip(OPEN)
        yield from self.move(self.eef() + np.array([0, 0, 0.12]), speed=st.speed, tol=0.02, max_steps=40, label="retreat")
        yield from self.hold(1000)


class SquareExpert(ScriptedExpert):
    """Grasp the square nut by its handle, carry it over the square peg, turn it
    square to the peg, lower it onto the peg and let go."""

    task = "square"
    nut_half_thickness = 0.01
    peg_top = 0.95  # peg1 spans z 0.75..0.95

    def plan(self):
        st = self.style
        nut = self.poses()["nut"]
        nut_yaw = _yaw_of_quat(nut[3:])
        # close across the handle, i.e. along the nut's y axis
        yaw = self.grasp_yaw(nut_yaw + np.pi / 2, np.pi)
        yield from self.pick("handle", yaw, grasp_height=0.0)
        # lift clear of the peg
        up = self.eef().copy()
        up[2] = max(up[2], self.peg_top + 0.07 + self.nut_half_thickness)
        yield from self.move(up, tol=0.02, label="raise")
        # turn so the nut's sides are parallel to the peg's (the peg is axis-aligned)
        held_yaw = _yaw_of_quat(self.poses()["nut"][3:])
        place_yaw = self.cmd_yaw - _wrap(held_yaw, np.pi / 2)

        def eef_goal(nut_z: float) -> np.ndarray:
            p = self.poses()
            peg, nut_pos = p["peg"][:3], p["nut"][:3]
            eef = self.eef()
            return np.array([eef[0] + peg[0] - nut_pos[0], eef[1] + peg[1] - nut_pos[1], eef[2] + nut_z - nut_pos[2]])

        hover_z = self.peg_top + self.nut_half_thickness + 0.03 + st.hover * 0.3
        yield from self.move(lambda: eef_goal(hover_z), place_yaw, tol=0.015, yaw_tol=0.05, label="over-peg")
        yield from self.move(
            lambda: eef_goal(hover_z), place_yaw, speed=st.slow, tol=0.003, yaw_tol=0.03, max_steps=40
, label="align-peg")
        # down over the peg, keeping the nut centred on it
        insert_z = self.peg_top - 0.04
        yield from self.move(lambda: eef_goal(insert_z), place_yaw, speed=st.slow * 0.8, tol=0.005, max_steps=50, label="insert")
        yield from self.grip(OPEN)
        yield from self.move(self.eef() + np.array([0, 0, 0.10]), speed=st.slow * 1.5, tol=0.02, max_steps=30, label="retreat")
        yield from self.hold(1000)


EXPERTS: dict[str, type[ScriptedExpert]] = {
    cls.task: cls for cls in (LiftExpert, StackExpert, PickPlaceCanExpert, SquareExpert, StackThreeExpert)
}


def make_expert(env: SimEnv, seed: int | None = None) -> ScriptedExpert:
    """The scripted expert for ``env.task``; ``seed`` draws its motion style."""
    return EXPERTS[env.task](env, seed)


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int


def run_episode(
    env: SimEnv,
    seed: int,
    *,
    success_hold: int = 1,
    max_steps: int | None = None,
    on_step: Callable[[dict, np.ndarray, float, dict], None] | None = None,
) -> EpisodeResult:
    """Reset with ``seed`` and run the expert until the task has been successful for
    ``success_hold`` consecutive steps or the horizon is reached.

    ``on_step(obs, action, reward, info)`` is called for every step with the
    observation the action was chosen from."""
    obs = env.reset(seed)
    expert = make_expert(env, seed)
    limit = env.horizon if max_steps is None else min(max_steps, env.horizon)
    streak = 0
    for t in range(limit):
        action = expert.act(obs)
        next_obs, reward, done, info = env.step(action)
        if on_step is not None:
            on_step(obs, action, reward, info)
        obs = next_obs
        streak = streak + 1 if info["success"] else 0
        if streak >= success_hold:
            return EpisodeResult(seed, True, t + 1)
        if done:
            break
    return EpisodeResult(seed, False, env.t)


def success_rate(task: str, robot: str, seeds, **env_kwargs) -> tuple[float, list[EpisodeResult]]:
    """Run the expert without rendering on each seed; returns (rate, results)."""
    from training.sim.env import make_env

    env_kwargs.setdefault("render", False)
    env = make_env(task, robot, **env_kwargs)
    try:
        results = [run_episode(env, int(s)) for s in seeds]
    finally:
        env.close()
    return sum(r.success for r in results) / max(len(results), 1), results
