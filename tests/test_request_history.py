"""Requests that carry their earlier frames, end to end: real servers (uvicorn on
127.0.0.1, Zenoh on loopback) of one test bundle, the remote policies and the executor.
A request with its history is whole, so a replica that never saw the robot answers it
with the chunk, under the same noise, that the replica which served it all along gives."""

import httpx
import numpy as np
import pytest

from clients.errors import InvalidField
from clients.executor import ChunkExecutor, ExecutorConfig
from clients.policy import Observation
from clients.protocol import ActRequest, HistoryFrame
from clients.remote import HttpPolicy, ZenohQueryPolicy, explain_refusal
from service.testing import RunningServer, metric_value
from training.synthetic_bundle import random_images, random_state, write_test_bundle


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("history") / "bundle")


@pytest.fixture(scope="module")
def replicas(tb):
    with RunningServer(tb.path, max_age_s=30) as a, RunningServer(tb.path, max_age_s=30, seed=99) as b:
        yield a, b


def observations(tb, n, seed=0):
    rng = np.random.default_rng(seed)
    return [Observation(images=random_images(tb, rng), state=random_state(tb, rng), frame_id=i) for i in range(n)]


def test_a_replica_that_never_saw_the_robot_gives_the_same_chunk(tb, replicas):
    a, b = replicas
    obs = observations(tb, 6, seed=1)
    noise = np.random.default_rng(2).standard_normal((16, 10)).astype(np.float32)
    with HttpPolicy(a.url, session_id="arm-7") as pa, \
            ZenohQueryPolicy([b.zenoh_endpoint], session_id="arm-7", namespace="test") as pb:
        for k in range(1, 5):  # replica A serves the robot's first ticks
            pa.act(Observation(**{**obs[k].__dict__, "history": (obs[k - 1],)}), noise=noise)
        last = Observation(**{**obs[5].__dict__, "history": (obs[4],)})
        on_a = pa.act(last, noise=noise)
        on_b = pb.act(last, noise=noise)  # replica B's first request from this robot, on the other transport
    np.testing.assert_allclose(on_b.actions, on_a.actions, atol=1e-6)
    # the chunk is the model's on the two frames, as the bundle's own reference computes it
    f4, f5 = (tb.features(o.images, np.concatenate([np.asarray(o.state[k], np.float32) for k, _ in tb.state]))
              for o in obs[4:6])
    np.testing.assert_allclose(on_a.actions, tb.action(np.stack([f4, f5]), noise), atol=1e-4)
    for server in (a, b):  # neither kept a history for the robot
        assert server.server.core.runtime.sessions() == []


@pytest.mark.parametrize("frames,encoded,cached", [("tick", 5, 0), ("request", 3, 2)])
def test_the_executor_sends_earlier_frames_and_the_server_keeps_none(tb, replicas, frames, encoded, cached):
    """Requests at ticks 0, 8 and 16. "tick": each later request brings the tick before
    it, a frame the server has not seen (2 encoded); "request": it brings the previous
    request's frame, which the server's frame cache still holds (1 encoded)."""
    a, _ = replicas
    obs = iter(observations(tb, 40, seed=3 if frames == "tick" else 4))  # frames no earlier test sent

    class Robot:
        def observe(self):
            return next(obs)

        def apply(self, action):
            pass

    def count(name: str) -> float:
        return metric_value(httpx.get(f"{a.url}/metrics").text, name)

    before = count("focuspool_encoder_frames"), count("focuspool_cached_frames")
    with HttpPolicy(a.url, session_id=f"arm-{frames}") as policy:
        ex = ChunkExecutor(policy, ExecutorConfig(clock="stepped", rate_hz=10.0, frames=frames))
        ex.reset()
        for _ in range(17):
            ex.step(Robot())
    assert ex.stats.chunks == 3
    assert count("focuspool_encoder_frames") - before[0] == encoded
    assert count("focuspool_cached_frames") - before[1] == cached
    assert f"arm-{frames}" not in a.server.core.runtime.sessions()


def test_too_many_earlier_frames_get_a_field_error_and_the_server_keeps_serving(tb, replicas):
    a, _ = replicas
    obs = observations(tb, 3, seed=5)
    with HttpPolicy(a.url, session_id="arm-9") as policy:
        with pytest.raises(InvalidField) as e:
            policy.act(Observation(**{**obs[2].__dict__, "history": (obs[0], obs[1])}))
        assert e.value.field == "history"
        assert policy.act(Observation(**{**obs[2].__dict__, "history": (obs[1],)})).actions.shape == (16, 10)


def test_a_server_that_predates_history_is_explained():
    req = ActRequest(session_id="s", images={}, state=[0.0], history=[HistoryFrame(images={}, state=[0.0])])
    old = InvalidField("unknown field(s) ['history']", "history")
    out = explain_refusal(old, req)
    assert out.field == "history" and "upgrade the server" in out.message and "--frames server" in out.message
    other = InvalidField("history must be a list of at most 1 earlier frame(s)", "history")
    assert explain_refusal(other, req) is other  # a current server's own refusal passes unchanged
    plain = ActRequest(session_id="s", images={}, state=[0.0])
    assert explain_refusal(old, plain) is old
