"""focuspool-xarm with the simulated twin (robosuite's XArm7, real MuJoCo) against a
real policy server (uvicorn + a Zenoh peer on loopback): the closed loop, the
safety layer through the whole loop, the watchdog when the server is killed, a
clean stop on Ctrl-C, the dry run, recording, and the cameras' crop geometry."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from helpers.xarm_api import FakeController
from helpers.xarm_api import factory as xarm_api_factory

from clients import rotation
from clients.executor import ExecutorConfig
from clients.remote import ZenohQueryPolicy
from clients.xarm import cli
from clients.xarm.cameras import OpenCVCamera, crop_box, fit_frame, fit_intrinsics
from clients.xarm.robot import XArmRobot
from clients.xarm.run import run_policy
from clients.xarm.safety import SafetyLayer, SafetyLimits
from clients.xarm.sim import SimXArmBackend
from clients.xarm.streamer import ServoStreamer
from service.testing import RunningServer, free_port, serve_subprocess, served_ok
from training.synthetic_bundle import write_test_bundle

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

TOKEN = "xarm-token"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    # an untrained test bundle: its actions are arbitrary, far from the arm, so every
    # tick exercises the safety layer
    return write_test_bundle(tmp_path_factory.mktemp("xarm") / "bundle", robot="XArm7", frame="base",
                             rate_hz=10.0).path


@pytest.fixture(scope="module")
def server(bundle):
    # max_age_s widened: the server shares this process (and its interpreter lock) with
    # MuJoCo stepping and rendering, so on a loaded machine a request can wait past the
    # default second; these tests are about the arm's side, not freshness
    with RunningServer(bundle, token=TOKEN, max_age_s=10) as srv:
        yield srv


@pytest.fixture(scope="module")
def backend():
    b = SimXArmBackend(image_size=84, seed=3)
    b.connect()
    yield b
    b.close()


class ServoLog:
    """Wraps the sim backend's servo() to keep every commanded pose with its time."""

    def __init__(self, backend):
        self.backend, self.poses, self.times = backend, [], []
        self._orig = backend.servo

    def __enter__(self):
        def servo(pos, rot):
            self.poses.append(np.array(pos))
            self.times.append(time.monotonic())
            self._orig(pos, rot)

        self.backend.servo = servo
        return self

    def __exit__(self, *exc):
        self.backend.servo = self._orig


def _policy(endpoint, timeout=2.0):
    return ZenohQueryPolicy([endpoint], session_id=f"xarm-{os.getpid()}", namespace="test", token=TOKEN,
                            timeout=timeout, attention=False)


def test_closed_loop_against_a_real_server_keeps_every_command_inside_the_limits(server, backend):
    limits = SafetyLimits(max_step_m=0.02, max_speed=0.15, max_accel=1.0)
    backend.reset(3)
    backend.enable()
    start = backend.state().pos
    policy = _policy(server.zenoh_endpoint)
    streamer = ServoStreamer(backend, limits, 10.0)
    robot = XArmRobot(backend, backend.cameras(), SafetyLayer(limits), streamer)
    try:
        with ServoLog(backend) as log:
            result = run_policy(policy, robot, ExecutorConfig(rate_hz=10, low_water=3, clock="wall"), duration_s=4.0)
    finally:
        policy.close()
    assert result.completed and result.reason == "ran for 4 s"
    ex = result.executor
    assert result.ticks >= 25 and ex.chunks >= 4 and ex.failures == 0  # 40 ticks when nothing runs late
    # the arbitrary actions were bounded on their way: clipped, never passed through
    assert sum(result.safety["clipped"].values()) >= result.ticks // 2
    poses = np.array(log.poses)
    assert len(poses) >= 40  # the servo thread stepped the simulation at its 20 Hz
    lo, hi = np.array(limits.workspace_min), np.array(limits.workspace_max)
    assert np.all(poses >= lo - 1e-9) and np.all(poses <= hi + 1e-9)
    dt = 1.0 / backend.servo_rate_hz
    assert np.linalg.norm(np.diff(poses, axis=0), axis=1).max() <= limits.max_speed * dt + 1e-9
    # and the simulated arm moved the way it was told (toward the last command, by centimetres)
    moved, asked = backend.state().pos - start, poses[-1] - start
    assert np.linalg.norm(moved) > 0.02 and np.dot(moved, asked) > 0.5 * np.linalg.norm(moved) * np.linalg.norm(asked)
    assert backend.is_stopped  # the end of the run stops the arm too


@pytest.mark.timeout(240)
@pytest.mark.parametrize("how", ["killed", "stalled"])
def test_server_killed_or_stalled_mid_run_the_arm_stops_within_the_deadline(bundle, backend, how):
    """kill -9: the requests fail at once and the executor gives up (the server is
    gone); SIGSTOP: they hang (3 s timeout) and the chunk watchdog stops the arm.
    Either way the arm stops within chunk_deadline_s of the last fresh chunk."""
    http_port, zenoh_port = free_port(), free_port()
    proc = serve_subprocess(http_port, zenoh_port, bundle, TOKEN)
    limits = SafetyLimits(chunk_deadline_s=0.8)
    backend.reset(4)
    backend.enable()
    policy = _policy(f"tcp/127.0.0.1:{zenoh_port}", timeout=3.0)

    def hit_after_chunks():
        while served_ok(http_port) < 4:
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL if how == "killed" else signal.SIGSTOP)

    hitter = threading.Thread(target=hit_after_chunks, daemon=True)
    robot = XArmRobot(backend, backend.cameras(), SafetyLayer(limits), ServoStreamer(backend, limits, 10.0))
    try:
        hitter.start()
        with ServoLog(backend) as log:
            result = run_policy(policy, robot, ExecutorConfig(rate_hz=10, low_water=3, clock="wall"),
                                duration_s=60.0)
            steps_at_stop = backend.steps
            time.sleep(0.3)
    finally:
        policy.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not result.completed and result.executor.chunks >= 4
    if how == "stalled":
        assert result.reason.startswith("watchdog: no fresh chunk from the policy")
        # the deadline plus one 50 ms servo tick, + margin for late wake-ups (no watchdog: the 3 s timeout)
        assert 0.8 <= result.stop_after_last_chunk_s <= 0.8 + 0.4
    else:
        assert result.reason.startswith(("watchdog: no fresh chunk", "policy unavailable"))
        assert result.stop_after_last_chunk_s <= 0.8 + 0.4
    assert backend.is_stopped and backend.steps == steps_at_stop
    assert log.times[-1] <= robot.streamer.stopped_at + 1e-3  # no command after the stop


def _cli_run(server, *extra, timeout=120):
    cmd = [sys.executable, "-m", "clients.xarm.cli", "run", "--backend", "sim", "--server", server.zenoh_endpoint,
           "--namespace", "test", "--token", TOKEN, *extra]
    env = {**os.environ, "PYTHONPATH": str(REPO / "tests") + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_ctrl_c_stops_the_arm_cleanly(server, tmp_path):
    before = served_ok(server.http_port)
    proc = _cli_run(server, "--duration", "60", "--out", str(tmp_path / "run.json"))
    try:
        deadline = time.time() + 90
        while served_ok(server.http_port) < before + 3:
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.time() < deadline
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 4, err[-2000:]
    assert "stopping the arm: interrupted (SIGINT)" in err
    s = json.loads((tmp_path / "run.json").read_text())["episodes"][0]
    assert s["reason"] == "interrupted (SIGINT)" and s["executor"]["chunks"] >= 2  # the 3rd may be on its way


def test_dry_run_in_simulation_never_steps_or_stops_the_arm(server, backend):
    backend.reset(5)
    backend.enable()
    steps = backend.steps
    policy = _policy(server.zenoh_endpoint)
    lines = []
    streamer = ServoStreamer(backend, SafetyLimits(), 10.0, dry_run=True, log=lines.append)
    robot = XArmRobot(backend, backend.cameras(), SafetyLayer(SafetyLimits()), streamer)
    try:
        result = run_policy(policy, robot, ExecutorConfig(rate_hz=10, low_water=3, clock="wall"), duration_s=1.5)
    finally:
        policy.close()
    assert result.completed and result.executor.chunks >= 2
    assert backend.steps == steps and not backend.is_stopped  # nothing reached the simulated arm
    assert sum(1 for c in streamer.stats.commands if c[0] == "servo") >= 20
    assert any(line.startswith("dry run: servo #1 pos") for line in lines)


MOTION_CALLS = {"motion_enable", "set_mode", "set_state", "set_servo_cartesian", "set_gripper_position",
                "set_gripper_enable", "set_gripper_mode", "set_gripper_speed", "clean_error", "clean_warn",
                "emergency_stop", "set_position", "set_reduced_mode", "set_reduced_tcp_boundary",
                "set_reduced_max_tcp_speed", "set_fence_mode", "set_collision_sensitivity"}


def _video_cameras(tmp_path):
    import imageio.v2 as imageio

    cams = {}
    for role, colour in (("agentview", (200, 30, 30)), ("robot0_eye_in_hand", (30, 200, 30))):
        path = tmp_path / f"{role}.mp4"
        imageio.mimwrite(path, [np.full((120, 160, 3), colour, np.uint8)] * 80, fps=10, macro_block_size=1)
        cams[role] = {"type": "opencv", "source": str(path)}
    (tmp_path / "cameras.json").write_text(json.dumps(cams))
    return str(tmp_path / "cameras.json")


def test_dry_run_on_the_real_backend_sends_no_motion_command(server, tmp_path, monkeypatch, capsys):
    """focuspool-xarm run --backend real --dry-run, end to end: the SDK object is the
    stand-in (no arm here), the cameras are OpenCV reading video files."""
    from clients.xarm import sdk

    c = FakeController(error_code=24)
    monkeypatch.setattr(sdk, "default_api_factory", xarm_api_factory(c))
    rc = cli.main(["run", "--backend", "real", "--ip", "192.168.1.185", "--cameras", _video_cameras(tmp_path),
                   "--server", server.zenoh_endpoint, "--namespace", "test", "--token", TOKEN, "--duration", "1.5",
                   "--dry-run", "--out", str(tmp_path / "run.json")])
    err = capsys.readouterr().err
    assert rc == 0, err[-2000:]
    assert not MOTION_CALLS & set(c.names()), c.names()
    assert "get_version" in c.names() and "dry run: servo #1 pos" in err
    assert "the arm reports controller error C24: Speed Exceeds Limit" in err  # reported, not cleared
    assert "controller: firmware v2.3.0, serial number XI1304C2201A01, 7 axes, TCP offset [0.0, 0.0, 172.0]" in err
    s = json.loads((tmp_path / "run.json").read_text())
    assert s["dry_run"] is True and "C24" in s["arm_reported"][0] and s["episodes"][0]["executor"]["chunks"] >= 2
    assert s["controller"]["tcp_offset_mm"] == [0.0, 0.0, 172.0] and s["controller"]["payload_kg"] == 0.82


def test_a_tcp_left_at_the_flange_is_refused_before_anything_moves(server, tmp_path, monkeypatch, capsys):
    """The xArm Gripper fitted, Studio's TCP still at the flange: every pose would be
    the flange's, 172 mm above the fingertips. Refused at connect, naming the setting."""
    from clients.xarm import sdk

    c = FakeController(tcp_offset=(0, 0, 0, 0, 0, 0))
    monkeypatch.setattr(sdk, "default_api_factory", xarm_api_factory(c))
    rc = cli.main(["run", "--backend", "real", "--ip", "192.168.1.185", "--cameras", _video_cameras(tmp_path),
                   "--server", server.zenoh_endpoint, "--namespace", "test", "--token", TOKEN, "--duration", "1.5"])
    err = capsys.readouterr().err
    assert rc == 2 and "the controller's TCP offset is [0.0, 0.0, 0.0] mm" in err and "tcp_offset_mm" in err
    assert not MOTION_CALLS & set(c.names()) and c.names().count("disconnect") == 3  # all three links closed


def test_a_non_finite_action_stops_the_arm_and_is_reported(server, backend):
    class Corrupting:
        """A real remote policy whose chunks are made non-finite on arrival."""

        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def act(self, observation, noise=None):
            chunk = self.inner.act(observation)
            chunk.actions = np.full_like(chunk.actions, np.nan)
            return chunk

    backend.reset(6)
    backend.enable()
    policy = _policy(server.zenoh_endpoint)
    limits = SafetyLimits()
    robot = XArmRobot(backend, backend.cameras(), SafetyLayer(limits), ServoStreamer(backend, limits, 10.0))
    try:
        result = run_policy(Corrupting(policy), robot, ExecutorConfig(rate_hz=10, low_water=3, clock="wall"),
                            duration_s=10.0)
    finally:
        policy.close()
    assert not result.completed and result.reason.startswith("error: SafetyError: non-finite action")
    assert backend.is_stopped and result.ticks <= 1


def test_start_outside_the_box_is_refused_before_anything_moves(server, backend):
    backend.reset(7)
    backend.enable()
    steps = backend.steps
    policy = _policy(server.zenoh_endpoint)
    limits = SafetyLimits(workspace_min=(0.25, -0.3, -0.095), workspace_max=(0.68, 0.3, 0.25))  # the arm: z 0.30
    robot = XArmRobot(backend, backend.cameras(), SafetyLayer(limits), ServoStreamer(backend, limits, 10.0))
    try:
        result = run_policy(policy, robot, ExecutorConfig(rate_hz=10, low_water=3, clock="wall"), duration_s=5.0)
    finally:
        policy.close()
    assert "starts outside the workspace box (z = 0." in result.reason and "not in [-0.095, 0.250]" in result.reason
    assert backend.steps == steps


@pytest.mark.parametrize("action, refusal", [
    ({"robot": "Panda", "frame": "world", "rate_hz": 20.0}, "was trained for the Panda (action.robot)"),
    ({"robot": "XArm7", "frame": "world", "rate_hz": 20.0}, "acts in the 'world' frame (action.frame)"),
    ({}, "does not say which robot it was trained for (action.robot is missing"),
])
def test_a_model_for_another_robot_or_frame_is_refused_before_the_arm_is_opened(tmp_path, capsys, action, refusal):
    emb = {"robot": action.get("robot"), "frame": action.get("frame", "world"), "rate_hz": action.get("rate_hz")}
    other = write_test_bundle(tmp_path / "other", **emb).path
    opened = []
    orig = SimXArmBackend.connect
    SimXArmBackend.connect = lambda self: opened.append(self) or orig(self)
    try:
        with RunningServer(other, token=TOKEN) as srv:
            rc = cli.main(["run", "--backend", "sim", "--server", srv.zenoh_endpoint, "--namespace", "test",
                           "--token", TOKEN, "--duration", "2"])
    finally:
        SimXArmBackend.connect = orig
    assert rc == 2 and refusal in capsys.readouterr().err
    assert not opened  # refused before the (simulated) arm was reached


def test_the_model_sets_the_control_rate_and_another_one_is_refused(server, capsys):
    assert cli.main(["run", "--backend", "sim", "--server", server.zenoh_endpoint, "--namespace", "test",
                     "--token", TOKEN, "--rate", "20", "--duration", "1"]) == 2
    assert "--rate 20 Hz differs from the model's control rate (action.rate_hz 10 Hz" in capsys.readouterr().err


def test_bad_configuration_fails_at_start_naming_the_field(capsys):
    assert cli.main(["run", "--set", "max_speed=-1"]) == 2
    assert "max_speed must be a positive number" in capsys.readouterr().err
    assert cli.main(["record", "--driver", "teach", "--out", "x.hdf5"]) == 2
    assert "--driver teach needs the real arm" in capsys.readouterr().err
    assert cli.main(["record", "--backend", "real", "--driver", "teach", "--dry-run", "--out", "x.hdf5"]) == 2
    assert "--dry-run cannot be combined with --driver teach" in capsys.readouterr().err
    assert cli.main(["run", "--backend", "real", "--server", "tcp/127.0.0.1:1", "--timeout", "0.5"]) == 3
    assert "cannot reach a policy server" in capsys.readouterr().err
    # malformed, not unreachable: refused before anything is opened
    assert cli.main(["run", "--server", "foo:7447"]) == 2
    assert "neither an http(s):// URL nor a Zenoh locator" in capsys.readouterr().err
    assert cli.main(["run", "--server", "tcp/127.0.0.1:1", "--session", "a b"]) == 2
    assert "session id 'a b'" in capsys.readouterr().err
    assert cli.main(["run", "--server", "tcp/127.0.0.1:1", "--rows", "0"]) == 2
    assert "rows" in capsys.readouterr().err


def test_a_recorded_demonstration_loads_in_the_reader_and_trains(tmp_path):
    from helpers.training import smoke_cfg

    from training.data.dataset import DemoDataset  # noqa: F401  (the trainer's dataset reads this file)
    from training.data.reader import read_episodes
    from training.train import Trainer

    wp = tmp_path / "wp.json"
    wp.write_text(json.dumps({"speed": 0.1, "waypoints": [
        {"offset": [0.04, 0.0, -0.06], "gripper": -1, "hold_s": 0.2},
        {"offset": [0.04, 0.03, -0.06], "gripper": 1, "hold_s": 0.2},
        {"offset": [0.0, 0.0, 0.0], "gripper": 1}]}))
    out = tmp_path / "demos.hdf5"
    rc = cli.main(["record", "--backend", "sim", "--waypoints", str(wp), "--episodes", "3", "--seed", "11",
                   "--out", str(out), "--quiet"])
    assert rc == 0 and out.exists() and not Path(str(out) + ".partial").exists()
    # a dry run moves nothing: what it would record is no demonstration, and no file is written
    dry = tmp_path / "dry.hdf5"
    assert cli.main(["record", "--backend", "sim", "--waypoints", str(wp), "--out", str(dry), "--dry-run",
                     "--quiet", "--max-seconds", "1"]) == 0
    assert not dry.exists() and not Path(str(dry) + ".partial").exists()
    eps = read_episodes(str(out), split=None)
    assert len(eps) == 3 and all(len(e.action) >= 20 for e in eps)
    e = eps[0]
    # absolute targets: the first waypoint is 4 cm in x and 6 cm down from the start pose
    np.testing.assert_allclose(e.action[-1, :3], e.eef_pos[0], atol=1e-3)
    assert np.linalg.norm(e.action[:, :3] - e.eef_pos[0], axis=1).max() == pytest.approx(
        np.hypot(np.hypot(0.04, 0.03), 0.06), abs=2e-3
    )
    assert set(np.unique(e.gripper_cmd)) == {-1.0, 1.0}
    assert e.extrinsics["robot0_eye_in_hand"].shape == (len(e.action), 4, 4)
    trainer = Trainer(smoke_cfg(out, tmp_path / "run"))
    assert trainer.dataset.has_attention_targets  # the sim twin's camera geometry turns the prior on
    trainer.fit()
    losses = [json.loads(x)["loss"] for x in (tmp_path / "run/metrics.jsonl").read_text().splitlines()
              if '"loss"' in x]
    assert trainer.step >= 3 and len(losses) == trainer.step and np.all(np.isfinite(losses))


# ---------------------------------------------------------------------------- cameras
def test_crop_and_resize_keep_a_projected_point_on_its_pixel():
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    src = np.zeros((480, 640, 3), np.uint8)
    point = np.array([0.05, -0.03, 0.6])
    u, v = (K @ point)[:2] / point[2]
    src[int(round(v)) - 2:int(round(v)) + 3, int(round(u)) - 2:int(round(u)) + 3] = 255
    assert crop_box((480, 640), (84, 84)) == (0, 80, 480, 480)
    out = fit_frame(src, (84, 84))
    K2 = fit_intrinsics(K, (480, 640), (84, 84))
    u2, v2 = (K2 @ point)[:2] / point[2]
    rows, cols = np.nonzero(out[..., 0])
    w = out[rows, cols, 0].astype(float)
    assert np.average(cols, weights=w) == pytest.approx(u2, abs=0.3)
    assert np.average(rows, weights=w) == pytest.approx(v2, abs=0.3)


def test_opencv_camera_reads_a_video_source_at_the_model_size(tmp_path):
    import imageio.v2 as imageio

    path = tmp_path / "cam.mp4"
    frames = [np.full((120, 160, 3), (40 * i, 255 - 40 * i, 128), np.uint8) for i in range(5)]
    imageio.mimwrite(path, frames, fps=10, macro_block_size=1)
    # the camera 5 cm along the tool's z axis, turned 90 degrees about it
    cam_in_tool = np.eye(4)
    cam_in_tool[:3, :3] = rotation.rpy_to_matrix([0, 0, np.pi / 2])
    cam_in_tool[:3, 3] = [0, 0, 0.05]
    cam = OpenCVCamera(str(path), (84, 84), intrinsics=[[100, 0, 79.5], [0, 100, 59.5], [0, 0, 1]],
                       camera_pose_in_tool=cam_in_tool)
    try:
        f0, f1 = cam.read(), cam.read()
        assert f0.image.shape == (84, 84, 3) and f0.image.dtype == np.uint8 and f1.frame_id == 2
        assert abs(int(f1.image[..., 0].mean()) - 40) < 12  # the second frame's colour, RGB order
        K = cam.intrinsics()
        assert K[0, 0] == pytest.approx(100 * 84 / 120) and K[0, 2] == pytest.approx((59.5 + 0.5) * 0.7 - 0.5)
        from clients.xarm.backend import ArmState

        state = ArmState(np.array([0.1, 0, 0.2]), rotation.rpy_to_matrix([np.pi, 0, 0]), 0.0, np.zeros(7),
                         np.zeros(7))
        E = cam.extrinsics(state)
        # a point 10 cm in front of the camera: through the tool's pose and the camera's pose in it
        tool = np.eye(4)
        tool[:3, :3], tool[:3, 3] = state.rot, state.pos
        world = tool @ cam_in_tool @ np.r_[0, 0, 0.1, 1.0]
        np.testing.assert_allclose(E @ world, [0, 0, 0.1, 1], atol=1e-12)
        # the camera sits 5 cm below the tool (the tool's z points down here)
        np.testing.assert_allclose(np.linalg.inv(E)[:3, 3], state.pos + [0, 0, -0.05], atol=1e-12)
    finally:
        cam.close()


def test_a_controller_error_that_appears_while_running_stops_the_loop(tmp_path):
    import imageio.v2 as imageio

    from clients.xarm.backend import ArmError
    from clients.xarm.sdk import XArmSdkBackend

    path = tmp_path / "cam.mp4"
    imageio.mimwrite(path, [np.zeros((84, 84, 3), np.uint8)] * 10, fps=10, macro_block_size=1)
    c = FakeController(error_code=24)
    limits = SafetyLimits(workspace_min=(0.1, -0.3, 0.05), workspace_max=(0.6, 0.3, 0.5))
    backend = XArmSdkBackend("192.168.1.185", limits=limits, clear_errors=True, api_factory=xarm_api_factory(c))
    backend.connect()
    backend.enable()
    lines = []
    streamer = ServoStreamer(backend, limits, 10.0, log=lines.append)
    robot = XArmRobot(backend, {"agentview": OpenCVCamera(str(path), (84, 84))}, SafetyLayer(limits), streamer)
    robot.start()
    try:
        robot.observe()
        c.warn_code = 11
        robot.observe()
        assert any(line.startswith("controller warning W11") for line in lines)
        c.error_code = 31
        with pytest.raises(ArmError, match=r"error C31 \(Collision Caused Abnormal Current\) while running"):
            robot.observe()
    finally:
        streamer.stop("test over")


# ------------------------------------------------------------------ the twin's demonstrations
def test_expert_demonstrations_recorded_through_the_arm_path_are_in_the_base_frame(tmp_path):
    """focuspool-collect --through xarm: the scripted expert drives the twin through the
    safety layer and the servo stream; the file says its robot, frame and rate, its poses
    are the base frame's and its actions the safety layer's targets."""
    import h5py

    from training.collect import main as collect_main
    from training.data.reader import embodiment, read_episodes

    out = tmp_path / "xarm.hdf5"
    rc = collect_main(["--through", "xarm", "--task", "lift", "--robot", "XArm7", "--episodes", "2",
                       "--seed-start", "40", "--out", str(out)])
    assert rc == 0 and out.exists()
    with h5py.File(out) as f:
        assert embodiment(f) == {"robot": "XArm7", "frame": "base", "rate_hz": 10.0}
    eps = read_episodes(str(out), split=None)
    assert len(eps) == 2
    box = SafetyLimits()
    for e in eps:
        # the twin starts 0.48 m in front of its base and 0.30 m above it; the cube lies on the
        # table 0.112 m below the base plane, where the grasp goes
        np.testing.assert_allclose(e.eef_pos[0], [0.476, 0.005, 0.30], atol=0.03)
        assert e.action[:, 2].min() < -0.07 and set(np.unique(e.gripper_cmd)) == {-1.0, 1.0}
        assert np.all(e.action[:, :3] >= np.array(box.workspace_min) - 1e-9)
        assert np.all(e.action[:, :3] <= np.array(box.workspace_max) + 1e-9)
        steps = np.linalg.norm(np.diff(e.action[:, :3], axis=0), axis=1)
        assert steps.max() <= box.max_step_m + 1e-9  # the safety layer's targets, not the expert's wishes
        # base -> camera extrinsics: the grip site projects into the wrist camera's lower half
        K, E = e.intrinsics["robot0_eye_in_hand"], e.extrinsics["robot0_eye_in_hand"][0]
        p = E @ np.r_[e.eef_pos[0], 1.0]
        u, v = (K @ p[:3])[:2] / p[2]
        assert p[2] > 0 and 0 <= u < 84 and 42 <= v < 84


def test_a_run_with_videos_writes_each_episode_with_the_policys_attention(server, tmp_path):
    """`focuspool-xarm run --videos DIR` on the twin: one GIF per episode, of the camera
    frames the policy saw, with the attention the server returned drawn over them."""
    import imageio.v2 as imageio

    out = tmp_path / "videos"
    summary = tmp_path / "run.json"
    rc = cli.main(["run", "--backend", "sim", "--server", server.zenoh_endpoint, "--namespace", "test",
                   "--token", TOKEN, "--episodes", "2", "--duration", "1.5", "--seed", "7", "--noise-stream", "3",
                   "--videos", str(out), "--quiet", "--out", str(summary)])
    assert rc == 0
    gifs = sorted(out.glob("episode_*.gif"))
    assert [g.name for g in gifs] == ["episode_0.gif", "episode_1.gif"]
    frames = imageio.mimread(gifs[0])
    assert len(frames) >= 5  # one per control tick of the 1.5 s episode (10 Hz)
    first = np.asarray(frames[0])[..., :3].astype(int)
    # both cameras side by side, the attention (red) drawn over the crop
    assert first.shape[1] > first.shape[0] and ((first[..., 0] > first[..., 1] + 60) & (first[..., 0] > first[..., 2]
                                                                                       + 60)).sum() > 50
    record = json.loads(summary.read_text())
    assert record["totals"]["episodes"] == 2 and record["duration_s"] == 1.5
