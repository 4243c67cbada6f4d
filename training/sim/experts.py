"""Scripted experts for the five tasks.

An expert reads ground-truth object poses from the simulator
(``SimEnv.object_poses``, never a policy input) and returns, every step, the
project's absolute 10-d action ``pos | rot6d | gripper`` in the world frame:

* the commanded position is a "carrot" that moves towards the current waypoint by
  at most ``speed`` (1.8-2.5 cm, drawn per episode) per step, and the commanded
  yaw turns by at most ``yaw_speed`` per step;
* the gripper always points straight down; its yaw is matched to the object (a
  cube's faces, the nut's handle), choosing among the symmetric equivalents;
* moves between distant points rise to a safe height first, so the arm never
  sweeps through the objects it has already placed;
* each episode draws its own speeds, hover height, approach offsets, grasp depth,
  pauses and release points from a generator seeded with the episode seed, so
  demos differ.

Usage::

    env = make_env("lift", render=False)
    obs = env.reset(seed)
    expert = make_expert(env, seed)
    while not done:
        obs, reward, done, info = env.step(expert.act(obs))

or :func:`run_episode` / :func:`success_rate`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from clients import rotation
from clients.sim.env import SimEnv, make_env, pose_to_action10

#: Grip-site orientation with the fingers pointing straight down at the robot's
#: rest yaw (columns are the site axes in world coordinates). At yaw 0 both robots
#: close their fingers along the world y axis.
DOWN_ROTATION = {
    "Panda": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
    "XArm7": np.diag([-1.0, 1.0, -1.0]),
}
#: Which grip-site axis the fingers close along.
CLOSING_AXIS = {"Panda": 0, "XArm7": 1}
#: Gripper yaws (rad, relative to DOWN_ROTATION) the arm holds reliably with the
#: fingers down. Measured: the Panda's wrist runs out beyond about -1.6 and +2.5
#: near the far side of the table; the XArm7's last joint turns a full circle.
YAW_LIMITS = {"Panda": (-1.5, 2.4), "XArm7": (-np.pi - 0.2, np.pi + 0.2)}
#: How far the fingertips reach below the grip site.
FINGER_DEPTH = {"Panda": 0.014, "XArm7": 0.015}
#: The hand around the fingers, in the grip-site frame: half length along the
#: closing direction, half width across it, and the height of its underside
#: above the grip site (measured from the collision geoms).
HAND_FOOTPRINT = {"Panda": (0.106, 0.032, 0.026), "XArm7": (0.09, 0.054, 0.037)}
OPEN, CLOSED = -1.0, 1.0
#: integral correction of the arm's steady-state position error (per step gain
#: and per-axis bound, m)
BIAS_GAIN = 0.1
BIAS_LIMIT = np.array([0.025, 0.025, 0.012])
BIAS_DECAY = 0.9
BIAS_SETTLED = 0.0015  # m/step: the arm counts as at rest below this speed
#: a held object that moved this far (m) from where it was grasped has slipped out
HOLD_TOLERANCE = 0.03
TILT_SPEED = 0.05  # rad/step
BIG_TURN, BIG_TURN_SPEED = 1.5, 0.07  # rad, rad/step
MAX_ATTEMPTS = 3


class LostGrip(Exception):
    """The object an expert was carrying is no longer in its hand."""


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """Equivalent of ``angle`` in [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


def yaw_of_quat(quat_xyzw) -> float:
    """Heading of a body's x axis projected on the table."""
    x, y, z, w = quat_xyzw
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def tilt_matrix(axis_angle) -> np.ndarray:
    """Rotation matrix of an axis-angle vector."""
    if not np.any(axis_angle):
        return np.eye(3)
    return rotation.axis_angle_to_matrix(np.asarray(axis_angle, dtype=np.float64))


def rot_z(angle: float) -> np.ndarray:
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
    place_dz: float  # clearance left under an object being set down (m)
    place_xy: np.ndarray  # offset of a place target inside its tolerance (unit-free, -1..1)

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "Style":
        return cls(
            speed=float(rng.uniform(0.018, 0.025)),
            slow=float(rng.uniform(0.008, 0.012)),
            yaw_speed=float(rng.uniform(0.10, 0.16)),
            hover=float(rng.uniform(0.05, 0.09)),
            approach=rng.uniform(-0.015, 0.015, size=2),
            grasp_dz=float(rng.uniform(-0.003, 0.003)),
            lift=float(rng.uniform(0.06, 0.10)),
            pause=int(rng.integers(0, 3)),
            place_dz=float(rng.uniform(0.004, 0.010)),
            place_xy=rng.uniform(-1.0, 1.0, size=2),
        )


class ScriptedExpert:
    """Waypoint following with a rate-limited carrot.

    Subclasses implement :meth:`plan`, a generator that yields once per control
    step after updating ``cmd_pos`` / ``cmd_yaw`` / ``cmd_grip`` through the motion
    helpers."""

    task = ""
    #: turn the wrist slowly (BIG_TURN_SPEED) whenever a move turns it further
    #: than BIG_TURN (set where it helps: it changes how a carried load swings)
    slow_big_turns = False

    def __init__(self, env: SimEnv, seed: int | None = None):
        self.env = env
        self.robot = env.robot
        self.down = DOWN_ROTATION[self.robot]
        close_dir = self.down[:, CLOSING_AXIS[self.robot]]
        #: world angle of the finger-closing direction at yaw 0
        self.close_angle0 = float(np.arctan2(close_dir[1], close_dir[0]))
        self.yaw_limits = YAW_LIMITS[self.robot]
        self.finger_depth = FINGER_DEPTH[self.robot]
        self.rng = np.random.default_rng(None if seed is None else [int(seed), 0x5EED])
        self.style = Style.sample(self.rng)
        self._plan: Iterator[None] | None = None
        self.done = False
        self.obs: dict | None = None
        self.steps = 0
        self.grasp_offset = np.zeros(3)
        #: (step, phase) each time a motion starts, for debugging
        self.trace: list[tuple[int, str]] = []

    # ------------------------------------------------------------- public
    def act(self, obs: dict) -> np.ndarray:
        """10-d absolute action for the current observation."""
        self.obs = obs
        if self._plan is None:
            self.carrot = self.eef().copy()
            self.bias = np.zeros(3)
            self.cmd_yaw = 0.0
            self.cmd_tilt = np.zeros(3)
            self.cmd_grip = OPEN
            self._plan = self.plan()
        if not self.done:
            try:
                next(self._plan)
            except StopIteration:
                self.done = True
        self.steps += 1
        return pose_to_action10(self.cmd_pos, self.cmd_rotation(), self.cmd_grip)

    def cmd_rotation(self) -> np.ndarray:
        """Commanded grip orientation: down, turned by ``cmd_yaw`` about the world
        z axis, then tilted by ``cmd_tilt`` (an axis-angle vector, usually zero)."""
        return tilt_matrix(self.cmd_tilt) @ rot_z(self.cmd_yaw) @ self.down

    @property
    def cmd_pos(self) -> np.ndarray:
        """Commanded position: the carrot plus the integral correction."""
        return self.carrot + self.bias

    def plan(self) -> Iterator[None]:
        raise NotImplementedError

    # ------------------------------------------------------------ queries
    def poses(self) -> dict[str, np.ndarray]:
        return self.env.object_poses()

    def eef(self) -> np.ndarray:
        return self.env.eef_pose()[0]

    def eef_yaw(self) -> float:
        """Yaw of the real grip site relative to the down orientation."""
        rot = tilt_matrix(self.cmd_tilt).T @ self.env.eef_pose()[1] @ self.down.T
        return float(np.arctan2(rot[1, 0], rot[0, 0]))

    def obstacle_top(self, exclude: tuple[str, ...] = ()) -> float:
        """Highest point of anything the arm must pass over."""
        raise NotImplementedError

    def grasp_yaws(self, axis_angle: float, symmetry: float) -> list[float]:
        """Gripper yaws inside the limits that close the fingers along
        ``axis_angle`` (mod ``symmetry``), nearest to the rest yaw first."""
        lo, hi = self.yaw_limits
        base = wrap(axis_angle - self.close_angle0, symmetry)
        out = [base + k * symmetry for k in range(-4, 5)]
        return sorted((y for y in out if lo <= y <= hi), key=abs)

    def cube_grasp_yaw(self, name: str) -> float:
        """Yaw lining the fingers up with a cube's faces. Of the two directions
        the nearest to the rest yaw is used unless the hand (which is much wider
        than the finger opening along the closing direction) would come down on
        an object standing taller than its palm, e.g. a stack built earlier."""
        poses = self.poses()
        half = self.env.object_half_extents()
        cube = poses[name]
        options = self.grasp_yaws(yaw_of_quat(cube[3:]), np.pi / 2)[:2]
        along, across, palm = HAND_FOOTPRINT[self.robot]
        palm_z = cube[2] + palm
        tall = [(p[:2], float(np.linalg.norm(half[n][:2]))) for n, p in poses.items()
                if n != name and p[2] + half[n][2] > palm_z - 0.005]
        if len(options) < 2 or not tall:
            return options[0]

        def clearance(yaw: float) -> float:
            c = np.array([np.cos(self.close_angle0 + yaw), np.sin(self.close_angle0 + yaw)])
            n = np.array([-c[1], c[0]])
            gaps = []
            for centre, radius in tall:
                d = centre - cube[:2]
                # distance from the object's centre to the hand's footprint rectangle
                out = np.array([max(abs(d @ c) - along, 0.0), max(abs(d @ n) - across, 0.0)])
                gaps.append(np.linalg.norm(out) - radius)
            return min(gaps)

        best, second = options
        if clearance(best) < 0.01 and clearance(second) > clearance(best):
            return second
        return best

    # ------------------------------------------------------------ motions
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
        tilt: np.ndarray | None = None,
        yaw_speed: float | None = None,
    ) -> Iterator[None]:
        """Move the carrot to ``goal`` (a point, or a function giving a fresh point
        every step), turning to ``yaw``; done once the real grip site is within
        ``tol`` of the goal and ``yaw_tol`` of the yaw, or after ``max_steps``."""
        self.trace.append((self.steps, label))
        speed = self.style.speed if speed is None else speed
        target_yaw = self.cmd_yaw if yaw is None else float(yaw)
        target_tilt = self.cmd_tilt if tilt is None else np.asarray(tilt, dtype=np.float64)
        yaw_speed = self.style.yaw_speed if yaw_speed is None else yaw_speed
        if self.slow_big_turns and abs(target_yaw - self.cmd_yaw) > BIG_TURN:
            # the arm drifts off its path when its wrist turns this far quickly
            yaw_speed = min(yaw_speed, BIG_TURN_SPEED)
        for _ in range(max_steps):
            g = np.asarray(goal() if callable(goal) else goal, dtype=np.float64)
            delta = g - self.carrot
            dist = float(np.linalg.norm(delta))
            self.carrot = g.copy() if dist <= speed else self.carrot + delta * (speed / dist)
            self.cmd_yaw += float(np.clip(target_yaw - self.cmd_yaw, -yaw_speed, yaw_speed))
            dtilt = target_tilt - self.cmd_tilt
            n = float(np.linalg.norm(dtilt))
            self.cmd_tilt = target_tilt.copy() if n <= TILT_SPEED else self.cmd_tilt + dtilt * (TILT_SPEED / n)
            before = self.eef()
            yield
            eef = self.eef()
            error = g - eef
            if dist <= speed:
                # The arm's OSC settles a few millimetres to a centimetre short of
                # its target (more near the edge of its reach): once the carrot has
                # arrived and the arm has come to rest, integrate what is left.
                if np.linalg.norm(eef - before) < BIAS_SETTLED:
                    self.bias = np.clip(self.bias + BIAS_GAIN * error, -BIAS_LIMIT, BIAS_LIMIT)
            else:  # the correction belongs to the last goal's arm configuration
                self.bias *= BIAS_DECAY
            at_goal = dist <= speed and np.linalg.norm(error) < tol
            turned = abs(self.cmd_yaw - target_yaw) < 1e-9 and abs(wrap(self.eef_yaw() - target_yaw)) < yaw_tol
            if at_goal and turned:
                return

    def transit(
        self,
        goal: Callable[[], np.ndarray],
        yaw: float | None = None,
        *,
        held: str | None = None,
        exclude: tuple[str, ...] = (),
        label: str = "transit",
        tilt: np.ndarray | None = None,
    ) -> Iterator[None]:
        """Go to ``goal()``: up to a safe height, across (tilting the hand to
        ``tilt`` on the way, if given), and down to it."""
        g = goal()
        hang = self.finger_depth
        if held is not None:  # the held object hangs below the fingers
            hang = max(hang, self.eef()[2] - self.poses()[held][2] + self.held_half_height(held))
        safe = max(g[2], self.obstacle_top(exclude + ((held,) if held else ())) + hang + 0.03)
        if np.linalg.norm(self.eef()[:2] - g[:2]) > 0.04 and self.eef()[2] < safe - 0.01:
            up = np.array([self.carrot[0], self.carrot[1], safe])
            yield from self.move(up, yaw, tol=0.03, yaw_tol=np.pi, label=f"{label}-up")
        if np.linalg.norm(self.eef()[:2] - g[:2]) > 0.04:
            yield from self.move(
                lambda: np.array([*goal()[:2], max(goal()[2], safe)]), yaw, tol=0.03, yaw_tol=0.3,
                label=f"{label}-across", tilt=tilt,
            )
        yield from self.move(goal, yaw, tol=0.015, label=label, tilt=tilt)

    def held_half_height(self, name: str) -> float:
        half = self.env.object_half_extents().get(name)
        return float(half[2]) if half is not None else 0.04

    def grip(self, value: float, min_steps: int = 4, max_steps: int = 16) -> Iterator[None]:
        """Command the gripper and wait until the fingers stop moving."""
        self.trace.append((self.steps, "close" if value > 0 else "open"))
        self.cmd_grip = value
        last = None
        for i in range(max_steps):
            yield
            q = float(np.abs(self.obs["robot0_gripper_qpos"]).sum())
            if i >= min_steps and last is not None and abs(q - last) < 2e-4:
                break
            last = q
        for _ in range(self.style.pause):
            yield

    def hold(self, steps: int) -> Iterator[None]:
        self.trace.append((self.steps, "hold"))
        for _ in range(steps):
            yield

    # ------------------------------------------------------ shared routines
    def holding(self, name: str) -> bool:
        """Whether ``name`` still sits in the hand where it was grasped."""
        # distance, not offset: a nut held by its handle may swing about the grip
        dist = np.linalg.norm(self.eef() - self.poses()[name][:3])
        return bool(abs(dist - np.linalg.norm(self.grasp_offset)) < HOLD_TOLERANCE)

    def pick(
        self,
        name: str,
        grasp_point: Callable[[], np.ndarray],
        yaw: float,
        *,
        above: float,
        exclude: tuple[str, ...] = (),
        lift: float | None = None,
        tilt: np.ndarray | None = None,
    ) -> Iterator[None]:
        """Hover above ``grasp_point()``, descend, close and lift object ``name``;
        ``above`` is how far the object rises above the grasp point; ``tilt``
        leans the hand for a grasp beyond the arm's down-pointing reach. Raises
        :class:`LostGrip` when the object did not come up with the hand."""
        st = self.style
        clear = above + self.finger_depth + 0.006  # fingertips just above the object

        def hover() -> np.ndarray:
            p = grasp_point()
            return np.array([p[0] + st.approach[0], p[1] + st.approach[1], p[2] + clear + st.hover])

        yield from self.transit(hover, yaw, exclude=exclude, label="hover", tilt=tilt)
        yield from self.move(
            lambda: grasp_point() + [0, 0, clear], yaw, tol=0.005, yaw_tol=0.05, label="pre-grasp", tilt=tilt
        )
        yield from self.move(
            lambda: grasp_point() + [0, 0, st.grasp_dz], yaw, speed=st.slow, tol=0.005, yaw_tol=0.05,
            max_steps=40, label="descend",
        )
        yield from self.grip(CLOSED)
        self.grasp_offset = self.eef() - self.poses()[name][:3]
        up = self.carrot + [0, 0, st.lift if lift is None else lift]
        yield from self.move(up, speed=st.slow * 1.5, tol=0.02, max_steps=40, label="lift")
        if not self.holding(name):
            raise LostGrip(name)

    def let_go(self, rise: float) -> Iterator[None]:
        """Open, then rise by ``rise`` (levelling the hand if it was tilted)."""
        yield from self.grip(OPEN)
        yield from self.move(
            self.carrot + [0, 0, rise], speed=self.style.slow * 1.5, tol=0.02, max_steps=30, label="retreat",
            tilt=np.zeros(3),
        )

    def place_on(
        self,
        held: str,
        target: Callable[[], np.ndarray],
        yaw: float | None = None,
        *,
        exclude: tuple[str, ...] = (),
        tilt: np.ndarray | None = None,
    ) -> Iterator[None]:
        """Carry ``held`` until its centre reaches ``target()`` (a point), correcting
        for where the object actually sits in the hand, then let go (tilting the
        hand by ``tilt`` on the way down, if given). Raises :class:`LostGrip` if the
        object leaves the hand on the way."""
        st = self.style

        def eef_goal(dz: float) -> np.ndarray:
            if not self.holding(held):
                raise LostGrip(held)
            offset = self.eef() - self.poses()[held][:3]  # where it sits in the hand now
            return target() + [0, 0, dz] + offset

        yield from self.transit(
            lambda: eef_goal(st.hover), yaw, held=held, exclude=exclude, label="carry", tilt=tilt
        )
        yield from self.move(
            lambda: eef_goal(0.02), yaw, speed=st.slow * 1.5, tol=0.005, yaw_tol=0.05, label="approach-place",
            tilt=tilt,
        )
        yield from self.move(
            lambda: eef_goal(st.place_dz), yaw, speed=st.slow, tol=0.004, max_steps=30, label="place"
        )
        yield from self.let_go(st.hover)

    def attempts(self, n: int = MAX_ATTEMPTS) -> Iterator[int]:
        """Attempt counter for plans that retry after :class:`LostGrip`."""
        for i in range(n):
            if i:
                self.trace.append((self.steps, "retry"))
                self.cmd_grip = OPEN
            yield i


class LiftExpert(ScriptedExpert):
    task = "lift"

    def obstacle_top(self, exclude=()):
        p = self.poses()["cube"]
        return float(p[2] + self.held_half_height("cube"))

    def plan(self):
        half = self.held_half_height("cube")
        for _ in self.attempts():
            try:
                grasp = lambda: self.poses()["cube"][:3]  # noqa: E731
                yield from self.pick("cube", grasp, self.cube_grasp_yaw("cube"), above=half, lift=0.12)
                break
            except LostGrip:
                yield from self.let_go(0.05)
        yield from self.hold(1000)


class StackExpert(ScriptedExpert):
    """Cube A (red) onto cube B (green)."""

    task = "stack"
    order: tuple[tuple[str, str], ...] = (("cubeA", "cubeB"),)
    slow_big_turns = True  # the far grasp yaw that clears a stack is a big turn

    def obstacle_top(self, exclude=()):
        half = self.env.object_half_extents()
        tops = [p[2] + half[n][2] for n, p in self.poses().items() if n not in exclude]
        return float(max(tops)) if tops else 0.8

    def plan(self):
        half = self.env.object_half_extents()
        for top, bottom in self.order:
            for _ in self.attempts():
                try:
                    yield from self.stack_one(top, bottom, half)
                    break
                except LostGrip:
                    yield from self.let_go(0.05)
        yield from self.hold(1000)

    def stack_one(self, top: str, bottom: str, half: dict) -> Iterator[None]:
        grasp = lambda: self.poses()[top][:3]  # noqa: E731
        yield from self.pick(top, grasp, self.cube_grasp_yaw(top), above=half[top][2], exclude=(top,))
        # turn the held cube so its faces line up with the cube below: of the
        # quarter-turn equivalents, the smallest turn that keeps the grip within
        # about 1.2 rad of the rest yaw (big turns while carrying throw the arm off)
        held_yaw = yaw_of_quat(self.poses()[top][3:])
        below_yaw = yaw_of_quat(self.poses()[bottom][3:])
        nearest = self.cmd_yaw + wrap(below_yaw - held_yaw, np.pi / 2)
        candidates = [nearest + k * np.pi / 2 for k in (-1, 0, 1)]
        place_yaw = min(candidates, key=lambda y: abs(y - self.cmd_yaw) + 4.0 * max(0.0, abs(y) - 1.2))
        # a few millimetres of deliberate off-centring, well inside the top face
        jitter = np.append(self.style.place_xy * 0.004, 0.0)
        gap = half[top][2] + half[bottom][2]
        yield from self.place_on(
            top, lambda: self.poses()[bottom][:3] + [0, 0, gap] + jitter, place_yaw, exclude=(top,)
        )


class StackThreeExpert(StackExpert):
    """Cube B onto cube C, then cube A onto cube B."""

    task = "stack_three"
    order = (("cubeB", "cubeC"), ("cubeA", "cubeB"))


class PickPlaceCanExpert(ScriptedExpert):
    """Can from the left bin into its quadrant of the right bin."""

    task = "pickplacecan"
    can_half_height = 0.04  # the can rests with its origin 4 cm above the bin floor
    bin_wall_top = 0.90
    #: Where the can is let go, relative to the centre of its quadrant. The
    #: quadrant is a walled compartment (dividers on its -x and -y sides; any point
    #: inside counts) whose middle lies beyond either arm's reach with the hand
    #: pointing straight down, so both tilt the hand, fingers leaning away from the
    #: robot, on the way over the bin (drop_tilt, rad). The only exception to the
    #: hand pointing down.
    drop_offset = {"Panda": (-0.035, -0.055), "XArm7": (-0.038, -0.057)}
    drop_tilt = {"Panda": 0.35, "XArm7": 0.5}
    drop_jitter = 0.01

    #: beyond this horizontal distance (m) from the robot base the hand leans
    #: towards the can to grasp it (XArm7: the far corner of the left bin)
    reach_radius = {"Panda": 0.80, "XArm7": 0.70}

    def obstacle_top(self, exclude=()):
        # extra margin: the stretched arm sags a few centimetres on the way over
        return self.bin_wall_top + 0.03

    def lean_towards(self, point: np.ndarray, angle: float) -> np.ndarray:
        """Axis-angle tilt leaning the fingers away from the robot towards ``point``."""
        reach = point[:2] - self.env.raw.robots[0].base_pos[:2]
        reach = reach / np.linalg.norm(reach)
        return np.array([reach[1], -reach[0], 0.0]) * angle

    def plan(self):
        st = self.style
        quadrant = self.poses()["target"][:3]
        dx, dy = self.drop_offset[self.robot]
        rest_z = quadrant[2] + 0.02 + self.can_half_height  # bin floor is 2 cm above the bin origin
        jx, jy = self.drop_jitter * st.place_xy
        drop = np.array([quadrant[0] + dx + jx, quadrant[1] + dy + jy, rest_z + 0.02])
        tilt = self.lean_towards(drop, self.drop_tilt[self.robot] + 0.05 * st.place_xy[1])
        for _ in self.attempts():
            try:
                # a little above the can's middle keeps the fingertips off the bin floor
                grasp = lambda: self.poses()["can"][:3] + [0, 0, 0.005]  # noqa: E731
                can = grasp()
                far = np.linalg.norm(can[:2] - self.env.raw.robots[0].base_pos[:2]) - self.reach_radius[self.robot]
                lean = self.lean_towards(can, float(np.clip(far / 0.06, 0.0, 1.0)) * 0.5) if far > 0 else None
                yield from self.pick("can", grasp, 0.0, above=self.can_half_height - 0.005, lift=0.1, tilt=lean)
                yield from self.place_on("can", lambda: drop, 0.0, tilt=tilt)
                break
            except LostGrip:
                yield from self.let_go(0.05)
        yield from self.hold(1000)


class SquareExpert(ScriptedExpert):
    """Grasp the square nut by its handle, carry it over the square peg with the
    handle towards the robot and its sides square to the peg, lower it over the
    peg and let go.

    Only with the handle towards the robot does the grip stay near the rest yaw at
    the peg, and only there do both arms reach the peg. The grasp that leads there
    has the yaw of the nut plus pi; when the wrist cannot hold that yaw near the
    nut (Panda: outside YAW_LIMITS, about a third of the nut orientations) the expert
    first picks the nut the other way round, carries it to a free spot in front of
    the robot where the wrist turns further, sets it down turned, and grasps it
    again there."""

    task = "square"
    nut_half_thickness = 0.01
    peg_top = 0.95  # peg1 spans z 0.75..0.95
    #: distance from the nut centre to the grasp point along the handle (the
    #: handle sticks out of the ring from 0.044 to 0.079): far enough out that the
    #: finger pads stay off the ring, and for the XArm7, which reaches a little
    #: less far than the Panda, as far out as the pads allow
    handle_grasp = {"Panda": 0.062, "XArm7": 0.068}
    #: where the Panda turns the nut (its wrist turns furthest there), the yaws
    #: it may hold while doing so (its last joint has more room turning one way
    #: than the other), and the height at which it turns its open hand
    turn_spot = np.array([0.05, 0.05])
    turn_yaws = (1.9, -1.35)
    turn_height = 0.12

    def obstacle_top(self, exclude=()):
        return self.peg_top

    def nut_yaw(self) -> float:
        return yaw_of_quat(self.poses()["nut"][3:])

    def grasp_point(self, d: float) -> np.ndarray:
        nut = self.poses()["nut"]
        phi = yaw_of_quat(nut[3:])
        # fingertips clear of the table: the nut is only 2 cm thick
        z = nut[2] - self.nut_half_thickness + self.finger_depth + 0.003
        return np.array([nut[0] + d * np.cos(phi), nut[1] + d * np.sin(phi), z])

    def grasp_top(self) -> float:
        """Height of the nut's top above the grasp point."""
        return self.nut_half_thickness * 2 - self.finger_depth - 0.003

    def plan(self):
        d = self.handle_grasp[self.robot] + 0.003 * self.style.place_xy[0]
        for _ in self.attempts():
            try:
                yield from self.assemble(d)
                break
            except LostGrip:
                yield from self.let_go(0.05)
        yield from self.hold(1000)

    def assemble(self, d: float) -> Iterator[None]:
        st = self.style
        lo, hi = self.yaw_limits
        # fingers across the handle, nut on the far side of the fingers
        yaw = wrap(self.nut_yaw() + np.pi)
        if not lo <= yaw <= hi:
            yield from self.turn_nut(d)
            yaw = wrap(self.nut_yaw() + np.pi)
        yield from self.pick("nut", lambda: self.grasp_point(d), yaw, above=self.grasp_top(), lift=0.05)
        up = self.carrot.copy()
        up[2] = max(up[2], self.peg_top + 0.05)
        yield from self.move(up, tol=0.02, label="raise")

        def eef_goal(nut_z: float) -> np.ndarray:
            if not self.holding("nut"):
                raise LostGrip("nut")
            p = self.poses()
            peg, nut = p["peg"][:3], p["nut"][:3]
            return self.eef() + [peg[0] - nut[0], peg[1] - nut[1], nut_z - nut[2]]

        # turn so the handle points at the robot (nut yaw pi): about the rest yaw
        carry_yaw = self.cmd_yaw + wrap(np.pi - self.nut_yaw())
        hover_z = self.peg_top + self.nut_half_thickness + 0.02 + 0.5 * st.hover
        yield from self.move(lambda: eef_goal(hover_z), carry_yaw, tol=0.02, yaw_tol=0.1, label="over-peg")
        # square the nut to the peg exactly: the peg fits the hole at any yaw, but
        # with 0.15 mm to spare unless the sides are parallel
        carry_yaw = self.cmd_yaw + wrap(np.pi - self.nut_yaw(), np.pi / 2)
        yield from self.move(
            lambda: eef_goal(self.peg_top + self.nut_half_thickness + 0.01), carry_yaw, speed=st.slow,
            tol=0.003, yaw_tol=0.03, max_steps=40, label="align-peg",
        )
        yield from self.move(
            lambda: eef_goal(self.peg_top - 0.03), carry_yaw, speed=st.slow * 0.7, tol=0.004, max_steps=40,
            label="insert",
        )
        yield from self.let_go(0.1)

    def turn_nut(self, d: float) -> Iterator[None]:
        """Pick the nut with the fingers swapped (a yaw the wrist holds), set it
        down turned at the turn spot, let go, and turn the open hand (slowly, well
        above the nut: the Panda's wrist swings about while it turns this far) to
        the yaw of the grasp that follows."""
        st = self.style
        other = wrap(self.nut_yaw())  # nut on the near side of the fingers
        yield from self.pick("nut", lambda: self.grasp_point(d), other, above=self.grasp_top(), lift=0.05)
        # held this way round the nut turns with the grip: nut yaw == grip yaw
        turn_to = self.turn_yaws[0] if other > -0.3 else self.turn_yaws[1]
        spot = self.turn_spot + st.approach
        above = np.array([spot[0], spot[1], self.carrot[2]])
        yield from self.move(above, turn_to, tol=0.015, yaw_tol=0.15, yaw_speed=0.08, label="turn-nut")
        yield from self.move(above - [0, 0, 0.046], speed=st.slow, tol=0.005, max_steps=30, label="set-down")
        yield from self.let_go(0.03)
        table = self.poses()["nut"][2] - self.nut_half_thickness
        high = np.array([self.carrot[0], self.carrot[1], table + self.turn_height])
        yield from self.move(high, tol=0.02, yaw_tol=np.pi, label="rise")
        yield from self.move(high, wrap(turn_to + np.pi), yaw_speed=0.07, tol=0.02, yaw_tol=0.05, label="turn-hand")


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
    before_step: Callable[[dict, np.ndarray], None] | None = None,
    on_step: Callable[[dict, np.ndarray, float, dict], None] | None = None,
) -> EpisodeResult:
    """Reset with ``seed`` and run the expert until the task has succeeded for
    ``success_hold`` consecutive steps, or the horizon is reached.

    ``before_step(obs, action)`` is called before each ``env.step`` (the env still
    shows ``obs``), ``on_step(obs, action, reward, info)`` after it, with the
    observation the action was chosen from."""
    obs = env.reset(seed)
    expert = make_expert(env, seed)
    limit = env.horizon if max_steps is None else min(max_steps, env.horizon)
    streak = 0
    for t in range(limit):
        action = expert.act(obs)
        if before_step is not None:
            before_step(obs, action)
        next_obs, reward, done, info = env.step(action)
        if on_step is not None:
            on_step(obs, action, reward, info)
        obs = next_obs
        streak = streak + 1 if info["success"] else 0
        if streak >= success_hold:
            return EpisodeResult(int(seed), True, t + 1)
        if done:
            break
    return EpisodeResult(int(seed), False, env.t)


def success_rate(task: str, robot: str, seeds, **env_kwargs) -> tuple[float, list[EpisodeResult]]:
    """Run the expert without rendering on each seed; returns ``(rate, results)``."""
    env_kwargs.setdefault("render", False)
    env = make_env(task, robot, **env_kwargs)
    try:
        results = [run_episode(env, int(s)) for s in seeds]
    finally:
        env.close()
    return sum(r.success for r in results) / max(len(results), 1), results
