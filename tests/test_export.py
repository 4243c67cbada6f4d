"""Checkpoint -> ONNX bundle -> torch-free runtime, checked against torch."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from helpers.exports import make_policy

from service.runtime import PolicyRuntime
from training.checkpoint import save_checkpoint
from training.export import export_bundle

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def frames(n=2, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        images = {c: rng.integers(0, 256, (84, 84, 3), dtype=np.uint8) for c in ("agentview", "robot0_eye_in_hand")}
        state = np.concatenate(
            [rng.uniform(-0.2, 0.2, 3) + [0, 0, 1.0], rng.uniform(-1, 1, 6), rng.uniform(0, 0.08, 1)]
        )
        out.append((images, state.astype(np.float32)))
    return out


def torch_obs(seq):
    def crop(img):
        return torch.from_numpy(img[4:80, 4:80].transpose(2, 0, 1).astype(np.float32) / 255.0)

    cams = seq[0][0].keys()
    return {
        "images": {c: torch.stack([crop(f[0][c]) for f in seq])[None] for c in cams},
        "state": torch.from_numpy(np.stack([f[1] for f in seq]))[None],
    }


@pytest.mark.parametrize(
    "pooling,stage,head",
    # each export takes 15-60 s: the FocusPool-L1 pair is shared with test_prefix_sampling.py and
    # the int8 test; the trunk's stages differ only in their number of blocks
    [("focuspool", "l1", "diffusion"), ("focuspool", "l1", "flow"), ("spatial_softmax", "l2", "diffusion"),
     ("rvt2_crop", "l1", "diffusion")],
)
def test_runtime_matches_torch_predict_action(exported, pooling, stage, head):
    policy, bundle = exported(pooling, stage, head)
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["model"]["pooling"] == pooling and manifest["model"]["stage"] == stage
    assert manifest["sampler"] == {"kind": "flow" if head == "flow" else "ddim", "steps": 2,
                                   "prefix": "flow_guidance" if head == "flow" else "ddim_inpaint"}
    assert set(manifest["files"]) >= {"encoder.onnx", "sampler.onnx"}
    for graph in ("encoder.onnx", "sampler.onnx"):  # the exact rewrite ran: it computes the same, only faster
        nodes = onnx.load(str(bundle / graph), load_external_data=False).graph.node
        shapes = {n.output[0] for n in nodes if n.op_type == "Shape"}
        assert not [n.name for n in nodes if n.op_type == "Reshape" and n.input[1] in shapes], graph

    runtime = PolicyRuntime(bundle)
    seq = frames(2)
    noise = np.random.default_rng(1).standard_normal((16, 10)).astype(np.float32)
    runtime.act("s", seq[0][0], seq[0][1], noise=noise, frame_id=0)
    got = runtime.act("s", seq[1][0], seq[1][1], noise=noise, frame_id=1)
    want, attention = policy.predict_action(torch_obs(seq), torch.from_numpy(noise)[None])

    norm = policy.action_normalizer.normalize
    diff = (norm(torch.from_numpy(got.action)) - norm(want[0])).abs().max().item()
    assert diff < 1e-4, diff
    for cam, attn in attention.items():
        assert np.abs(got.attention[cam] - attn[0, -1].numpy()).max() < 1e-4
    assert got.action_sim7.shape == (16, 7)


def test_the_export_command_writes_sampler_provenance_and_closed_loop_then_annotates(tmp_path):
    """focuspool-export --steps/--ddim-start/--data/--training-commit/--evaluation, run as a
    command (one export: each costs 15-20 s), then --annotate, and the refusals that come
    before any graph is written (a sampler the head does not have, another demo file)."""
    import h5py

    from service.bundle import load_bundle
    from training.checkpoint import sha256_file
    from training.export import main

    data = tmp_path / "demos.hdf5"
    with h5py.File(data, "w") as f:
        for k in range(3):
            f.create_group(f"data/demo_{k}")
    policy = make_policy("avgpool", "l1", "diffusion")  # the cheapest graphs to export
    ckpt = save_checkpoint(tmp_path / "ckpt", policy, {
        "step": 12, "dataset_sha256": sha256_file(data), "image_hw": [84, 84],
        "embodiment": {"robot": "XArm7", "frame": "base", "rate_hz": 10.0},
        "init_from": {"checkpoint": "runs/first/best", "step": 3500}})
    summary = {"task": "lift", "robot": "Panda", "transport": "zenoh_query", "episodes": 20, "successes": 17,
               "success_rate": 0.85, "ci95": [0.64, 0.95], "per_seed": [{"seed": 7}, {"seed": 26}]}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    out = tmp_path / "bundle"
    proc = subprocess.run([sys.executable, "-m", "training.export", "--ckpt", str(ckpt), "--out", str(out),
                           "--sampler", "ddim", "--steps", "2", "--ddim-start", "80", "--data", str(data),
                           "--training-commit", "abc123", "--evaluation", str(tmp_path / "summary.json")],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["trained"] is True
    assert manifest["sampler"] == {"kind": "ddim", "steps": 2, "start": 80, "prefix": "ddim_inpaint"}
    assert manifest["model"]["policy_config"]["head"]["ddim_start"] == 80
    # the export's own check: the graphs against torch sampling at 80, 40
    assert manifest["provenance"]["export_parity_max_abs"] < 1e-4
    # the demos' robot, frame and control rate, from the checkpoint, for the robot client's checks
    assert {k: manifest["action"][k] for k in ("robot", "frame", "rate_hz")} == {
        "robot": "XArm7", "frame": "base", "rate_hz": 10.0}
    prov = manifest["provenance"]
    assert prov["dataset"] == {"file": "demos.hdf5", "sha256": sha256_file(data), "demos": 3}
    assert prov["dataset_sha256"] == sha256_file(data)
    assert prov["training_commit"] == "abc123" and prov["step"] == 12
    assert prov["fine_tuned_from"] == {"checkpoint": "runs/first/best", "step": 3500}
    assert prov["closed_loop"]["successes"] == 17 and prov["closed_loop"]["seeds"] == [7, 26]

    files_before = {p.name: sha256_file(p) for p in out.iterdir() if p.name != "manifest.json"}
    summary["successes"] = 18
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    assert main(["--annotate", str(out), "--evaluation", str(tmp_path / "summary.json")]) == 0
    assert json.loads((out / "manifest.json").read_text())["provenance"]["closed_loop"]["successes"] == 18
    assert {p.name: sha256_file(p) for p in out.iterdir() if p.name != "manifest.json"} == files_before
    load_bundle(out)  # still a whole, verifiable bundle

    bad = subprocess.run([sys.executable, "-m", "training.export", "--ckpt", str(ckpt), "--out",
                          str(tmp_path / "b2"), "--sampler", "flow"], cwd=REPO, capture_output=True, text=True,
                         timeout=600)
    assert bad.returncode == 2 and "does not fit" in bad.stderr
    other = tmp_path / "other.hdf5"
    with h5py.File(other, "w") as f:
        f.create_group("data/demo_0")
    assert main(["--ckpt", str(ckpt), "--out", str(tmp_path / "b2"), "--data", str(other)]) == 2  # wrong data
    assert not (tmp_path / "b2").exists()


def test_a_ddpm_policy_is_refused_before_anything_is_written(tmp_path):
    policy = make_policy("avgpool", "l2", "diffusion")
    policy.use_sampler("ddpm", 10)
    assert policy.cfg.head.sampler == "ddpm" and policy.cfg.head.inference_steps == 10
    with pytest.raises(ValueError, match="DDPM .* cannot be exported"):
        export_bundle(policy, tmp_path / "b", name="b", trained=False)
    assert not (tmp_path / "b").exists()


def test_the_manifest_is_validated_by_the_loaders_models_before_it_is_written(tmp_path, monkeypatch, caplog):
    """Export and loading share service.bundle's Manifest: an exporter that writes a manifest the
    server would refuse fails at export, naming the field, and leaves nothing behind. (The
    graphs are exported first, without torch.onnx's lines about a missing torchvision.)"""
    import logging

    import training.export as export

    caplog.set_level(logging.WARNING)
    policy = make_policy("avgpool", "l1", "diffusion")
    monkeypatch.setattr(export, "STATE_LAYOUT", [{"key": "eef pos", "dim": 3}, *export.STATE_LAYOUT[1:]])
    with pytest.raises(ValueError, match=r"state\.0\.key"):
        export_bundle(policy, tmp_path / "b", name="b", trained=False)
    assert not (tmp_path / "b").exists() and not list(tmp_path.iterdir())
    assert "torchvision is not installed" not in caplog.text


def test_an_xarm_run_recorded_in_a_bundle_keeps_the_time_each_episode_had(tmp_path):
    """--annotate with a `focuspool-xarm run --out` file: the episode length goes into the
    record with the counts (39/50 in 15 s and 49/50 in 30 s are different claims)."""
    from training.export import main
    from training.synthetic_bundle import write_test_bundle

    tb = write_test_bundle(tmp_path / "b")
    totals = {"episodes": 50, "successes": 49, "success_rate": 0.98, "ci95": [0.89, 1.0], "seeds": [600000, 600049],
              "stopped": 0, "clipped": {"step": 822}, "rate_limited": {"accel": 397}, "max_tracking_error_m": 0.04}
    run = {"kind": "focuspool-xarm run", "task": "lift", "backend": "sim", "rate_hz": 10.0, "duration_s": 30.0,
           "totals": totals, "episodes": []}
    (tmp_path / "run.json").write_text(json.dumps(run))
    assert main(["--annotate", str(tb.path), "--evaluation", str(tmp_path / "run.json")]) == 0
    record = json.loads((tb.path / "manifest.json").read_text())["provenance"]["closed_loop"]
    assert record["kind"] == "xarm_run" and record["duration_s"] == 30.0
    assert (record["successes"], record["episodes"], record["seeds"]) == (49, 50, [600000, 600049])


def test_an_int8_encoder_bundle_is_marked_close_to_float32_and_serves(tmp_path, exported):
    from training.data.synthetic import write_synthetic_file
    from training.quantize import calibration_feeds

    data = tmp_path / "syn.hdf5"
    write_synthetic_file(str(data), n_demos=4, length=30)
    policy, fp32 = exported("focuspool", "l1", "diffusion")
    feeds = calibration_feeds(data, policy.cfg.encoder.cameras, tuple(policy.cfg.encoder.image_hw), frames=24)
    assert len(feeds) == 24 and feeds[0]["image_agentview"].shape == (1, 3, 76, 76)
    q8 = export_bundle(policy, tmp_path / "q8", name="q8", trained=False, int8_calibration=feeds)
    m = json.loads((q8 / "manifest.json").read_text())
    assert m["precision"]["encoder"] == "int8" and m["precision"]["sampler"] == "float32"
    assert "encoder.onnx.data" not in m["files"]  # one file: the int8 weights inside
    import onnx

    ops = {n.op_type for n in onnx.load(str(q8 / "encoder.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert m["precision"]["features_vs_float32"]["max_rel_max"] < 0.05
    assert json.loads((fp32 / "manifest.json").read_text())["precision"] == {"encoder": "float32", "sampler": "float32"}
    # both serve; the int8 bundle's chunk stays near the float32 one's for the same frames and noise
    a, b = PolicyRuntime(fp32), PolicyRuntime(q8)
    noise = np.random.default_rng(3).standard_normal((16, 10)).astype(np.float32)
    for i, (imgs, state) in enumerate(frames(3)):
        ra = a.act("s", imgs, state, noise=noise, frame_id=i)
        rb = b.act("s", imgs, state, noise=noise, frame_id=i)
    assert not np.array_equal(ra.action, rb.action)
    assert np.abs(ra.action - rb.action).max() < 0.1


def test_parity_samples_the_torch_policy_with_the_bundles_steps(tmp_path):
    from training.parity import _bundle_steps

    for sampler, want in (({"kind": "ddim", "steps": 5}, 5), ({"kind": "flow", "steps": 8}, None), ({}, None)):
        (tmp_path / "manifest.json").write_text(json.dumps({"sampler": sampler}))
        assert _bundle_steps(tmp_path) == want
