"""focuspool-sim against a real server (uvicorn on 127.0.0.1, a Zenoh peer on
loopback, real robosuite): all three transports, attention videos, the server
killed mid-episode, and the in-process bundle behind the same interface."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from clients.executor import ChunkExecutor
from clients.policy import Observation, Policy, noise_stream
from clients.remote import HttpPolicy, ZenohQueryPolicy, connect_policy
from clients.sim import cli
from clients.sim.env import make_env
from clients.sim.episodes import run_episode, sim_executor_config
from service.config import DEFAULT_BUNDLE_DIR
from service.local_policy import LocalBundlePolicy
from service.testing import RunningServer, free_port, serve_subprocess, served_ok
from training.synthetic_bundle import write_test_bundle

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

TOKEN = "sim-token"


@pytest.fixture(scope="module")
def server():
    # max_age_s widened: the server shares this process with the simulator, and stream mode
    # resends an observation (same timestamp) until its chunk comes; a slow chunk on a loaded
    # machine would otherwise turn into a stale refusal that says nothing about the client
    with RunningServer(DEFAULT_BUNDLE_DIR, token=TOKEN, max_age_s=10) as srv:
        yield srv


def _sim(args, tmp_path):
    out = tmp_path / "sim"
    rc = cli.main(args + ["--out", str(out), "--namespace", "test", "--token", TOKEN, "--no-progress"])
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    return rc, summary, out


@pytest.mark.parametrize("transport", ["zenoh_query", "zenoh_stream", "http"])
def test_focuspool_sim_completes_episodes(server, transport, tmp_path, capsys):
    address = server.url if transport == "http" else server.zenoh_endpoint
    args = ["--server", address, "--episodes", "2", "--max-steps", "12", "--seed-start", "7"]
    if transport == "zenoh_stream":
        args.append("--stream")
    if transport == "zenoh_query":
        args += ["--videos", "1"]
    rc, s, out = _sim(args, tmp_path)
    assert rc == 0
    assert s["transport"] == transport and s["episodes"] == 2 and s["failed_episodes"] == 0
    assert [r["seed"] for r in s["per_seed"]] == [7, 8] and [r["steps"] for r in s["per_seed"]] == [12, 12]
    # 8 executable rows a chunk: 12 steps take 2 chunks an episode, never waiting on an empty queue
    assert [r["chunks"] for r in s["per_seed"]] == [2, 2]
    ex = s["executor"]
    assert ex["chunks"] == 4 and ex["underruns"] == 0 and ex["dropped_steps"] == 0 and ex["failures"] == 0
    assert 0 < ex["round_trip_ms"]["p50"] <= ex["round_trip_ms"]["p99"]
    shipped = json.loads((DEFAULT_BUNDLE_DIR / "manifest.json").read_text())
    assert s["model"]["trained"] is shipped["trained"] and s["model"]["name"] == shipped["name"]
    assert s["ci95"][0] == 0.0  # 12 steps are too few to lift the cube, trained or not
    printed = capsys.readouterr().out
    assert "success 0/2" in printed and "round trip p50" in printed
    if transport == "zenoh_query":
        import imageio.v2 as imageio

        frames = imageio.mimread(s["per_seed"][0]["video"])
        assert len(frames) == 12 and frames[0].shape[:2] == (252, 504)
        assert s["per_seed"][1]["video"] is None


def test_wall_clock_mode_runs_the_robot_while_chunks_are_computed(server, tmp_path):
    rc, s, _ = _sim(["--server", server.zenoh_endpoint, "--episodes", "1", "--max-steps", "30", "--clock", "wall",
                     "--rate", "10", "--low-water", "3"], tmp_path)
    assert rc == 0 and s["clock"] == "wall" and s["rate_hz"] == 10.0
    ex = s["executor"]
    # each later chunk is requested with 3 actions left and joins the queue a tick or more
    # after its observation: its first row(s) are dropped as stale
    assert ex["chunks"] >= 4 and ex["dropped_steps"] >= ex["chunks"] - 1
    assert ex["delay_ticks_mean"] > 0


def test_bad_addresses_and_unreachable_servers_are_reported(tmp_path, capsys):
    assert cli.main(["--server", "localhost:7447", "--out", str(tmp_path)]) == 2
    assert "neither an http(s):// URL nor a Zenoh locator" in capsys.readouterr().err
    assert cli.main(["--server", "http://127.0.0.1:8000", "--stream", "--out", str(tmp_path)]) == 2
    # the stepped clock runs at robosuite's rate: another --rate would only mislabel times
    assert cli.main(["--server", "tcp/127.0.0.1:7447", "--rate", "10", "--out", str(tmp_path)]) == 2
    assert "--rate 10: the stepped clock ticks once per robosuite step" in capsys.readouterr().err
    port = free_port()
    assert cli.main(["--server", f"http://127.0.0.1:{port}", "--out", str(tmp_path), "--timeout", "1"]) == 3
    assert "cannot reach a policy server" in capsys.readouterr().err


@pytest.mark.parametrize("transport", ["zenoh_query", "zenoh_stream", "http"])
def test_server_killed_mid_episode_is_reported_and_the_client_stops(transport, tmp_path, capsys):
    # a test bundle, whose arbitrary actions never lift the cube: the first episode runs
    # its full 200 steps (25 chunks), so the kill after the 3rd chunk is mid-episode
    bundle = write_test_bundle(tmp_path / "bundle").path
    http_port, zenoh_port = free_port(), free_port()
    proc = serve_subprocess(http_port, zenoh_port, bundle, TOKEN)
    address = f"http://127.0.0.1:{http_port}" if transport == "http" else f"tcp/127.0.0.1:{zenoh_port}"
    killed = threading.Event()

    def kill_after_first_chunks():
        # kill -9 once the client has been served 3 chunks
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                if served_ok(http_port) >= 4:  # the probe's model query is not an act request
                    break
            except Exception:
                pass
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
        killed.set()

    killer = threading.Thread(target=kill_after_first_chunks, daemon=True)
    try:
        killer.start()
        args = ["--server", address, "--episodes", "3", "--timeout", "2"]
        rc, s, _ = _sim(args + (["--stream"] if transport == "zenoh_stream" else []), tmp_path)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert killed.is_set()
    assert rc == 3
    assert "became unavailable" in capsys.readouterr().err
    assert s["aborted"] and "PolicyUnavailable" in s["aborted"]
    broken = [r for r in s["per_seed"] if r["error"]]
    assert len(broken) == 1 and broken[0]["chunks"] >= 3 and broken[0]["steps"] > 0
    assert s["executor"]["failures"] >= 3


def test_local_bundle_and_served_bundle_agree_given_the_same_noise(server):
    """Three implementations of one interface; same frame, same noise, same chunk."""
    local = LocalBundlePolicy(DEFAULT_BUNDLE_DIR)
    http = HttpPolicy(server.url, session_id="parity-http", token=TOKEN)
    zq = connect_policy(server.zenoh_endpoint, session_id="parity-zenoh", namespace="test", token=TOKEN)
    assert isinstance(zq, ZenohQueryPolicy)
    try:
        for p in (local, http, zq):
            assert isinstance(p, Policy)
        assert local.spec.crop_hw == http.spec.crop_hw == zq.spec.crop_hw
        with make_env("lift", "Panda") as env:
            from clients.sim.episodes import SimRobot

            robot = SimRobot(env)
            robot.start(11)
            noise = np.random.default_rng(0).standard_normal((16, 10)).astype(np.float32)
            chunks = []
            for p in (local, http, zq):
                p.reset()
                obs = robot.observe()
                chunks.append(p.act(Observation(obs.images, obs.state, time.time(), frame_id=0), noise=noise))
            for c in chunks[1:]:
                np.testing.assert_allclose(c.actions, chunks[0].actions, atol=1e-5)
                assert (c.start, c.n_steps) == (chunks[0].start, chunks[0].n_steps) == (1, 8)
                for cam in chunks[0].attention:
                    np.testing.assert_allclose(c.attention[cam], chunks[0].attention[cam], atol=1e-6)
            # the local runtime in a whole episode through the executor
            result = run_episode(local, env, 12, config=sim_executor_config(), max_steps=10)
            assert result.steps == 10 and result.error is None and result.executor.chunks == 2
            # like for like: a noise stream makes the local and the served bundle drive the same trajectory
            trajectories = []
            for p in (local, zq):
                ex = ChunkExecutor(p, sim_executor_config(), noise_fn=noise_stream(3, 12, p.spec))
                ex.reset()
                robot.start(12)
                trajectories.append(np.array([ex.step(robot) for _ in range(20)]))
                ex.close()
            np.testing.assert_allclose(trajectories[0], trajectories[1], atol=1e-4)
            other = ChunkExecutor(local, sim_executor_config(), noise_fn=noise_stream(4, 12, local.spec))
            other.reset()
            robot.start(12)
            assert not np.allclose(other.step(robot), trajectories[0][0], atol=1e-4)
    finally:
        for p in (local, http, zq):
            p.close()


def test_a_run_prints_no_third_party_noise_at_default_verbosity(server, tmp_path):
    """robosuite's import-time and per-env lines (macro file, optional robot models, IK,
    controller file) mean nothing to a user: focuspool-sim drops them, in its workers too."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "FOCUSPOOL_DEBUG"}
    cmd = [sys.executable, "-m", "clients.sim.cli", "--server", server.zenoh_endpoint, "--namespace", "test",
           "--token", TOKEN, "--episodes", "2", "--workers", "2", "--max-steps", "6", "--no-progress",
           "--out", str(tmp_path / "sim")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode in (0, 3), proc.stderr[-2000:]  # 3: the episodes failed, as 6 steps must
    assert "[robosuite" not in proc.stderr and "Warning" not in proc.stderr, proc.stderr[-2000:]
    noisy = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**env, "FOCUSPOOL_DEBUG": "1"})
    assert "No private macro file found" in noisy.stderr  # the filter, not a robosuite without the lines
