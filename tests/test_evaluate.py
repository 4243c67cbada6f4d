import json

import numpy as np
import pytest

from clients.sim.video import overlay_attention
from clients.stats import wilson_interval
from model.config import HeadConfig, PolicyConfig
from model.policy import FocusPoolPolicy
from training.checkpoint import load_policy, save_checkpoint
from training.evaluate import evaluate_policy, main

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow


def test_wilson_interval_bounds():
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0
    lo, hi = wilson_interval(40, 50)
    assert lo < 0.8 < hi and hi - lo < 0.25


def test_overlay_marks_the_attended_cell_and_the_crop():
    image = np.zeros((84, 84, 3), np.uint8)
    attn = np.zeros((10, 10))
    attn[2, 7] = 1.0
    out = overlay_attention(image, attn, (4, 4), 76)
    cell = out[4 + 2 * 76 // 10 + 3, 4 + 7 * 76 // 10 + 3]
    assert cell.sum() > 200  # the attended cell is bright
    assert out[50, 30].sum() < 100  # an unattended cell stays dark
    assert (out[4, 10] == 255).all()  # crop outline


def _tiny_policy() -> FocusPoolPolicy:
    policy = FocusPoolPolicy(PolicyConfig(head=HeadConfig(down_dims=(16, 32, 64), inference_steps=2)))
    stats = {"min": [-0.5, -0.5, 0.7] + [-1] * 6 + [-1], "max": [0.5, 0.5, 1.2] + [1] * 6 + [1],
             "identity": [False] * 3 + [True] * 6 + [False]}
    policy.set_normalizer({"state": stats, "action": stats})
    return policy


def test_closed_loop_episode_with_attention_video(tmp_path):
    policy = _tiny_policy()
    result = evaluate_policy(policy, "lift", "Panda", episodes=1, seed_start=3, max_steps=16,
                             video_dir=str(tmp_path), videos=1)
    summary = result.summary()
    assert summary["episodes"] == 1 and summary["per_seed"][0]["seed"] == 3
    assert summary["per_seed"][0]["steps"] == 16 and not summary["per_seed"][0]["success"]
    video = summary["per_seed"][0]["video"]
    assert video is not None
    import imageio.v2 as imageio

    frames = imageio.mimread(video)
    assert len(frames) == 16 and frames[0].shape[:2] == (252, 504)


def test_eval_cli_writes_summary_and_videos_beside_the_checkpoint(tmp_path):
    ckpt = save_checkpoint(tmp_path / "run" / "best", _tiny_policy(), {"step": 7})
    files_before = sorted(p.name for p in ckpt.iterdir())
    rc = main(["--ckpt", str(ckpt), "--episodes", "2", "--workers", "2", "--seed-start", "5",
               "--max-steps", "4", "--videos", "1", "--sampler", "ddim", "--steps", "3", "--no-progress"])
    assert rc == 0
    out = tmp_path.resolve() / "run" / "evals" / "best-step7-seeds5-6"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["step"] == 7 and summary["sampler"] == "ddim" and summary["inference_steps"] == 3
    assert [r["seed"] for r in summary["per_seed"]] == [5, 6]
    assert [r["steps"] for r in summary["per_seed"]] == [4, 4]
    assert summary["per_seed"][0]["video"] == str(out / "videos" / "seed_5.mp4")
    assert (out / "videos" / "seed_5.mp4").stat().st_size > 0 and summary["per_seed"][1]["video"] is None
    # The checkpoint directory is untouched and still loads.
    assert sorted(p.name for p in ckpt.iterdir()) == files_before
    load_policy(ckpt)


def test_eval_cli_refuses_a_sampler_that_does_not_fit_the_head(tmp_path, capsys):
    ckpt = save_checkpoint(tmp_path / "best", _tiny_policy(), {"step": 1})
    assert main(["--ckpt", str(ckpt), "--sampler", "flow"]) == 2
    assert "does not fit a diffusion head" in capsys.readouterr().err


@pytest.mark.timeout(300)
def test_a_simulator_that_cannot_start_fails_the_evaluation_instead_of_hanging(tmp_path):
    with pytest.raises(Exception, match="no_such_task"):
        evaluate_policy(_tiny_policy(), "no_such_task", "Panda", episodes=2, workers=2, max_steps=2)
