"""The simulator run "as a real robot would" (issue 17): injected delays in stepped
time repeat for a seed, and the prefix mode reaches the served bundle."""

from pathlib import Path

import numpy as np
import pytest

from clients.policy import noise_stream
from clients.sim.env import make_env
from clients.sim.episodes import run_episode, sim_executor_config
from service.local_policy import LocalBundlePolicy

# starts simulators: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

BUNDLE = Path(__file__).resolve().parents[1] / "service" / "default_bundle"


class Recording:
    """The bundle policy, keeping every chunk and the prefix each request carried."""

    def __init__(self, policy):
        self.policy, self.chunks, self.prefixes = policy, [], []

    @property
    def spec(self):
        return self.policy.spec

    def reset(self):
        self.policy.reset()

    def close(self):
        self.policy.close()

    def act(self, observation, noise=None, prefix=None):
        self.prefixes.append(prefix)
        chunk = self.policy.act(observation, noise=noise, prefix=prefix)
        self.chunks.append(chunk.actions.copy())
        return chunk


@pytest.fixture(scope="module")
def env():
    with make_env("lift", "Panda") as e:
        yield e


def episode(env, delay_seed, prefix="off"):
    policy = Recording(LocalBundlePolicy(BUNDLE, session_id="rt"))
    config = sim_executor_config(delay_ms=150.0, delay_jitter_ms=80.0, delay_seed=delay_seed, low_water=6, rows=15,
                                 prefix=prefix)
    res = run_episode(policy, env, 123, config=config, max_steps=40,
                      noise_fn=noise_stream(1, 123, policy.spec))
    return res, policy


def test_an_injected_delay_episode_repeats_exactly_for_its_seed(env):
    a, pa = episode(env, 7)
    b, pb = episode(env, 7)
    c, _ = episode(env, 8)
    assert a.steps == b.steps == 40
    assert a.executor.delay_ticks == b.executor.delay_ticks
    assert len(set(a.executor.delay_ticks[1:])) > 1  # the jitter moved the delays
    assert len(pa.chunks) == len(pb.chunks) > 3
    for x, y in zip(pa.chunks, pb.chunks):
        np.testing.assert_array_equal(x, y)
    assert a.executor.jerk == b.executor.jerk  # the commanded motion itself repeats
    assert c.executor.delay_ticks != a.executor.delay_ticks  # another seed, other delays


def test_the_prefix_mode_sends_the_queue_and_the_chunk_continues_it(env):
    res, policy = episode(env, 7, prefix="hard")
    sent = [(p, c) for p, c in zip(policy.prefixes, policy.chunks) if p is not None]
    assert res.executor.prefix_requests == len(sent) >= 3
    for p, chunk in sent:
        assert 1 <= p.steps <= len(p.actions) and p.schedule == "hard"
        # the rows that execute during the delay come back as sent (DDIM inpainting)
        np.testing.assert_allclose(chunk[1:1 + p.steps], p.actions[:p.steps], atol=1e-5)
