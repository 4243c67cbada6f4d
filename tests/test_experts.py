"""Scripted experts: each succeeds in at least 9 of 10 seeded episodes (no
rendering). Seeds 1000-1009 were not used while the experts were written.

The (task, robot) runs are independent, so the module starts them all at once in
two worker processes and each test waits for its own."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import multiprocessing as mp  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

SEEDS = list(range(1000, 1010))
# longest first, so the two workers finish together
CASES = [
    ("stack_three", "Panda"),
    ("square", "Panda"),
    ("pickplacecan", "Panda"),
    ("square", "XArm7"),
    ("stack", "XArm7"),
    ("stack", "Panda"),
    ("lift", "XArm7"),
    ("lift", "Panda"),
]


def _run_case(task: str, robot: str) -> list[tuple[int, bool, int]]:
    import torch

    from training.sim.experts import success_rate

    torch.set_num_threads(1)
    _, results = success_rate(task, robot, SEEDS)
    return [(r.seed, r.success, r.steps) for r in results]


@pytest.fixture(scope="module")
def runs():
    pool = ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn"))
    futures = {case: pool.submit(_run_case, *case) for case in CASES}
    yield futures
    pool.shutdown(wait=False, cancel_futures=True)


@pytest.mark.parametrize("task,robot", CASES, ids=[f"{t}-{r}" for t, r in CASES])
def test_expert_succeeds(runs, task, robot):
    results = runs[(task, robot)].result(timeout=600)
    wins = [seed for seed, ok, _ in results if ok]
    failed = [seed for seed, ok, _ in results if not ok]
    assert len(wins) >= 9, f"{task}/{robot}: {len(wins)}/10, failed seeds {failed}"


def test_expert_actions_are_absolute_and_vary_between_episodes():
    """The expert's action is the 10-d absolute target (near the hand, gripper in
    [-1, 1], rot6d rows orthonormal), and two seeds give different motions."""
    from clients.sim.env import make_env
    from training.sim.experts import make_expert

    env = make_env("lift", "Panda", render=False)
    try:
        paths = []
        for seed in (0, 1):
            obs = env.reset(seed)
            expert = make_expert(env, seed)
            path = []
            for _ in range(15):
                action = expert.act(obs)
                assert action.shape == (10,)
                r1, r2 = action[3:6], action[6:9]
                assert abs(np.linalg.norm(r1) - 1) < 1e-9 and abs(np.linalg.norm(r2) - 1) < 1e-9
                assert abs(r1 @ r2) < 1e-9
                assert -1.0 <= action[9] <= 1.0
                assert np.linalg.norm(action[:3] - obs["robot0_eef_pos"]) < 0.1
                obs, *_ = env.step(action)
                path.append(action[:3])
            paths.append(np.array(path))
        steps = np.linalg.norm(np.diff(paths[0], axis=0), axis=1)
        assert steps.max() < 0.03  # rate-limited carrot
        assert np.abs(paths[0] - paths[1]).max() > 0.005
    finally:
        env.close()


def test_episodes_do_not_depend_on_what_ran_before():
    """Same seed, same episode: after another episode in the same env, and in a
    fresh env (what makes a resumed collection equal an uninterrupted one)."""
    from clients.sim.env import make_env
    from training.sim.experts import run_episode

    env, fresh = make_env("lift", "XArm7", render=False), make_env("lift", "XArm7", render=False)
    try:
        first = run_episode(env, 3)
        state = env.sim_state()
        run_episode(env, 8)
        again = run_episode(env, 3)
        np.testing.assert_array_equal(env.sim_state(), state)
        other = run_episode(fresh, 3)
        np.testing.assert_array_equal(fresh.sim_state(), state)
        assert first.success and first.steps == again.steps == other.steps
    finally:
        env.close()
        fresh.close()
