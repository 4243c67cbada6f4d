"""Prefix-conditioned sampling (issue 17): the guided sampler in torch and in the
exported graph, the protocol fields, the runtime's checks, and a served request."""

import json

import httpx
import numpy as np
import pytest

from clients import protocol as P
from clients.chunks import prefix_weights
from clients.errors import InvalidField
from clients.policy import Observation, Prefix
from service.local_policy import LocalBundlePolicy
from service.runtime import PolicyRuntime
from training.torch_policy import TorchPolicy

# exports graphs and starts a server: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

CAMS = ("agentview", "robot0_eye_in_hand")


def observation(seed: int = 0, frame_id: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    state = np.concatenate([rng.uniform(-0.2, 0.2, 3) + [0, 0, 1.0], rng.uniform(-1, 1, 6), [0.04]])
    return Observation(images={c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in CAMS},
                       state=state.astype(np.float32), frame_id=frame_id)


@pytest.fixture(scope="module")
def bundles(exported):
    """FocusPool-L1 with each head, prefix-conditioned, and the diffusion one without (the
    session's shared exports, tests/helpers/exports.py)."""
    return {"diffusion": exported("focuspool", "l1", "diffusion"), "flow": exported("focuspool", "l1", "flow"),
            "plain": exported("focuspool", "l1", "diffusion", prefix=False)}


def committed(rows: int, seed: int = 3) -> np.ndarray:
    """Plausible committed actions: positions in range, an orthonormal rot6d, a gripper value."""
    rng = np.random.default_rng(seed)
    pos = np.array([0.05, -0.02, 1.0]) + np.cumsum(rng.normal(0, 0.01, (rows, 3)), axis=0)
    rot6d = np.tile([1.0, 0, 0, 0, 1.0, 0], (rows, 1))
    return np.concatenate([pos, rot6d, np.full((rows, 1), -1.0)], axis=1).astype(np.float32)


def test_manifest_says_which_bundles_take_a_prefix(bundles):
    assert PolicyRuntime(bundles["diffusion"][1]).info()["prefix_conditioning"] == "ddim_inpaint"
    assert PolicyRuntime(bundles["flow"][1]).info()["prefix_conditioning"] == "flow_guidance"
    assert PolicyRuntime(bundles["plain"][1]).info()["prefix_conditioning"] is None
    assert LocalBundlePolicy(bundles["diffusion"][1]).spec.prefix_conditioning == "ddim_inpaint"


def test_without_a_prefix_the_prefix_graph_computes_the_plain_sampler(bundles):
    noise = np.random.default_rng(1).standard_normal((16, 10)).astype(np.float32)
    with_inputs = LocalBundlePolicy(bundles["diffusion"][1]).act(observation(), noise=noise).actions
    plain = LocalBundlePolicy(bundles["plain"][1]).act(observation(), noise=noise).actions
    np.testing.assert_array_equal(with_inputs, plain)


@pytest.mark.parametrize("schedule", ["hard", "soft"])
def test_ddim_inpainting_reproduces_the_committed_rows(bundles, schedule):
    policy = LocalBundlePolicy(bundles["diffusion"][1])
    noise = np.random.default_rng(1).standard_normal((16, 10)).astype(np.float32)
    free = policy.act(observation(), noise=noise).actions
    rows = committed(6)
    policy.reset()
    chunk = policy.act(observation(), noise=noise, prefix=Prefix(rows, steps=3, schedule=schedule))
    start = chunk.start
    # the rows that execute during the delay come out as committed (float32 round trip
    # through the normalizer), the rest stay the model's own
    np.testing.assert_allclose(chunk.actions[start:start + 3], rows[:3], atol=2e-6)
    later = slice(start + 3, start + 6)
    if schedule == "soft":  # pulled towards the committed rows, not onto them
        assert np.abs(chunk.actions[later] - rows[3:]).max() < np.abs(free[later] - rows[3:]).max()
    assert not np.allclose(chunk.actions[start + 8:], free[start + 8:], atol=1e-6)  # the model fills in knowing them


def test_flow_guidance_pulls_towards_the_prefix_and_agrees_with_torch(bundles):
    torch_policy, bundle = bundles["flow"]
    noise = np.random.default_rng(2).standard_normal((16, 10)).astype(np.float32)
    rows = committed(5)
    served = LocalBundlePolicy(bundle)
    free = served.act(observation(), noise=noise).actions
    served.reset()
    guided = served.act(observation(), noise=noise, prefix=Prefix(rows, steps=3, schedule="soft"))
    s = guided.start
    assert np.abs(guided.actions[s:s + 3] - rows[:3]).mean() < 0.5 * np.abs(free[s:s + 3] - rows[:3]).mean()
    ref = TorchPolicy(torch_policy)
    ref.act(observation(), noise=noise)  # the same two-frame history as the served one
    ref.reset()
    want = ref.act(observation(), noise=noise, prefix=Prefix(rows, steps=3, schedule="soft")).actions
    np.testing.assert_allclose(guided.actions, want, atol=1e-4)


def test_torch_and_the_bundle_agree_on_a_guided_ddim_chunk(bundles):
    torch_policy, bundle = bundles["diffusion"]
    noise = np.random.default_rng(4).standard_normal((16, 10)).astype(np.float32)
    prefix = Prefix(committed(4), steps=2, schedule="soft")
    got = LocalBundlePolicy(bundle).act(observation(), noise=noise, prefix=prefix).actions
    want = TorchPolicy(torch_policy).act(observation(), noise=noise, prefix=prefix).actions
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_the_runtime_refuses_bad_prefixes_naming_the_field(bundles):
    rt = PolicyRuntime(bundles["diffusion"][1])
    obs = observation()
    cases = [
        (Prefix(np.zeros((16, 10), np.float32), 1), "prefix"),  # 16 rows: only 15 fit after action_start
        (Prefix(np.zeros((3, 7), np.float32), 1), "prefix"),
        (Prefix(np.full((3, 10), np.nan, np.float32), 1), "prefix"),
        (Prefix(np.zeros((3, 10), np.float32), 4), "prefix_steps"),
        (Prefix(np.zeros((3, 10), np.float32), 1, "smooth"), "prefix_schedule"),
        (Prefix(np.zeros((3, 10), np.float32), 1, ""), "prefix_schedule"),  # not "soft"
    ]
    for prefix, field in cases:
        with pytest.raises(InvalidField) as err:
            rt.prepare("s", obs.images, obs.state, prefix=prefix)
        assert err.value.field == field, prefix
    with pytest.raises(InvalidField, match="does not take a prefix"):
        PolicyRuntime(bundles["plain"][1]).prepare("s", obs.images, obs.state,
                                                   prefix=Prefix(np.zeros((3, 10), np.float32), 1))


def test_protocol_prefix_fields_round_trip_and_are_checked():
    rows = committed(4)
    req = P.ActRequest("s", {"agentview": np.zeros((2, 2, 3), np.uint8)}, [0.0] * 10, prefix=Prefix(rows, 2, "hard"))
    for fmt in ("msgpack", "json"):
        back = P.decode_request(P.encode_request(req, fmt), fmt)
        np.testing.assert_array_equal(back.prefix.actions, rows)
        assert (back.prefix.steps, back.prefix.schedule) == (2, "hard")
    plain = P.decode_request(P.encode_request(P.ActRequest("s", req.images, req.state)))
    assert plain.prefix is None
    import msgpack

    body = msgpack.unpackb(P.encode_request(req))
    for change, field in ((dict(prefix_steps=5), "prefix_steps"), (dict(prefix_schedule="x"), "prefix_schedule"),
                          (dict(prefix_steps=True), "prefix_steps")):
        with pytest.raises(InvalidField) as err:
            P.decode_request(msgpack.packb({**body, **change}))
        assert err.value.field == field
    no_prefix = {k: v for k, v in body.items() if k != "prefix"}
    with pytest.raises(InvalidField, match="needs a prefix"):
        P.decode_request(msgpack.packb(no_prefix))


def test_prefix_weights_follow_the_rtc_schedule():
    w = prefix_weights(6, 2, "soft")
    assert w[:2].tolist() == [1.0, 1.0]
    assert np.all(np.diff(w[2:]) < 0) and 0 < w[-1] < w[2] < 1
    assert prefix_weights(6, 2, "hard").tolist() == [1, 1, 0, 0, 0, 0]


def test_a_served_request_with_a_prefix_over_http_and_a_bad_one_gets_a_4xx(bundles):
    from clients.errors import ServiceError
    from clients.remote import connect_policy
    from service.testing import RunningServer

    rows = committed(5)
    with RunningServer(bundles["diffusion"][1]) as srv:
        policy = connect_policy(srv.url, session_id="prefix-http")
        assert policy.spec.prefix_conditioning == "ddim_inpaint"
        chunk = policy.act(observation(), prefix=Prefix(rows, steps=5, schedule="hard"))
        np.testing.assert_allclose(chunk.actions[chunk.start:chunk.start + 5], rows, atol=2e-6)
        with httpx.stream("GET", srv.url + "/ui/events", timeout=10) as resp:  # the operator page's view of it
            event = json.loads(next(iter(resp.iter_lines())).removeprefix("data: "))
        (session,) = [s for s in event["sessions"] if s["id"] == "prefix-http"]
        assert session["chunk"]["prefix_rows"] == 5
        with pytest.raises(ServiceError) as err:
            policy.act(observation(frame_id=1), prefix=Prefix(np.zeros((3, 4), np.float32), steps=1))
        assert isinstance(err.value, InvalidField) and err.value.field == "prefix"  # a 422, from the server
        again = policy.act(observation(frame_id=2))  # the server keeps serving
        assert again.actions.shape == (16, 10)
