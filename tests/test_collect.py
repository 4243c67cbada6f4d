"""focuspool-collect through the real CLI (subprocesses): a run killed with
SIGKILL after its first demo leaves nothing at --out, --resume completes it, and
the finished file has exactly the documented layout, with camera geometry that
projects the Lift cube onto its pixels in both views."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
EPISODES = 3
CAMS = ("agentview", "robot0_eye_in_hand")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "training.collect", *args]


def _env() -> dict:
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """Run 1 is SIGKILLed as soon as it reports its first demo; run 2 resumes."""
    tmp = tmp_path_factory.mktemp("collect")
    out = tmp / "lift_panda.hdf5"
    partial = tmp / "lift_panda.hdf5.partial"
    args = ["--task", "lift", "--robot", "Panda", "--episodes", str(EPISODES), "--workers", "1",
            "--out", str(out), "--seed-start", "5", "-v"]
    proc = subprocess.Popen(_cli(*args), cwd=REPO, env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    log = b""
    deadline = time.monotonic() + 300
    try:
        while b"wrote demo_0" not in log:
            chunk = proc.stderr.read1(4096) if hasattr(proc.stderr, "read1") else proc.stderr.read(1)
            if not chunk:
                break
            log += chunk
            assert time.monotonic() < deadline, "no demo within 300 s"
    finally:
        # the CLI and its worker process: the whole session we started
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stderr.close()
    assert b"wrote demo_0" in log, log.decode(errors="replace")[-2000:]
    killed = {"out_exists": out.exists(), "partial_exists": partial.exists(), "returncode": proc.returncode}

    resumed = subprocess.run(_cli(*args, "--resume"), cwd=REPO, env=_env(), capture_output=True, text=True,
                             timeout=400)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    return {"out": out, "partial": partial, "killed": killed, "resume_log": resumed.stderr}


def test_kill_leaves_no_output_and_resume_completes(collected):
    assert collected["killed"]["returncode"] == -signal.SIGKILL
    assert not collected["killed"]["out_exists"]
    assert collected["killed"]["partial_exists"]
    assert "resuming" in collected["resume_log"]
    assert collected["out"].exists() and not collected["partial"].exists()
    with h5py.File(collected["out"], "r") as f:
        names = sorted(f["data"].keys())
        assert names == [f"demo_{i}" for i in range(EPISODES)]
        seeds = [int(f["data"][n].attrs["seed"]) for n in names]
        assert len(set(seeds)) == EPISODES and min(seeds) >= 5
        assert seeds == sorted(seeds)  # written in seed order, across the resume too


def test_file_layout_is_exact(collected):
    with h5py.File(collected["out"], "r") as f:
        assert set(f.keys()) == {"data", "mask"}
        data = f["data"]
        assert set(data.attrs.keys()) == {"env_args", "total"}
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["focuspool"]["task"] == "lift"
        assert env_args["env_kwargs"]["controller_configs"]["body_parts"]["right"]["input_type"] == "absolute"
        total = 0
        for name in data:
            demo = data[name]
            assert set(demo.attrs.keys()) == {"num_samples", "seed", "model_file"}
            assert demo.attrs["model_file"].lstrip().startswith("<mujoco")  # the scene, as robomimic keeps it
            T = int(demo.attrs["num_samples"])
            total += T
            assert set(demo.keys()) == {"obs", "actions", "states", "rewards", "dones", "camera"}
            obs = demo["obs"]
            expected = {
                "agentview_image": ((T, 84, 84, 3), np.uint8),
                "robot0_eye_in_hand_image": ((T, 84, 84, 3), np.uint8),
                "robot0_eef_pos": ((T, 3), np.float64),
                "robot0_eef_quat": ((T, 4), np.float64),
                "robot0_gripper_qpos": ((T, 2), np.float64),
                "robot0_joint_pos": ((T, 7), np.float64),
                "robot0_joint_vel": ((T, 7), np.float64),
                "object": ((T, 10), np.float64),
            }
            assert set(obs.keys()) == set(expected)
            for key, (shape, dtype) in expected.items():
                assert obs[key].shape == shape and obs[key].dtype == dtype, key
            assert demo["actions"].shape == (T, 10) and demo["actions"].dtype == np.float64
            assert demo["states"].dtype == np.float64 and demo["states"].shape[0] == T
            assert demo["rewards"].shape == (T,) and demo["rewards"].dtype == np.float64
            dones = demo["dones"][:]
            assert dones.dtype == np.int64 and dones.tolist() == [0] * (T - 1) + [1]
            assert set(demo["camera"].keys()) == set(CAMS)
            for cam in CAMS:
                g = demo["camera"][cam]
                assert set(g.keys()) == {"intrinsics", "extrinsics"}
                assert g["intrinsics"].shape == (3, 3) and g["intrinsics"].dtype == np.float64
                assert g["extrinsics"].shape == (T, 4, 4) and g["extrinsics"].dtype == np.float64
            # absolute actions: gripper in [-1, 1], rot6d rows unit length, position near the hand
            a = demo["actions"][:]
            assert np.all(np.abs(a[:, 9]) <= 1)
            np.testing.assert_allclose(np.linalg.norm(a[:, 3:6], axis=1), 1, atol=1e-6)
            assert np.linalg.norm(a[:, :3] - obs["robot0_eef_pos"][:], axis=1).max() < 0.1
            # the episode ends on the step that lifts the cube to success (sparse reward 1)
            assert demo["rewards"][-1] == pytest.approx(1.0) and demo["rewards"][0] == 0.0
        assert int(data.attrs["total"]) == total
        train = [n.decode() for n in f["mask/train"][:]]
        valid = [n.decode() for n in f["mask/valid"][:]]
        assert f["mask/train"].dtype.kind == "S"
        assert sorted(train + valid) == sorted(data.keys()) and not set(train) & set(valid)
        assert len(valid) == 1


def test_camera_geometry_puts_the_cube_on_its_pixels(collected):
    """World -> pixel with the stored K and E lands on the cube in the stored
    images. The cube's pixels come from a segmentation render of the stored MuJoCo
    state, which must reproduce the stored image, and agree with its red pixels."""
    from clients.sim.env import make_env_from_args

    with h5py.File(collected["out"], "r") as f:
        env = make_env_from_args(f["data"].attrs["env_args"])
        try:
            cube_geoms = [env.raw.sim.model.geom_name2id(g) for g in env.raw.cube.visual_geoms]
            for name in f["data"]:
                demo = f["data"][name]
                T = int(demo.attrs["num_samples"])
                # the eye-in-hand view loses the cube behind the fingers near the grasp
                for t in (0, T // 4):
                    env.set_sim_state(demo["states"][t])
                    cube = demo["obs/object"][t, :3]
                    for cam in CAMS:
                        stored = demo[f"obs/{cam}_image"][t]
                        again = env._render(cam)
                        assert np.abs(again.astype(int) - stored).mean() < 1.0, (name, t, cam)
                        K = demo[f"camera/{cam}/intrinsics"][:]
                        E = demo[f"camera/{cam}/extrinsics"][t]
                        p = K @ (E @ np.append(cube, 1.0))[:3]
                        col, row = p[0] / p[2], p[1] / p[2]
                        mask = np.isin(env.render_segmentation(cam), cube_geoms)
                        rows, cols = np.nonzero(mask)
                        assert len(rows) > 3, (name, t, cam)
                        assert np.min(np.hypot(cols - col, rows - row)) <= 2.0, (name, t, cam, col, row)
                        assert np.hypot(cols.mean() - col, rows.mean() - row) < 3.0, (name, t, cam)
                        img = stored.astype(int)
                        red = (img[..., 0] > 60) & (img[..., 0] > 1.5 * img[..., 1]) & (img[..., 0] > 1.5 * img[..., 2])
                        assert (red & mask).sum() >= 0.5 * red.sum() > 0, (name, t, cam)
        finally:
            env.close()


def test_help_documents_every_flag():
    from training.collect import build_inspect_parser, build_parser

    for parser in (build_parser(), build_inspect_parser()):
        for action in parser._actions:
            assert action.help, action.dest
    text = build_parser().format_help()
    for flag in ("--task", "--robot", "--episodes", "--workers", "--out", "--seed-start", "--resume", "--full-quality"):
        assert flag in text


def test_inspect_draws_the_demo_it_is_given(tmp_path):
    from PIL import Image

    from training import collect
    from training.data.synthetic import write_synthetic_file

    path = str(tmp_path / "demos.hdf5")
    write_synthetic_file(path, n_demos=3, length=40, n_valid=0)
    out = tmp_path / "d.png"
    assert collect.main(["inspect", path, "--demo", "2", "--out", str(out), "--every", "5"]) == 0
    with Image.open(out) as im:  # one column per shown frame: --every reached the drawing
        wide = im.size[0]
    assert collect.main(["inspect", path, "--demo", "2", "--out", str(out), "--every", "20"]) == 0
    with Image.open(out) as im:
        assert im.size[0] < wide
    assert collect.main(["inspect", path, "--demo", "7", "--out", str(out)]) == 2  # no such demo: one line


def test_refuses_to_clobber_and_reports_a_capped_run(tmp_path, capsys):
    from training import collect

    out = tmp_path / "x.hdf5"
    out.write_bytes(b"")
    assert collect.main(["--task", "lift", "--episodes", "1", "--out", str(out)]) == 2  # a usage error
    assert "exists; pass --overwrite" in capsys.readouterr().err
    out.unlink()
    (tmp_path / "x.hdf5.partial").write_bytes(b"")
    assert collect.main(["--task", "lift", "--episodes", "1", "--out", str(out)]) == 2
    assert "pass --resume to continue it" in capsys.readouterr().err
    # one attempt allowed, two demos asked for: a clear failure, the demo kept
    rc = collect.main(["--task", "lift", "--episodes", "2", "--workers", "0", "--max-attempts", "1",
                       "--out", str(out), "--overwrite"])
    assert rc == collect.EXIT_INCOMPLETE == 3
    assert "only 1 of 2" in capsys.readouterr().err
    assert not out.exists()
    with h5py.File(tmp_path / "x.hdf5.partial", "r") as f:
        assert len(f["data"]) == 1


def test_extend_adds_demos_with_the_following_seeds_to_a_finished_file(collected, tmp_path):
    out = tmp_path / "lift_panda.hdf5"
    out.write_bytes(collected["out"].read_bytes())
    with h5py.File(out, "r") as f:
        before = [int(f["data"][n].attrs["seed"]) for n in sorted(f["data"], key=lambda n: int(n.split("_")[1]))]
        first = f["data/demo_0/actions"][()]
    args = ["--task", "lift", "--robot", "Panda", "--episodes", str(EPISODES + 1), "--workers", "0",
            "--out", str(out), "--seed-start", "5"]
    refused = subprocess.run(_cli(*args), cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "--extend" in refused.stderr  # a finished file is not replaced silently
    done = subprocess.run(_cli(*args, "--extend"), cwd=REPO, env=_env(), capture_output=True, text=True,
                          timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    with h5py.File(out, "r") as f:
        names = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
        seeds = [int(f["data"][n].attrs["seed"]) for n in names]
        assert len(names) == EPISODES + 1 and seeds[:EPISODES] == before and seeds[-1] > max(before)
        assert np.array_equal(f["data/demo_0/actions"][()], first)  # the recorded demos as they were
        assert len(f["mask/train"]) + len(f["mask/valid"]) == EPISODES + 1
        assert "next_seed" not in f["data"].attrs and "complete" not in f["data"][names[-1]].attrs
    assert not (tmp_path / "lift_panda.hdf5.partial").exists()
