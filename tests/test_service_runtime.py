"""PolicyRuntime on real onnxruntime sessions of test bundles: numerics, preprocessing,
observation history / frame cache, batching, validation errors."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from clients.chunks import Prefix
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


# -- the gaps a mutation run found (docs/mutation.md) ------------------------------------------

@pytest.mark.parametrize("bad,field,words", [
    (lambda st: np.zeros(10, bool), "state", ["dtype bool"]),
    (lambda st: [True] * 10, "state", ["dtype bool"]),
    (lambda st: np.array(["0.5"] * 10), "state", ["dtype <U3"]),  # numeric strings are not numbers either
    (lambda st: "0123456789", "state", ["dtype <U10"]),
    (lambda st: np.zeros(10, complex), "state", ["dtype complex128"]),
    (lambda st: [None] * 10, "state", ["dtype object"]),
    (lambda st: [[0.0] * 5, [0.0] * 4, 0.0], "state", ["must be numbers"]),  # ragged
    (lambda st: [0.0] * 9 + [[0.0]], "state", ["must be numbers"]),  # ragged
    (lambda st: {**st, "eef_pos": np.array([True, False, True])}, "state.eef_pos", ["dtype bool"]),
    (lambda st: {**st, "eef_pos": np.array(["1", "2", "3"])}, "state.eef_pos", ["dtype <U1"]),
    (lambda st: {**st, "eef_pos": [[0.1, 0.2], [0.3]]}, "state.eef_pos", ["must be numbers"]),  # ragged
    (lambda st: {**st, "gripper": [0.04, [0.0]]}, "state.gripper", ["must be numbers"]),  # ragged
    (lambda st: {**st, "gripper": 0.04}, "state.gripper", ["1 numbers"]),  # a scalar is not a (1,) vector
    (lambda st: np.zeros((2, 5)), "state", ["10 numbers"]),
    (lambda st: np.zeros(11), "state", ["10 numbers"]),
    (lambda st: np.float64(1.0), "state", ["10 numbers"]),
], ids=["bool-array", "bool-list", "numeric-strings", "string", "complex", "none", "ragged", "ragged-tail",
        "bool-key", "string-key", "ragged-key", "ragged-scalar-key", "scalar-key", "2d", "11", "scalar"])
def test_a_state_that_is_not_a_vector_of_numbers_is_refused_naming_the_field(tb, rt, bad, field, words):
    im, st = frames(tb, 1, seed=6)[0]
    with pytest.raises(InvalidField) as exc:
        rt.prepare("s", im, bad(st))
    assert exc.value.field == field
    for w in words:
        assert w in str(exc.value)


@pytest.mark.parametrize("image,words", [
    ([[[0, 0, 0]] * 84] * 84, ["numpy array", "list"]),  # numbers, but not an array
    (b"\x00" * (84 * 84 * 3), ["numpy array", "bytes"]),
    (None, ["numpy array", "NoneType"]),
    ("agentview.png", ["numpy array", "str"]),
    (np.zeros((84, 84, 3), np.int64), ["uint8"]),
    (np.zeros((84, 84, 3), bool), ["uint8"]),
    (np.zeros((84, 84, 3, 1), np.uint8), ["(H, W, 3)"]),
    (np.zeros((3, 84, 84), np.uint8), ["(H, W, 3)"]),
    (np.zeros((84, 83, 3), np.uint8), ["84x84", "84x83"]),
], ids=["nested-list", "bytes", "none", "path", "int64", "bool", "4d", "chw", "83-wide"])
def test_an_image_that_is_not_an_rgb_uint8_array_is_an_invalid_field(tb, rt, image, words):
    im, st = frames(tb, 1, seed=7)[0]
    im["agentview"] = image
    with pytest.raises(InvalidField) as exc:
        rt.prepare("s", im, st)
    assert exc.value.field == "images.agentview"
    for w in words:
        assert w in str(exc.value)


def test_a_decoded_but_not_yet_read_image_file_is_an_invalid_field(tb, rt):
    from clients import protocol as P

    im, st = frames(tb, 1, seed=7)[0]
    im["agentview"] = P.ImageFile(b"\x89PNG", "images.agentview")
    with pytest.raises(InvalidField, match="numpy array") as exc:
        rt.prepare("s", im, st)
    assert exc.value.field == "images.agentview"


def test_an_unknown_camera_is_refused_by_preprocess_image(rt):
    with pytest.raises(InvalidField, match="unknown camera") as exc:
        rt.preprocess_image("thermal", np.zeros((84, 84, 3), np.uint8))
    assert exc.value.field == "images.thermal"


def test_preprocessing_crops_the_centre_of_a_frame_of_odd_margins(tmp_path):
    tb = write_test_bundle(tmp_path / "odd", cameras=(("front", (9, 7), (4, 2)),), attention_hw=None,
                           state=(("q", 2),), horizon=4, action_dim=3, n_obs_steps=1)
    r = PolicyRuntime(tb.path)
    img = np.arange(9 * 7 * 3).reshape(9, 7, 3).astype(np.uint8)
    out = r.preprocess_image("front", img)
    top, left = (9 - 4) // 2, (7 - 2) // 2  # 2, 2
    assert out.shape == (3, 4, 2) and out.dtype == np.float32
    np.testing.assert_array_equal(out, img[top:top + 4, left:left + 2].transpose(2, 0, 1) / np.float32(255.0))
    r.close()


def test_values_are_checked_and_converted_to_float32(tb, rt):
    im, st = frames(tb, 1, seed=8)[0]
    ints = {**st, "eef_pos": np.array([1, 2, 3], np.int64)}
    obs = rt.prepare("s", im, ints)
    assert obs.state.dtype == np.float32 and obs.state[:3].tolist() == [1.0, 2.0, 3.0]
    edge = {**st, "eef_pos": [1e4, -1e4, 0.0]}  # the bound itself passes
    assert rt.prepare("s", im, edge).state[0] == np.float32(1e4)
    for big in ([1e38, 0.0, 0.0], [0.0, -1.0001e4, 0.0]):  # finite float32, but no robot's state
        with pytest.raises(InvalidField, match="within") as exc:
            rt.prepare("s", im, {**st, "eef_pos": big})
        assert exc.value.field == "state.eef_pos"
    with pytest.raises(InvalidField, match="within") as exc:
        rt.prepare("s", im, np.r_[flat(tb, st)[:-1], 3e38])
    assert exc.value.field == "state"
    for bad in ([np.nan, 0, 0], [0, -np.inf, 0], [0, 0, -1e39]):
        with pytest.raises(InvalidField, match="NaN or infinity") as exc:
            rt.prepare("s", im, {**st, "eef_pos": bad})
        assert exc.value.field == "state.eef_pos"


def test_noise_is_bounded_and_frame_id_must_be_an_integer(tb, rt):
    from service.runtime import NOISE_LIMIT

    im, st = frames(tb, 1, seed=9)[0]
    edge = np.zeros((16, 10), np.float32)
    edge[3, 4] = -NOISE_LIMIT
    assert rt.prepare("s", im, st, noise=edge).noise[3, 4] == -NOISE_LIMIT
    for v in (NOISE_LIMIT * 1.001, -NOISE_LIMIT * 1.001):
        over = edge.copy()
        over[0, 0] = v
        with pytest.raises(InvalidField, match="standard-normal") as exc:
            rt.prepare("s", im, st, noise=over)
        assert exc.value.field == "noise"
    with pytest.raises(InvalidField) as exc:
        rt.prepare("s", im, st, noise=np.zeros((16, 10), bool))
    assert exc.value.field == "noise"
    for fid in (True, 1.0, "7"):
        with pytest.raises(InvalidField) as exc:
            rt.prepare("s", im, st, frame_id=fid)
        assert exc.value.field == "frame_id"
    assert rt.prepare("s", im, st, frame_id=np.int64(5)).frame_id == 5
    for sid in ("", None, 7):
        with pytest.raises(InvalidField) as exc:
            rt.prepare(sid, im, st)
        assert exc.value.field == "session_id"
    with pytest.raises(InvalidField) as exc:
        rt.prepare("s", [im["agentview"]], st)
    assert exc.value.field == "images"


def test_a_prefix_for_a_model_without_prefix_conditioning_is_refused(tb, rt):
    im, st = frames(tb, 1, seed=10)[0]
    with pytest.raises(InvalidField, match="does not take a prefix") as exc:
        rt.prepare("s", im, st, prefix=np.zeros((3, 10), np.float32))
    assert exc.value.field == "prefix"


def _takes_prefix(rt):
    """The runtime, told its model takes a prefix: ``prepare`` checks and places one
    without running a graph, so the manifest's flag is all it needs."""
    m = rt.manifest
    rt.manifest = m.model_copy(update={"sampler": m.sampler.model_copy(update={"prefix": "ddim_inpaint"})})
    assert rt.manifest.supports_prefix
    return rt


def test_a_prefix_is_placed_at_the_observations_row_with_its_weights(tb, rt):
    from clients import layout

    _takes_prefix(rt)
    im, st = frames(tb, 1, seed=11)[0]
    start = layout.action_start(rt.n_obs_steps)
    rows = np.arange(30, dtype=np.float32).reshape(3, 10)
    target, weight = rt.prepare("s", im, st, prefix=Prefix(rows, 1, "hard")).prefix
    assert target.shape == (16, 10) and weight.shape == (16,)
    np.testing.assert_array_equal(target[start:start + 3], rows)
    assert not target[:start].any() and not target[start + 3:].any()
    assert weight.tolist() == [0.0] * start + [1.0, 0.0, 0.0] + [0.0] * (16 - start - 3)
    _, weight = rt.prepare("s", im, st, prefix=Prefix(rows, None, None)).prefix  # wire defaults: all rows, soft
    assert weight.tolist() == [0.0] * start + [1.0] * 3 + [0.0] * (16 - start - 3)
    _, weight = rt.prepare("s", im, st, prefix=Prefix(rows, np.int64(0))).prefix
    assert 0 < weight[start + 1] < weight[start] < 1  # soft: decaying after the executed (no) rows
    room = 16 - start
    assert rt.prepare("s", im, st, prefix=Prefix(np.zeros((room, 10)), room)).prefix[1][start:].all()
    target, weight = rt.prepare("s", im, st, prefix=Prefix(np.full((1, 10), 2.0), 1)).prefix  # a single row will do
    assert target[start].tolist() == [2.0] * 10 and weight.tolist() == [0.0] * start + [1.0] + [0.0] * (room - 1)


@pytest.mark.parametrize("kw,field", [
    ({"prefix": np.zeros((0, 10))}, "prefix"),
    ({"prefix": np.zeros((16, 10))}, "prefix"),  # more rows than the chunk has from the observation on
    ({"prefix": np.zeros((3, 9))}, "prefix"),
    ({"prefix": np.zeros(10)}, "prefix"),
    ({"prefix": np.zeros((3, 10), bool)}, "prefix"),
    ({"prefix": np.full((3, 10), np.nan)}, "prefix"),
    ({"prefix": np.zeros((3, 10)), "prefix_steps": 4}, "prefix_steps"),
    ({"prefix": np.zeros((3, 10)), "prefix_steps": -1}, "prefix_steps"),
    ({"prefix": np.zeros((3, 10)), "prefix_steps": True}, "prefix_steps"),
    ({"prefix": np.zeros((3, 10)), "prefix_steps": 1.0}, "prefix_steps"),
    ({"prefix": np.zeros((3, 10)), "prefix_schedule": "firm"}, "prefix_schedule"),
])
def test_a_bad_prefix_is_refused_naming_the_field(tb, rt, kw, field):
    _takes_prefix(rt)
    im, st = frames(tb, 1, seed=12)[0]
    prefix = Prefix(kw["prefix"], kw.get("prefix_steps"), kw.get("prefix_schedule"))  # the fields as they came
    with pytest.raises(InvalidField) as exc:
        rt.prepare("s", im, st, prefix=prefix)
    assert exc.value.field == field


def test_preprocess_ms_is_the_time_prepare_took(tb, rt, monkeypatch):
    from types import SimpleNamespace

    import service.runtime as runtime_module

    readings = iter([10.0, 10.25])
    monkeypatch.setattr(runtime_module, "time", SimpleNamespace(perf_counter=lambda: next(readings)))
    im, st = frames(tb, 1, seed=13)[0]
    assert rt.prepare("s", im, st).preprocess_ms == pytest.approx(250.0)


# -- requests that carry their earlier frames (stateless) -----------------------------------


def test_history_request_uses_its_frames_and_leaves_the_stored_history(tb, rt):
    (im0, st0), (im1, st1), (im2, st2) = frames(tb, 3, seed=11)
    noise = np.random.default_rng(6).standard_normal((16, 10)).astype(np.float32)
    f0, f1, f2 = (tb.features(i, flat(tb, s)) for i, s in ((im0, st0), (im1, st1), (im2, st2)))
    rt.act("s", im0, st0, frame_id=0)  # a stored history [f0, f0]
    r = rt.act("s", im2, st2, noise=noise, history=[(im1, st1)], frame_id=2)
    np.testing.assert_allclose(r.action, tb.action(np.stack([f1, f2]), noise), atol=1e-4)
    assert r.encoded and not r.history_started
    assert rt.stats.encoder_frames == 3  # both of its frames, in one call
    for cam in ("agentview", "robot0_eye_in_hand"):  # the attention is its own frame's
        np.testing.assert_allclose(r.attention[cam], tb.attention(cam, im2[cam]), atol=1e-6)
    # the session's stored history neither moved nor was read
    assert rt.session_frames("s") == 1
    r = rt.act("s", im1, st1, noise=noise, frame_id=1)
    np.testing.assert_allclose(r.action, tb.action(np.stack([f0, f1]), noise), atol=1e-4)
    # a stateless request creates no session
    rt.act("fresh", im1, st1, history=[])
    assert "fresh" not in rt.sessions()


def test_history_is_padded_with_its_oldest_frame(tb, rt):
    (im0, st0), (im1, st1) = frames(tb, 2, seed=12)
    noise = np.zeros((16, 10), np.float32)
    f1 = tb.features(im1, flat(tb, st1))
    r = rt.act("p", im1, st1, noise=noise, history=[])  # an episode's first tick
    np.testing.assert_allclose(r.action, tb.action(np.stack([f1, f1]), noise), atol=1e-4)


def test_a_replica_that_never_saw_the_robot_gives_the_same_chunk(tb, rt):
    """The scale-out property: the chunk depends on the request alone, not on which
    runtime answers it or what that runtime saw before."""
    fr = frames(tb, 4, seed=13)
    noise = np.random.default_rng(7).standard_normal((16, 10)).astype(np.float32)
    for i in range(3):  # this replica has served the robot for a while (stateless too)
        rt.act("robot", *fr[i + 1], history=[fr[i]], noise=noise)
    seen = rt.act("robot", *fr[3], history=[fr[2]], noise=noise)
    other = PolicyRuntime(tb.path, intra_op_threads=1, warmup_runs=1, seed=123, max_batch=4)
    try:
        fresh = other.act("robot", *fr[3], history=[fr[2]], noise=noise)
    finally:
        other.close()
    assert rt.stats.cached_frames == 4 and other.stats.cached_frames == 0  # the seen replica had both frames
    # equal to float rounding: the frame was encoded in another batch there
    np.testing.assert_allclose(fresh.action, seen.action, atol=1e-5)


def test_history_requests_batch_with_stored_ones(tb):
    fr = frames(tb, 4, seed=14)
    noise = [np.random.default_rng(20 + i).standard_normal((16, 10)).astype(np.float32) for i in range(3)]
    alone = PolicyRuntime(tb.path, seed=0, max_batch=1)
    batched = PolicyRuntime(tb.path, seed=0, max_batch=4)
    try:
        def prepared(r):
            return [r.prepare("a", *fr[1], noise=noise[0], history=[fr[0]]),
                    r.prepare("b", *fr[2], noise=noise[1]),
                    r.prepare("c", *fr[3], noise=noise[2], history=[fr[2]])]

        one = [alone.act_batch([o])[0] for o in prepared(alone)]
        many = batched.act_batch(prepared(batched))
        # one encoder call; fr[2], wanted by b and by c, is encoded once
        assert batched.stats.encoder_calls == 1 and batched.stats.encoder_frames == 4
        for x, y in zip(one, many):
            np.testing.assert_allclose(x.action, y.action, atol=1e-5)
        assert batched.sessions() == ["b"]
    finally:
        alone.close()
        batched.close()


def test_bad_history_names_the_frame_and_field(tb, rt):
    (im0, st0), (im1, st1) = frames(tb, 2, seed=15)
    with pytest.raises(InvalidField) as e:
        rt.prepare("s", im1, st1, history=[(im0, st0), (im0, st0)])  # To = 2: one earlier frame at most
    assert e.value.field == "history" and "at most 1" in str(e.value)
    with pytest.raises(InvalidField) as e:
        rt.prepare("s", im1, st1, history=[({**im0, "agentview": im0["agentview"][:80]}, st0)])
    assert e.value.field == "history.0.images.agentview"
    with pytest.raises(InvalidField) as e:
        rt.prepare("s", im1, st1, history=[(im0, {**st0, "eef_pos": [np.nan, 0, 0]})])
    assert e.value.field == "history.0.state.eef_pos"
    with pytest.raises(InvalidField) as e:
        rt.prepare("s", im1, st1, history=[im0])
    assert e.value.field == "history.0"
    with pytest.raises(InvalidField) as e:
        rt.prepare("s", im1, st1, history="frames")
    assert e.value.field == "history"


def test_a_frame_sent_again_comes_from_the_frame_cache(tb):
    fr = frames(tb, 4, seed=16)
    noise = np.zeros((16, 10), np.float32)
    cached = PolicyRuntime(tb.path, seed=0, feature_cache=8)
    plain = PolicyRuntime(tb.path, seed=0, feature_cache=0)
    try:
        for r in (cached, plain):  # a robot whose requests carry the previous request's frame
            out = [r.act("arm", *fr[k], history=[fr[k - 1]] if k else [], noise=noise).action for k in range(4)]
            r.results = out
        assert cached.stats.encoder_frames == 4 and cached.stats.cached_frames == 3
        assert plain.stats.encoder_frames == 7 and plain.stats.cached_frames == 0
        for a, b in zip(cached.results, plain.results):  # a hit gives what encoding gives
            np.testing.assert_allclose(a, b, atol=1e-5)
        f2, f3 = (tb.features(im, flat(tb, st)) for im, st in fr[2:4])
        np.testing.assert_allclose(cached.results[3], tb.action(np.stack([f2, f3]), noise), atol=1e-4)
        # the same images with another state are another frame
        im, st = fr[3]
        other = {**st, "gripper": np.asarray(st["gripper"], np.float32) + 0.01}
        cached.act("arm", im, other, history=[fr[2]])
        assert cached.stats.encoder_frames == 5
    finally:
        cached.close()
        plain.close()


def test_the_frame_cache_is_bounded(tb):
    r = PolicyRuntime(tb.path, seed=0, feature_cache=3)
    try:
        for im, st in frames(tb, 6, seed=17):
            r.act("s", im, st, history=[])
        assert len(r._features) == 3
    finally:
        r.close()
