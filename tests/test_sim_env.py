"""The simulator environment factory: observation contract, control, seeding,
camera geometry and the 10-d <-> 7-d action conversion."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from clients import rotation  # noqa: E402
from clients.sim.env import (  # noqa: E402
    CAMERAS,
    TASKS,
    action10_to_raw7,
    canonical_robot,
    canonical_task,
    make_env,
    policy_state,
    pose_to_action10,
    raw7_to_action10,
)

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

STATE_KEYS = {
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
    "robot0_joint_pos",
    "robot0_joint_vel",
    "object",
}
IMAGE_KEYS = {"agentview_image", "robot0_eye_in_hand_image"}
DOWN_PANDA = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def lift_env():
    env = make_env("lift", "Panda", render=True)
    yield env
    env.close()


def test_names_are_case_insensitive():
    assert canonical_task("Lift") == "lift"
    assert canonical_task("PickPlaceCan") == "pickplacecan"
    assert canonical_task("NutAssemblySquare") == "square"
    assert canonical_task("STACK_THREE") == canonical_task("StackThree") == "stack_three"
    assert canonical_robot("xarm7") == "XArm7" and canonical_robot("PANDA") == "Panda"
    with pytest.raises(ValueError):
        canonical_task("door")
    with pytest.raises(ValueError):
        canonical_robot("UR5e")


def test_observation_contract(lift_env):
    obs = lift_env.reset(0)
    assert set(obs) == STATE_KEYS | IMAGE_KEYS
    for key in IMAGE_KEYS:
        assert obs[key].shape == (84, 84, 3) and obs[key].dtype == np.uint8
        assert obs[key].std() > 5  # a real picture, not a blank buffer
    for key in STATE_KEYS:
        assert obs[key].dtype == np.float64
    assert obs["robot0_eef_pos"].shape == (3,) and obs["robot0_eef_quat"].shape == (4,)
    assert obs["robot0_gripper_qpos"].shape == (2,) and obs["robot0_joint_pos"].shape == (7,)
    # robot0_eef_quat is the grip site's orientation (what the controller tracks)
    site = lift_env.raw.robots[0].eef_site_id["right"]
    R = lift_env.raw.sim.data.site_xmat[site].reshape(3, 3)
    R_obs = rotation.quat_to_matrix(obs["robot0_eef_quat"])
    np.testing.assert_allclose(R_obs, R, atol=1e-6)
    np.testing.assert_allclose(obs["robot0_eef_pos"], lift_env.raw.sim.data.site_xpos[site], atol=1e-9)

    state = policy_state(obs)
    assert state.shape == (10,) and state.dtype == np.float32
    np.testing.assert_allclose(state[:3], obs["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(state[3:9], R[:2, :].reshape(6), atol=1e-5)
    assert state[9] == pytest.approx(np.abs(obs["robot0_gripper_qpos"]).sum(), abs=1e-6)


def test_no_render_has_no_images():
    env = make_env("lift", "XArm7", render=False)
    try:
        obs = env.reset(0)
        assert set(obs) == STATE_KEYS
        assert obs["robot0_gripper_qpos"].shape == (6,)
    finally:
        env.close()


def test_absolute_world_frame_control(lift_env):
    """A 10-d absolute target (position and a turned, downward orientation) is
    reached, and the observed grip-site orientation is the commanded one."""
    obs = lift_env.reset(1)
    target_pos = obs["robot0_eef_pos"] + np.array([0.05, -0.04, -0.05])
    target_rot = _rot_z(0.6) @ DOWN_PANDA
    action = pose_to_action10(target_pos, target_rot, -1.0)
    for _ in range(40):
        obs, _, _, info = lift_env.step(action)
    assert np.linalg.norm(obs["robot0_eef_pos"] - target_pos) < 0.01
    R_obs = rotation.quat_to_matrix(obs["robot0_eef_quat"])
    angle = np.degrees(np.arccos(np.clip((np.trace(target_rot.T @ R_obs) - 1) / 2, -1, 1)))
    assert angle < 3.0
    assert info["success"] is False and lift_env.t == 40


def test_step_raw7_matches_step(lift_env):
    obs = lift_env.reset(2)
    action = pose_to_action10(obs["robot0_eef_pos"] + [0.02, 0, 0], DOWN_PANDA, 1.0)
    for _ in range(5):
        a, *_ = lift_env.step(action)
    qa = a["robot0_joint_pos"]
    lift_env.reset(2)
    for _ in range(5):
        b, *_ = lift_env.step_raw7(action10_to_raw7(action))
    np.testing.assert_allclose(b["robot0_joint_pos"], qa, atol=1e-9)
    with pytest.raises(ValueError):
        lift_env.step(np.zeros(7))


def test_action_conversion_round_trip():
    g = torch.Generator().manual_seed(0)
    # rotations of every size, including ~0 and ~pi
    axis = torch.nn.functional.normalize(torch.randn(64, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = torch.cat([torch.tensor([0.0, 1e-8, np.pi - 1e-6]), torch.rand(61, generator=g) * np.pi]).double()
    aa = (axis * angle[:, None]).numpy()
    raw7 = np.concatenate(
        [np.random.default_rng(0).uniform(-1, 1, (64, 3)), aa, np.sign(angle[:, None].numpy() - 1)], 1
    )
    a10 = raw7_to_action10(raw7)
    assert a10.shape == (64, 10)
    back = action10_to_raw7(a10)
    np.testing.assert_allclose(back[:, :3], raw7[:, :3])
    np.testing.assert_allclose(back[:, 6], raw7[:, 6])
    R1 = rotation.axis_angle_to_matrix(raw7[:, 3:6])
    R2 = rotation.axis_angle_to_matrix(back[:, 3:6])
    np.testing.assert_allclose(R2, R1, atol=1e-6)
    # rot6d holds the first two rows of the rotation matrix
    np.testing.assert_allclose(a10[:, 3:9], R1[:, :2, :].reshape(64, 6), atol=1e-9)
    # a scaled, slightly skewed rot6d (as a policy outputs) still maps to a rotation
    noisy = a10.copy()
    noisy[:, 3:9] = noisy[:, 3:9] * 1.7 + np.random.default_rng(1).normal(0, 0.01, (64, 6))
    R3 = rotation.axis_angle_to_matrix(action10_to_raw7(noisy)[:, 3:6])
    assert np.abs(R3 - R1).max() < 0.05


@pytest.mark.parametrize("task", list(TASKS))
def test_seeded_reset_repeats_the_scene(task):
    env = make_env(task, "Panda", render=False)
    try:
        env.reset(11)
        first = env.object_poses()
        q_first = env.sim_state()
        env.reset(12)
        other = env.object_poses()
        env.reset(11)
        again = env.object_poses()
        assert set(first) == set(again)
        for name in first:
            np.testing.assert_allclose(again[name], first[name], atol=1e-12, err_msg=name)
        np.testing.assert_allclose(env.sim_state(), q_first, atol=1e-12)
        moved = [n for n in first if not np.allclose(first[n][:3], other[n][:3])]
        assert moved, "a different seed should place the objects differently"
    finally:
        env.close()


def test_stack_three_is_a_registered_robosuite_task():
    import robosuite
    from robosuite.environments.base import REGISTERED_ENVS

    assert "StackThree" in REGISTERED_ENVS
    env = robosuite.make("StackThree", robots="Panda", has_renderer=False, has_offscreen_renderer=False,
                         use_camera_obs=False)
    try:
        obs = env.reset()
        assert {"cubeA_pos", "cubeB_pos", "cubeC_pos"} <= set(obs)
        assert not env._check_success()
    finally:
        env.close()


def test_xarm7_grasp_check_uses_real_finger_pads():
    env = make_env("stack", "XArm7", render=False)
    try:
        gripper = env.raw.robots[0].gripper["right"]
        names = set(env.raw.sim.model.geom_names)
        pads = [g for group in gripper.important_geoms.values() for g in group]
        assert pads and all(g in names for g in pads)
    finally:
        env.close()


def _nearest_pixel_distance(mask, col, row):
    rows, cols = np.nonzero(mask)
    return float(np.min(np.hypot(cols - col, rows - row)))


@pytest.mark.parametrize("seed", [3, 4])
def test_camera_geometry_projects_onto_the_cube(lift_env, seed):
    """Project the cube centre with K and E and find it on the cube's pixels in a
    segmentation render of both views (eye-in-hand moved off its start pose)."""
    obs = lift_env.reset(seed)
    for _ in range(8):  # move the hand so the eye-in-hand camera is off its start pose
        obs, *_ = lift_env.step(pose_to_action10(obs["robot0_eef_pos"] + [0.0, 0.02, -0.01], DOWN_PANDA, -1.0))
    cube = lift_env.object_poses()["cube"][:3]
    cube_geoms = {lift_env.raw.sim.model.geom_name2id(g) for g in lift_env.raw.cube.visual_geoms}
    for cam, (K, E) in lift_env.camera_geometry().items():
        assert K.shape == (3, 3) and E.shape == (4, 4)
        np.testing.assert_allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-9)
        p = K @ (E @ np.append(cube, 1.0))[:3]
        assert p[2] > 0
        col, row = p[0] / p[2], p[1] / p[2]
        mask = np.isin(lift_env.render_segmentation(cam), list(cube_geoms))
        assert mask.sum() > 3, cam
        assert _nearest_pixel_distance(mask, col, row) <= 2.0, cam
        rows, cols = np.nonzero(mask)
        assert np.hypot(cols.mean() - col, rows.mean() - row) < 3.0, cam


def test_images_are_upright(lift_env):
    """In agentview a point above the cube projects higher in the image (smaller
    row) than the cube, and the rendered cube sits where it projects."""
    lift_env.reset(0)
    K, E = lift_env.camera_geometry()["agentview"]
    cube = lift_env.object_poses()["cube"][:3]
    rows = []
    for z in (0.0, 0.3):
        p = K @ (E @ np.append(cube + [0, 0, z], 1.0))[:3]
        rows.append(p[1] / p[2])
    assert rows[1] < rows[0] - 10


def test_full_quality_rendering():
    env = make_env("lift", "Panda", render=True, fast_render=False, image_size=64)
    try:
        obs = env.reset(0)
        assert obs["agentview_image"].shape == (64, 64, 3)
        K, _ = env.camera_geometry()["agentview"]
        assert K[0, 2] == pytest.approx(31.5)
        ctx = env.raw.sim._render_context_offscreen
        assert ctx.con.offSamples > 0  # robosuite's multisampled buffer
    finally:
        env.close()


def test_fast_rendering_buffer(lift_env):
    ctx = lift_env.raw.sim._render_context_offscreen
    assert (ctx.con.offWidth, ctx.con.offHeight, ctx.con.offSamples) == (84, 84, 0)
    assert set(CAMERAS) == {"agentview", "robot0_eye_in_hand"}


def test_several_rendering_envs_in_one_process(lift_env):
    """robosuite only makes a render context current when it creates it, and
    frees its GL objects whenever the context is garbage-collected: SimEnv makes
    its own context current for every render and frees it in its own context on
    close, so envs built and closed around another one leave its frames intact."""
    lift_env.reset(0)
    before = {cam: lift_env._render(cam) for cam in CAMERAS}
    for task in ("pickplacecan", "stack"):
        other = make_env(task, "Panda", render=True)
        other.reset(0)
        other_frame = other._render("agentview")
        lingering = other.raw.sim._render_context_offscreen  # a stray reference must not matter
        for cam in CAMERAS:
            np.testing.assert_array_equal(lift_env._render(cam), before[cam])
        np.testing.assert_array_equal(other._render("agentview"), other_frame)
        other.close()
        del lingering
        for cam in CAMERAS:
            np.testing.assert_array_equal(lift_env._render(cam), before[cam])


def test_xarm7_wrist_camera_looks_between_the_fingers():
    """The twin's XArm7 wrist camera (XARM7_WRIST_CAMERA) is aimed at the tool axis 30 cm
    out, and the gripper covers little of its view (11%); robosuite's own mount looks
    straight along the axis from behind the gripper's body, which covers 29% of the
    view and hides the table under the fingers. The Panda keeps robosuite's mount."""
    env = make_env("lift", "XArm7", render=True)
    try:
        env.reset(0)
        sim = env.raw.sim
        hand = sim.model.body_name2id("robot0_right_hand")
        aim = sim.data.xpos[hand] + sim.data.xmat[hand].reshape(3, 3) @ np.array([0.0, 0.0, 0.30])
        K, E = env.camera_geometry()["robot0_eye_in_hand"]
        p = K @ (E @ np.append(aim, 1.0))[:3]
        centre = (env.image_size - 1) / 2
        assert p[2] > 0 and np.hypot(p[0] / p[2] - centre, p[1] / p[2] - centre) < 0.5
        gripper_bodies = {i for i in range(sim.model.nbody) if sim.model.body(i).name.startswith("gripper0_")}
        seg = env.render_segmentation("robot0_eye_in_hand")
        on_gripper = np.isin(seg, [g for g in range(sim.model.ngeom) if sim.model.geom_bodyid[g] in gripper_bodies])
        assert on_gripper.mean() < 0.15
    finally:
        env.close()
    panda = make_env("lift", "Panda", render=False)
    try:
        cam = panda.raw.sim.model.camera_name2id("robot0_eye_in_hand")
        np.testing.assert_allclose(panda.raw.sim.model.cam_pos[cam], [0.05, 0.0, 0.0])
    finally:
        panda.close()
