"""Closed-loop evaluation of a torch policy in the simulator."""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.config import PolicyConfig
from model.policy import FocusPoolPolicy

from .sim.env import SimEnv, make_env, policy_state
from .visualize import overlay_attention, upscale, write_video


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    video: str | None = None


@dataclass
class EvalResult:
    task: str
    robot: str
    episodes: list[EpisodeResult] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        n = len(self.episodes)
        k = sum(e.success for e in self.episodes)
        low, high = wilson_interval(k, n)
        return {
            "task": self.task,
            "robot": self.robot,
            "episodes": n,
            "successes": k,
            "success_rate": k / n if n else 0.0,
            "ci95": [low, high],
            "mean_steps": float(np.mean([e.steps for e in self.episodes])) if n else 0.0,
            "mean_steps_success": float(np.mean([e.steps for e in self.episodes if e.success])) if k else None,
            "per_seed": [asdict(e) for e in self.episodes],
        }


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for a success rate (sensible at 0 and n successes)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


class TorchPolicyRunner:
    """reset / act for a torch policy: keeps the last To frames, centre-crops the images
    exactly as training's evaluation crop, returns the steps of the chunk to execute."""

    def __init__(self, policy: FocusPoolPolicy) -> None:
        self.policy = policy.eval()
        self.cfg = policy.cfg
        self.history: deque = deque(maxlen=self.cfg.n_obs_steps)
        self.last_attention: dict[str, np.ndarray] = {}

    def reset(self) -> None:
        self.history.clear()

    def crop_offset(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        ch, cw = self.cfg.encoder.image_hw
        return (image_hw[0] - ch) // 2, (image_hw[1] - cw) // 2

    def _frame(self, obs: dict) -> dict[str, Any]:
        ch, cw = self.cfg.encoder.image_hw
        images = {}
        for cam in self.cfg.encoder.cameras:
            img = obs[f"{cam}_image"]
            top, left = self.crop_offset(img.shape[:2])
            crop = img[top : top + ch, left : left + cw].transpose(2, 0, 1).astype(np.float32) / 255.0
            images[cam] = torch.from_numpy(crop)
        return {"images": images, "state": torch.from_numpy(policy_state(obs))}

    def act(self, obs: dict) -> np.ndarray:
        frame = self._frame(obs)
        if not self.history:
            self.history.extend([frame] * self.cfg.n_obs_steps)
        else:
            self.history.append(frame)
        batch = {
            "images": {c: torch.stack([f["images"][c] for f in self.history])[None] for c in self.cfg.encoder.cameras},
            "state": torch.stack([f["state"] for f in self.history])[None],
        }
        action, attention = self.policy.predict_action(batch)
        self.last_attention = {c: a[0, -1].numpy() for c, a in attention.items()}
        start = self.cfg.n_obs_steps - 1
        return action[0, start : start + self.cfg.n_action_steps].numpy()


def _video_frame(runner: TorchPolicyRunner, obs: dict) -> np.ndarray:
    panels = []
    crop = runner.cfg.encoder.image_hw[0]
    for cam in runner.cfg.encoder.cameras:
        img = obs[f"{cam}_image"]
        if cam in runner.last_attention:
            img = overlay_attention(img, runner.last_attention[cam], runner.crop_offset(img.shape[:2]), crop)
        panels.append(upscale(img, 3))
    return np.concatenate(panels, axis=1)


def run_episode(
    runner: TorchPolicyRunner, env: SimEnv, seed: int, max_steps: int | None = None, video_path: str | None = None
) -> EpisodeResult:
    obs = env.reset(seed)
    runner.reset()
    limit = max_steps or env.horizon
    steps, frames = 0, []
    while steps < limit:
        chunk = runner.act(obs)
        for action in chunk:
            obs, _, done, _ = env.step(action)
            steps += 1
            if video_path is not None:
                frames.append(_video_frame(runner, obs))
            if env.is_success():
                return _finish(seed, True, steps, frames, video_path)
            if done or steps >= limit:
                break
        if done:
            break
    return _finish(seed, False, steps, frames, video_path)


def _finish(seed: int, success: bool, steps: int, frames: list, video_path: str | None) -> EpisodeResult:
    written = str(write_video(frames, video_path)) if video_path and frames else None
    return EpisodeResult(seed, success, steps, written)


def _worker(args: tuple) -> list[EpisodeResult]:
    cfg_json, weights, task, robot, seeds, max_steps, video_dir, video_seeds = args
    torch.set_num_threads(1)
    policy = FocusPoolPolicy(PolicyConfig.model_validate(cfg_json))
    policy.load_state_dict(weights)
    return _run_seeds(policy, task, robot, seeds, max_steps, video_dir, video_seeds)


def _run_seeds(policy, task, robot, seeds, max_steps, video_dir, video_seeds) -> list[EpisodeResult]:
    runner = TorchPolicyRunner(policy)
    results = []
    with make_env(task, robot, render=True) as env:
        for seed in seeds:
            video = str(Path(video_dir) / f"seed_{seed}.mp4") if video_dir and seed in video_seeds else None
            results.append(run_episode(runner, env, seed, max_steps, video))
    return results


def evaluate_policy(
    policy: FocusPoolPolicy,
    task: str,
    robot: str = "Panda",
    episodes: int = 50,
    *,
    seed_start: int = 100_000,
    workers: int = 1,
    max_steps: int | None = None,
    video_dir: str | None = None,
    videos: int = 0,
    progress: bool = False,
) -> EvalResult:
    seeds = list(range(seed_start, seed_start + episodes))
    video_seeds = set(seeds[:videos])
    result = EvalResult(task, robot)
    policy = policy.eval()
    if workers <= 1:
        result.episodes = _run_seeds(policy, task, robot, seeds, max_steps, video_dir, video_seeds)
        return result
    cfg_json = policy.cfg.model_dump(mode="json")
    weights = {k: v.cpu() for k, v in policy.state_dict().items()}
    shards = [seeds[i::workers] for i in range(workers)]
    jobs = [(cfg_json, weights, task, robot, s, max_steps, video_dir, video_seeds) for s in shards if s]
    with mp.get_context("spawn").Pool(len(jobs)) as pool:
        for part in pool.imap_unordered(_worker, jobs):
            result.episodes.extend(part)
    result.episodes.sort(key=lambda e: e.seed)
    return result


def main(argv: list[str] | None = None) -> int:
    from .checkpoint import load_policy

    parser = argparse.ArgumentParser(
        prog="focuspool-eval", description="Run a checkpoint's EMA policy closed-loop in the simulator."
    )
    parser.add_argument("--ckpt", required=True, help="checkpoint directory, e.g. runs/NAME/best")
    parser.add_argument("--task", help="task (default: the one the checkpoint was evaluated on)")
    parser.add_argument("--robot", help="robot (default: the checkpoint's evaluation robot)")
    parser.add_argument("--episodes", type=int, default=50, help="episodes, one seed each")
    parser.add_argument("--seed-start", type=int, default=100_000, help="first seed; seeds are consecutive")
    parser.add_argument("--workers", type=int, default=2, help="parallel simulator processes")
    parser.add_argument("--max-steps", type=int, help="step limit per episode (default: the task's horizon)")
    parser.add_argument("--steps", type=int, help="override the sampler's inference steps")
    parser.add_argument("--videos", type=int, default=0, help="save this many rollouts with attention overlays")
    parser.add_argument(
        "--video-dir",
        help="where videos go (default: RUN/eval_videos/CKPTNAME-stepN beside the checkpoint, not inside it: "
        "the trainer replaces a checkpoint directory whole)",
    )
    parser.add_argument("--json", help="write the summary with per-seed results to this file")
    args = parser.parse_args(argv)
    try:
        policy, meta = load_policy(args.ckpt)
    except Exception as exc:
        print(f"focuspool-eval: error: {exc}", file=sys.stderr)
        return 2
    if args.steps:
        from .export import with_sampler

        policy = with_sampler(policy, None, args.steps)
    ev = meta.get("train_config", {}).get("eval", {})
    task = args.task or ev.get("task", "lift")
    robot = args.robot or ev.get("robot", "Panda")
    video_dir = args.video_dir
    if args.videos and not video_dir:
        ckpt = Path(args.ckpt).resolve()
        video_dir = str(ckpt.parent / "eval_videos" / f"{ckpt.name}-step{meta.get('step', 0)}")
    result = evaluate_policy(
        policy, task, robot, args.episodes, seed_start=args.seed_start, workers=args.workers,
        max_steps=args.max_steps, video_dir=video_dir, videos=args.videos,
    )
    summary = result.summary()
    text = json.dumps(summary, indent=2)
    if args.json:
        Path(args.json).write_text(text)
    lo, hi = summary["ci95"]
    print(f"{task}/{robot}: success {summary['successes']}/{summary['episodes']} = {summary['success_rate']:.1%} "
          f"(95% CI {lo:.1%}-{hi:.1%}), mean steps {summary['mean_steps']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
