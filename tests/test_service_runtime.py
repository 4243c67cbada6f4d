"""PolicyRuntime on real onnxruntime sessions of test bundles: numerics, preprocessing,
observation history / frame cache, batching, validation errors."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from clients.errors import InvalidField
from service.runtime import PolicyRuntime
from training.synthetic_bundle import random_images, random_state, write_test_bundle


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("rt") / "bundle", external_data=True)


@pytest.fixture
def rt(tb):
    r = PolicyRuntime(tb.path, intra_op_threads=1, warmup_runs=1, seed=0, max_batch=4)
    yield r
    r.close()


def flat(tb, state):
    return np.concatenate([np.asarray(state[k], np.float32) for k, _ in tb.state])


def frames(tb, n, seed=0):
    rng = np.random.default_rng(seed)
    return [(random_images(tb, rng), random_state(tb, rng)) for _ in range(n)]


def test_preprocessing_is_centre_crop_div255_chw(tb, rt):
    img = np.arange(84 * 84 * 3, dtype=np.uint32).reshape(84, 84, 3).astype(np.uint8)
    out = rt.preprocess_image("agentview", img)
    assert out.shape == (3, 76, 76) and out.dtype == np.float32
    np.testing.assert_array_equal(out, img[4:80, 4:80].transpose(2, 0, 1).astype(np.float32) / 255.0)


def test_act_matches_numpy_reference_and_history(tb, rt):
    (im0, st0), (im1, st1), (im2, st2) = frames(tb, 3)
    noise = np.random.default_rng(5).standard_normal((16, 10)).astype(np.float32)
    f0, f1, f2 = (tb.features(i, flat(tb, s)) for i, s in ((im0, st0), (im1, st1), (im2, st2)))
    r0 = rt.act("s", im0, st0, noise=noise)
    assert r0.action.shape == (16, 10) and r0.action.dtype == np.float32
    # the first request fills the history by repeating its frame
    np.testing.assert_allclose(r0.action, tb.action(np.stack([f0, f0]), noise), atol=1e-4)
    assert r0.history_started and r0.encoded
    r1 = rt.act("s", im1, st1, noise=noise)
    np.testing.assert_allclose(r1.action, tb.action(np.stack([f0, f1]), noise), atol=1e-4)  # oldest first
    r2 = rt.act("s", im2, flat(tb, st2), noise=noise)  # flat state vector works too
    np.testing.assert_allclose(r2.action, tb.action(np.stack([f1, f2]), noise), atol=1e-4)
    for cam in ("agentview", "robot0_eye_in_hand"):
        np.testing.assert_allclose(r2.attention[cam], tb.attention(cam, im2[cam]), atol=1e-6)
        assert r2.attention[cam].shape == (10, 10)
    assert r2.action_sim7.shape == (16, 7)
    assert set(r2.timing) >= {"preprocess_ms", "encode_ms", "sample_ms", "inference_ms"}
    assert all(v >= 0 for v in r2.timing.values())


def test_each_frame_is_encoded_once(tb, rt):
    fr = frames(tb, 5, seed=1)
    for i, (im, st) in enumerate(fr):
        rt.act("cam", im, st, frame_id=i)
    assert rt.stats.encoder_frames == 5  # not 2 per request although To = 2
    assert rt.stats.sampler_items == 5
    # a retry of the last frame (same frame_id) is not encoded and does not advance history
    noise = np.zeros((16, 10), np.float32)
    a = rt.act("cam", *fr[4], frame_id=4, noise=noise)
    assert not a.encoded and rt.stats.encoder_frames == 5 and rt.stats.repeated_frames == 1
    f3, f4 = (tb.features(im, flat(tb, st)) for im, st in fr[3:5])
    np.testing.assert_allclose(a.action, tb.action(np.stack([f3, f4]), noise), atol=1e-4)
    assert rt.session_frames("cam") == 5


def test_reset_restarts_history(tb, rt):
    (im0, st0), (im1, st1) = frames(tb, 2, seed=2)
    noise = np.zeros((16, 10), np.float32)
    rt.act("r", im0, st0)
    assert rt.reset("r") and not rt.reset("r")
    r = rt.act("r", im1, st1, noise=noise)
    f1 = tb.features(im1, flat(tb, st1))
    assert r.history_started
    np.testing.assert_allclose(r.action, tb.action(np.stack([f1, f1]), noise), atol=1e-4)
    r = rt.act("r", im0, st0, noise=noise, reset=True)  # the request flag does the same
    f0 = tb.features(im0, flat(tb, st0))
    np.testing.assert_allclose(r.action, tb.action(np.stack([f0, f0]), noise), atol=1e-4)


def test_batch_equals_sequential(tb):
    fr = frames(tb, 6, seed=3)
    noise = [np.random.default_rng(i).standard_normal((16, 10)).astype(np.float32) for i in range(6)]
    seq = PolicyRuntime(tb.path, seed=0, max_batch=8)
    bat = PolicyRuntime(tb.path, seed=0, max_batch=4)
    sids = ["a", "b", "c", "a", "b", "d"]  # repeats of a session are applied in order
    expected = [seq.act(s, *f, noise=n).action for s, f, n in zip(sids, fr, noise)]
    obs = [bat.prepare(s, *f, noise=n) for s, f, n in zip(sids, fr, noise)]
    got = bat.act_batch(obs)
    for e, g in zip(expected, got):
        np.testing.assert_allclose(g.action, e, atol=1e-5)
    assert bat.stats.encoder_frames == 6
    assert bat.stats.encoder_calls == 2  # round 1: a, b, c, d (max_batch 4); round 2: a, b
    assert [g.batch_size for g in got] == [4, 4, 4, 2, 2, 4]


@pytest.mark.parametrize("change,field,words", [
    (lambda im, st: im.pop("robot0_eye_in_hand"), "images.robot0_eye_in_hand", ["missing"]),
    (lambda im, st: im.update(extra=im["agentview"]), "images.extra", ["unknown camera"]),
    (lambda im, st: im.update(agentview=im["agentview"][:80]), "images.agentview", ["84x84", "80x84"]),
    (lambda im, st: im.update(agentview=im["agentview"].astype(np.float32)), "images.agentview", ["uint8"]),
    (lambda im, st: im.update(agentview=im["agentview"][..., :1]), "images.agentview", ["(H, W, 3)"]),
    (lambda im, st: im.update(agentview=np.zeros((84, 84, 4), np.uint8)), "images.agentview", ["(H, W, 3)"]),
    (lambda im, st: im.update(agentview=np.zeros((84, 84), np.uint8)), "images.agentview", ["(H, W, 3)"]),
    (lambda im, st: st.pop("gripper"), "state.gripper", ["missing"]),
    (lambda im, st: st.update(gripper=[1.0, 2.0]), "state.gripper", ["1 numbers"]),
    (lambda im, st: st.update(eef_pos=[np.nan, 0, 0]), "state.eef_pos", ["NaN"]),
    (lambda im, st: st.update(eef_pos=[np.inf, 0, 0]), "state.eef_pos", ["NaN or infinity"]),
    (lambda im, st: st.update(eef_pos=[1e39, 0, 0]), "state.eef_pos", ["float32"]),
    (lambda im, st: st.update(joint=[0.0]), "state.joint", ["unknown state key"]),
])
def test_bad_inputs_are_refused_naming_the_field(tb, rt, change, field, words):
    im, st = frames(tb, 1, seed=4)[0]
    change(im, st)
    with pytest.raises(InvalidField) as exc:
        rt.act("bad", im, st)
    assert exc.value.field == field
    for w in words:
        assert w in str(exc.value)
    assert "bad" not in rt.sessions()
    # the runtime keeps working
    im, st = frames(tb, 1, seed=4)[0]
    assert rt.act("good", im, st).action.shape == (16, 10)


def test_flat_state_and_noise_shape_are_checked(tb, rt):
    im, st = frames(tb, 1)[0]
    with pytest.raises(InvalidField, match="10 numbers") as exc:
        rt.act("x", im, np.zeros(9))
    assert exc.value.field == "state"
    with pytest.raises(InvalidField) as exc:
        rt.act("x", im, st, noise=np.zeros((16, 9)))
    assert exc.value.field == "noise"


def test_sessions_are_bounded(tb):
    r = PolicyRuntime(tb.path, max_sessions=3)
    for i, (im, st) in enumerate(frames(tb, 5)):
        r.act(f"s{i}", im, st)
    assert r.sessions() == ["s2", "s3", "s4"] and r.stats.sessions_evicted == 2


def test_model_without_attention_and_other_dims(tmp_path):
    tb = write_test_bundle(tmp_path / "b", cameras=(("front", (64, 48), (60, 40)),), attention_hw=None,
                           state=(("q", 7),), horizon=8, action_dim=7, n_obs_steps=3)
    r = PolicyRuntime(tb.path)
    rng = np.random.default_rng(0)
    res = r.act("x", {"front": rng.integers(0, 255, (64, 48, 3), dtype=np.uint8)}, rng.normal(size=7))
    assert res.action.shape == (8, 7) and res.attention == {} and res.action_sim7 is None
    with pytest.raises(InvalidField, match="64x48"):
        r.act("x", {"front": np.zeros((48, 64, 3), np.uint8)}, np.zeros(7))


def test_threads_and_spinning_are_configurable(tb):
    r = PolicyRuntime(tb.path, intra_op_threads=2, allow_spinning=True)
    assert r.info()["threads"] == {"intra_op_threads": 2, "inter_op_threads": 1, "allow_spinning": True,
                                   "thread_pool": "per-session"}
    assert r.bundle.encoder.get_session_options().intra_op_num_threads == 2
    assert r.bundle.encoder.get_session_options().get_session_config_entry("session.intra_op.allow_spinning") == "1"


def test_global_thread_pool_is_shared(tb):
    """onnxruntime's global pool is process-wide, so this runs in a fresh interpreter."""
    code = textwrap.dedent(f"""
        import os, numpy as np
        from service.runtime import PolicyRuntime
        before = len(os.listdir('/proc/self/task'))
        rts = [PolicyRuntime({str(tb.path)!r}, thread_pool='global', intra_op_threads=2) for _ in range(3)]
        for r in rts:
            r.warmup(1)
        after = len(os.listdir('/proc/self/task'))
        assert not rts[0].bundle.encoder.get_session_options().use_per_session_threads
        print(after - before)
        try:
            PolicyRuntime({str(tb.path)!r}, thread_pool='per-session')
        except RuntimeError as e:
            print('refused', 'global thread pool' in str(e))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    lines = out.stdout.split()
    assert int(lines[0]) <= 2  # one pool (1 extra worker thread + maybe 1), not 6 sessions' pools
    assert lines[1:] == ["refused", "True"]


def test_warmup_marks_ready_and_does_not_touch_sessions(tb):
    r = PolicyRuntime(tb.path)
    assert not r.warmed
    r.warmup(2)
    assert r.warmed and r.sessions() == [] and r.stats.encoder_frames == 0
