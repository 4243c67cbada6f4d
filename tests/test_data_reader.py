import json

import h5py
import numpy as np
import pytest

from clients.rotation import quat_to_matrix
from training.data.reader import (
    DemoFileError,
    delta_to_absolute,
    demo_names,
    policy_state,
    read_episodes,
)
from training.data.synthetic import write_synthetic_file


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("reader")
    ours, mimic = str(d / "ours.hdf5"), str(d / "mimic.hdf5")
    info = write_synthetic_file(ours, n_demos=12, length=24, n_valid=2, seed=3)
    write_synthetic_file(mimic, n_demos=12, length=24, n_valid=2, seed=3, robomimic=True, masks=False)
    return ours, mimic, info


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_policy_state_hand_case():
    # 90 degrees about z: R = [[0,-1,0],[1,0,0],[0,0,1]] -> first two rows.
    quat = np.array([[0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]])
    state = policy_state(np.array([[0.1, 0.2, 0.3]]), quat, np.array([[0.03, -0.025]]))
    assert state.dtype == np.float32 and state.shape == (1, 10)
    np.testing.assert_allclose(state[0], [0.1, 0.2, 0.3, 0, -1, 0, 1, 0, 0, 0.055], atol=1e-6)


def test_absolute_file_matches_raw_arrays(files):
    ours, _, info = files
    eps = read_episodes(ours, split="train")
    assert [e.name for e in eps] == info["train"]
    with h5py.File(ours, "r") as f:
        for e in eps:
            g = f[f"data/{e.name}"]
            T = g["obs/robot0_eef_pos"].shape[0]
            assert e.state.shape == (T, 10) and e.state.dtype == np.float32
            R = info["episodes"][e.name]["rot"]
            np.testing.assert_allclose(e.state[:, :3], g["obs/robot0_eef_pos"][()], atol=1e-6)
            np.testing.assert_allclose(e.state[:, 3:9], R[:, :2, :].reshape(T, 6), atol=1e-6)
            np.testing.assert_allclose(e.state[:, 9], np.abs(g["obs/robot0_gripper_qpos"][()]).sum(1), atol=1e-6)
            np.testing.assert_allclose(e.action, g["actions"][()], atol=1e-6)
            np.testing.assert_array_equal(e.gripper_cmd, g["actions"][:, 9])
            assert set(e.intrinsics) == {"agentview", "robot0_eye_in_hand"}
            assert e.extrinsics["agentview"].shape == (T, 4, 4)


def test_split_masks_and_sorting(files, tmp_path):
    ours, mimic, info = files
    with h5py.File(ours, "r") as f:
        assert demo_names(f, "valid") == ["demo_10", "demo_11"]
        # numeric order: demo_2 before demo_10
        assert demo_names(f, None) == [f"demo_{i}" for i in range(12)]
        assert demo_names(f, "train") == [f"demo_{i}" for i in range(10)]
    with h5py.File(mimic, "r") as f:
        with pytest.raises(DemoFileError, match="mask/train"):
            demo_names(f, "train")
        assert len(demo_names(f, "all")) == 12


def test_delta_to_absolute_hand_case():
    R_now = _rx(np.pi / 2)
    quat = np.array([[np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4)]])
    assert np.allclose(quat_to_matrix(quat)[0], R_now)
    delta = np.array([[1.0, -0.5, 2.0, 0.0, 0.0, 1.0, 0.7]])  # dz=2 is clipped to 1
    out = delta_to_absolute(delta, np.array([[0.1, 0.2, 0.3]]), quat)
    np.testing.assert_allclose(out[0, :3], [0.15, 0.175, 0.35])
    R_target = _rz(0.5) @ R_now  # world-frame (left) application of 0.5 rad about z
    np.testing.assert_allclose(out[0, 3:9], R_target[:2].reshape(6), atol=1e-12)
    assert not np.allclose(out[0, 3:9], (R_now @ _rz(0.5))[:2].reshape(6), atol=1e-3)
    assert out[0, 9] == 0.7
    out = delta_to_absolute(np.array([[0, 0, 0, 0, 0, 0, 3.0]]), np.zeros((1, 3)), quat, pos_scale=0.1)
    assert out[0, 9] == 1.0


def test_delta_file_reproduces_absolute_targets(files):
    # The synthetic robomimic file holds dpos = (p[t+1] - p[t]) / 0.05 and the world-frame
    # rotation to R[t+1] / 0.5 rad, so the conversion must land on the next frame's pose,
    # which is what the absolute file (same seed) stores.
    ours, mimic, _ = files
    absolute = read_episodes(ours, split=None)
    delta = read_episodes(mimic, split=None, action_mode="delta")
    for a, d in zip(absolute, delta):
        np.testing.assert_allclose(d.action, a.action, atol=1e-5)
        np.testing.assert_allclose(d.state, a.state, atol=1e-6)
        assert d.intrinsics == {} and not d.has_geometry("agentview")


def test_errors_name_key_and_shape(files, tmp_path):
    ours, mimic, _ = files
    with pytest.raises(DemoFileError, match="7-d delta OSC actions: use action_mode='delta'"):
        read_episodes(mimic, split=None)
    with pytest.raises(DemoFileError, match=r"expected \(24, 7\) for action_mode='delta'"):
        read_episodes(ours, split="train", action_mode="delta")
    with pytest.raises(ValueError, match="action_mode"):
        read_episodes(ours, action_mode="relative")

    broken = str(tmp_path / "broken.hdf5")
    write_synthetic_file(broken, n_demos=2, length=20)
    with h5py.File(broken, "a") as f:
        del f["data/demo_0/obs/robot0_eef_quat"]
    with pytest.raises(DemoFileError, match="missing key '/data/demo_0/obs/robot0_eef_quat'"):
        read_episodes(broken)

    write_synthetic_file(broken, n_demos=2, length=20)
    with h5py.File(broken, "a") as f:
        del f["data/demo_0/obs/robot0_gripper_qpos"]
        f["data/demo_0/obs/robot0_gripper_qpos"] = np.zeros((19, 2))
    with pytest.raises(DemoFileError, match=r"robot0_gripper_qpos' has shape \(19, 2\), expected \(20, \*\)"):
        read_episodes(broken)

    write_synthetic_file(broken, n_demos=2, length=20)
    with h5py.File(broken, "a") as f:
        del f["data/demo_0/camera/robot0_eye_in_hand"]
    with pytest.raises(DemoFileError, match="missing key '/data/demo_0/camera/robot0_eye_in_hand'"):
        read_episodes(broken)
    # asking only for the view that is there works
    assert read_episodes(broken, cameras=("agentview",))[0].has_geometry("agentview")


def test_delta_mode_refuses_declared_absolute_7d_actions(tmp_path):
    path = str(tmp_path / "abs7.hdf5")
    write_synthetic_file(path, n_demos=1, length=20, n_valid=0, robomimic=True, masks=False)
    assert len(read_episodes(path, split=None, action_mode="delta")) == 1
    with h5py.File(path, "a") as f:
        f["data"].attrs["env_args"] = json.dumps(
            {
                "env_name": "Lift",
                "type": 1,
                "env_kwargs": {"controller_configs": {"type": "OSC_POSE", "control_delta": False}},
            }
        )
    with pytest.raises(DemoFileError, match="absolute controller"):
        read_episodes(path, split=None, action_mode="delta")


def _with_controller(path, controller):
    with h5py.File(path, "a") as f:
        args = json.loads(f["data"].attrs["env_args"])
        args["env_kwargs"] = {"controller_configs": controller}
        f["data"].attrs["env_args"] = json.dumps(args)


def test_delta_limits_come_from_the_files_controller_config(tmp_path):
    from training.data.reader import delta_scales

    path = str(tmp_path / "limits.hdf5")
    write_synthetic_file(path, n_demos=1, length=20, n_valid=0, robomimic=True, masks=False)
    (default,) = read_episodes(path, split=None, action_mode="delta")
    with h5py.File(path, "r") as f:
        assert delta_scales(f)[:2] == (0.05, 0.5)  # nothing declared: robosuite's defaults
        raw, pos, quat = f["data/demo_0/actions"][()], f["data/demo_0/obs/robot0_eef_pos"][()], \
            f["data/demo_0/obs/robot0_eef_quat"][()]
    # robosuite <= 1.4 keeps the arm's controller as controller_configs itself
    _with_controller(path, {"type": "OSC_POSE", "input_max": 1, "input_min": -1,
                            "output_max": [0.1, 0.1, 0.1, 1.0, 1.0, 1.0],
                            "output_min": [-0.1, -0.1, -0.1, -1.0, -1.0, -1.0]})
    (wide,) = read_episodes(path, split=None, action_mode="delta")
    np.testing.assert_allclose(wide.action, delta_to_absolute(raw, pos, quat, 0.1, 1.0), atol=1e-6)
    assert np.abs(wide.action[:, :3] - default.action[:, :3]).max() > 1e-3
    # robosuite 1.5 keeps it under body_parts.right; a scale given explicitly wins
    _with_controller(path, {"type": "BASIC", "body_parts": {"right": {"type": "OSC_POSE", "output_max": 0.02}}})
    with h5py.File(path, "r") as f:
        assert delta_scales(f) == (0.02, 0.02, "the controller's output_max in env_args")
    # (this file has no states to read 1.5's base frame from: the frame is given too)
    (given,) = read_episodes(path, split=None, action_mode="delta", pos_scale=0.05, rot_scale=0.5, delta_frame="world")
    np.testing.assert_allclose(given.action, default.action)
    # limits the conversion cannot express are refused, naming them
    for controller, what in (({"output_max": [0.05] * 6, "output_min": [-0.02] * 6}, "asymmetric output limits"),
                             ({"output_max": [0.05, 0.05, 0.1, 0.5, 0.5, 0.5]}, "per-axis output limits"),
                             ({"output_max": [0.05] * 6, "input_max": 2, "input_min": -2}, "input range")):
        _with_controller(path, {"type": "OSC_POSE", **controller})
        with pytest.raises(DemoFileError, match=what):
            read_episodes(path, split=None, action_mode="delta")


def test_a_file_without_masks_trains_on_all_its_demos_and_says_so(files):
    from training.data.reader import training_split

    ours, mimic, _ = files
    with h5py.File(mimic, "r") as f:
        split, note = training_split(f, "train")
        assert split is None and "has no mask/ group: training on all its demos" in note
        # a mask that is named but absent is an error that says what there is
        with pytest.raises(DemoFileError, match="data_split=NAME"):
            demo_names(f, "valid")
    with h5py.File(ours, "r") as f:
        assert training_split(f, "train") == ("train", None) and training_split(f, "all") == (None, None)


def test_given_delta_scales_win_over_limits_the_file_could_not_give(tmp_path):
    path = str(tmp_path / "peraxis.hdf5")
    write_synthetic_file(path, n_demos=1, length=20, n_valid=0, robomimic=True, masks=False)
    _with_controller(path, {"type": "OSC_POSE", "output_max": [0.05, 0.05, 0.1, 0.5, 0.5, 0.5]})
    with pytest.raises(DemoFileError, match="per-axis output limits"):
        read_episodes(path, split=None, action_mode="delta")
    assert len(read_episodes(path, split=None, action_mode="delta", pos_scale=0.05, rot_scale=0.5)) == 1


def test_a_model_compiles_without_asset_files_that_are_not_here(tmp_path):
    import mujoco

    from training.data.replay import compile_model, missing_assets

    here = tmp_path / "here.obj"
    here.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    away = "/elsewhere/mimicgen/assets"
    xml = f"""<mujoco>
      <default><default class="mug"><geom type="mesh" mesh="mug"/></default></default>
      <asset>
        <mesh name="mug" file="{away}/mug.obj"/>
        <mesh file="{away}/plate.stl"/>
        <mesh name="kept" file="{here}"/>
        <texture name="sky" type="skybox" fileright="{away}/r.png" fileleft="{away}/l.png" fileup="{away}/u.png"
                 filedown="{away}/d.png" filefront="{away}/f.png" fileback="{away}/b.png"/>
        <texture name="wood" type="2d" file="{away}/wood.png"/>
        <material name="table" texture="wood"/>
      </asset>
      <worldbody>
        <camera name="agentview" pos="1 0 1" xyaxes="0 1 0 -1 0 1"/>
        <body name="cup" pos="0 0 0.5"><freejoint/>
          <geom class="mug"/><geom type="mesh" mesh="plate"/><geom type="mesh" mesh="kept"/>
          <geom type="box" size="0.1 0.1 0.1" material="table"/>
          <site name="gripper0_right_grip_site" pos="0 0 0.1"/>
        </body>
      </worldbody>
    </mujoco>"""
    model = compile_model(xml)
    assert sorted(missing_assets(xml)) == sorted(
        [f"{away}/{n}" for n in ("mug.obj", "plate.stl", "r.png", "l.png", "u.png", "d.png", "f.png", "b.png",
                                 "wood.png")])
    assert model.nq == 7 and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "gripper0_right_grip_site") >= 0
    assert model.nmesh == 1  # the mesh that is here stays


def test_the_orientation_frame_is_read_from_the_files_provenance(tmp_path):
    """robosuite up to 1.5 reports the hand body's orientation; focuspool's files and later
    robosuite versions the grip site's (the slow robomimic test converts a real 1.5 file)."""
    from training.data.reader import eef_quat_frame

    path = str(tmp_path / "frame.hdf5")
    write_synthetic_file(path, n_demos=1, length=20, n_valid=0, robomimic=True, masks=False)
    cases = [({"env_name": "Lift", "focuspool": {}}, "site", "written by focuspool"),
             ({"env_name": "Lift", "env_version": "1.4.1"}, "body", "robosuite 1.4.1"),
             ({"env_name": "Lift", "env_version": "1.5.2"}, "body", "robosuite 1.5.2"),
             ({"env_name": "Lift"}, "body", "without env_version"),
             ({"env_name": "Lift", "env_version": "1.6.0"}, "site", "robosuite 1.6.0"),
             (None, "site", "no env_args")]
    for args, frame, why in cases:
        with h5py.File(path, "a") as f:
            if args is None:
                del f["data"].attrs["env_args"]
            else:
                f["data"].attrs["env_args"] = json.dumps(args)
        with h5py.File(path, "r") as f:
            got = eef_quat_frame(f)
        assert got[0] == frame and why in got[1], (args, got)
    # a body-frame file with neither the site's quaternion nor states to replay is refused
    with h5py.File(path, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_name": "Lift", "env_version": "1.5.2"})
    with pytest.raises(DemoFileError, match="neither robot0_eef_quat_site nor MuJoCo states"):
        read_episodes(path, split=None, action_mode="delta")
    # with the site's quaternion it reads that one, and says so
    with h5py.File(path, "a") as f:
        quat = f["data/demo_0/obs/robot0_eef_quat"][()]
        f["data/demo_0/obs/robot0_eef_quat_site"] = quat
        f["data/demo_0/obs/robot0_eef_quat"][...] = np.roll(quat, 1, axis=1)  # anything else
    (ep,) = read_episodes(path, split=None, action_mode="delta", delta_frame="world")  # no states for 1.5's base
    assert ep.orientation_source == "robot0_eef_quat_site (robosuite 1.5.2: robot0_eef_quat is the hand body's " \
                                    "orientation, not the grip site's)"
    np.testing.assert_allclose(ep.state[:, 3:9], policy_state(ep.eef_pos, quat, np.zeros((20, 2)))[:, 3:9],
                               atol=1e-6)


def test_the_delta_frame_is_read_from_the_controller_config_and_version(tmp_path):
    """robosuite <= 1.4 takes OSC deltas in the world frame, 1.5 in the arm's base frame
    unless its controller says otherwise (the slow robomimic test converts a turned base)."""
    from training.data.reader import delta_ref_frame

    path = str(tmp_path / "ref.hdf5")
    write_synthetic_file(path, n_demos=1, length=20, n_valid=0, robomimic=True, masks=False)
    right = {"type": "OSC_POSE", "input_type": "delta"}
    cases = [({"env_version": "1.4.1", "env_kwargs": {"controller_configs": {"type": "OSC_POSE"}}}, "world",
              "robosuite 1.4.1"),
             ({"env_name": "Lift"}, "world", "no env_version"),
             ({"env_version": "1.5.2"}, "base", "robosuite 1.5.2"),
             ({"env_kwargs": {"controller_configs": {"body_parts": {"right": right}}}}, "base", "1.5's controller"),
             ({"env_version": "1.5.2", "env_kwargs": {"controller_configs": {
                 "body_parts": {"right": {**right, "input_ref_frame": "world"}}}}}, "world", "input_ref_frame"),
             ({"env_kwargs": {"controller_configs": {"input_ref_frame": "base"}}}, "base", "input_ref_frame"),
             # 1.4's OSC has no such setting (it swallows unknown keys): the world, whatever the dict says
             ({"env_version": "1.4.1", "env_kwargs": {"controller_configs": {"input_ref_frame": "base"}}}, "world",
              "robosuite 1.4.1")]
    for args, frame, why in cases:
        with h5py.File(path, "a") as f:
            f["data"].attrs["env_args"] = json.dumps(args)
        with h5py.File(path, "r") as f:
            got = delta_ref_frame(f)
        assert got[0] == frame and why in got[1], (args, got)
    with h5py.File(path, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_kwargs": {"controller_configs": {"input_ref_frame": "tool"}}})
    with pytest.raises(DemoFileError, match="input_ref_frame 'tool' is neither"):
        read_episodes(path, split=None, action_mode="delta")
    # a 1.5 file without states has no base frame to read: refused, naming the way out
    with h5py.File(path, "a") as f:
        f["data"].attrs["env_args"] = json.dumps({"env_version": "1.5.2", "focuspool": {}})
    with pytest.raises(DemoFileError, match=r"in the arm's base frame \(robosuite 1.5.2, whose OSC default is the base "
                                            r"frame\), whose orientation comes from replaying the MuJoCo states, and "
                                            r"no MuJoCo states .* set delta_frame=world"):
        read_episodes(path, split=None, action_mode="delta")
    (ep,) = read_episodes(path, split=None, action_mode="delta", delta_frame="world")
    assert ep.action_source == ("delta OSC in the world frame (delta_frame set by the user); limits 0.05 m, 0.5 rad "
                                "(robosuite's defaults (env_args gives no output_max))")
    with pytest.raises(ValueError, match="delta frame must be one of"):
        read_episodes(path, split=None, action_mode="delta", delta_frame="tool")


def test_base_frame_deltas_are_rotated_out_of_that_frame():
    """The conversion by hand: position and rotation deltas commanded in a frame F turned
    90 degrees about z are F's axes in the world (the slow robomimic test checks it against
    robosuite's own controller on a turned robot)."""
    from clients.rotation import axis_angle_to_matrix, rot6d_to_matrix, rotation_angle
    from training.data.reader import delta_to_absolute

    F = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])[None]  # base x is world y
    delta = np.array([[1.0, 0.0, 0.0, 0.5, 0.0, 0.0, 1.0]])  # +x and a turn about x, in the base frame
    eef_pos, eef_quat = np.array([[0.1, 0.2, 0.3]]), np.array([[0.0, 0.0, 0.0, 1.0]])
    out = delta_to_absolute(delta, eef_pos, eef_quat, 0.05, 0.5, F)
    np.testing.assert_allclose(out[0, :3], [0.1, 0.25, 0.3], atol=1e-12)  # along the world's y
    turn = rot6d_to_matrix(out[:, 3:9])
    assert rotation_angle(turn, axis_angle_to_matrix(np.array([[0.0, 0.25, 0.0]]))).max() < 1e-6  # about world y
    assert out[0, 9] == 1.0
    # the identity frame is the world's: the same as no frame
    np.testing.assert_allclose(delta_to_absolute(delta, eef_pos, eef_quat, 0.05, 0.5, np.eye(3)[None]),
                               delta_to_absolute(delta, eef_pos, eef_quat, 0.05, 0.5), atol=1e-12)


@pytest.mark.parametrize("key, index, value", [
    ("actions", (7, 4), np.nan),
    ("obs/robot0_eef_pos", (3, 2), np.inf),
    ("obs/robot0_joint_vel", (0, 1), -np.inf),
    ("camera/agentview/extrinsics", (5, 0, 3), np.nan),
])
def test_a_non_finite_value_anywhere_in_a_demo_is_refused_naming_where(tmp_path, key, index, value):
    """A NaN in one action row used to train as a NaN loss from step 1 (and still exit 0)."""
    path = str(tmp_path / "nan.hdf5")
    write_synthetic_file(path, n_demos=3, length=20)
    with h5py.File(path, "a") as f:
        arr = f[f"data/demo_1/{key}"][()]
        arr[index] = value
        del f[f"data/demo_1/{key}"]
        f[f"data/demo_1/{key}"] = arr
    want = rf"'/data/demo_1/{key}' has a non-finite value \({value}\) at index \({', '.join(map(str, index))}\)"
    with pytest.raises(DemoFileError, match=want):
        read_episodes(path, split=None)
