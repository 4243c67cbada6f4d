"""Closed-loop evaluation of a torch policy in the simulator."""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import traceback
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
        # The policy may live on a GPU (evaluation inside a CUDA training run).
        device = next(self.policy.parameters()).device
        batch = {
            "images": {
                c: torch.stack([f["images"][c] for f in self.history])[None].to(device) for c in self.cfg.encoder.cameras
            },
            "state": torch.stack([f["state"] for f in self.history])[None].to(device),
        }
        action, attention = self.policy.predict_action(batch)
        self.last_attention = {c: a[0, -1].float().cpu().numpy() for c, a in attention.items()}
        start = self.cfg.n_obs_steps - 1
        return action[0, start : start + self.cfg.n_action_steps].float().cpu().numpy()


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


# One policy and one simulator per worker process, built once; episodes are dealt out
# one at a time so that a long episode does not hold up a whole shard.
_WORKER: dict[str, Any] = {}


def _init_worker(cfg_json: dict, weights: dict, task: str, robot: str) -> None:
    # Out of the parent's process group: Ctrl-C or a group SIGTERM would kill a worker
    # mid-episode and leave the pool waiting for its result. The parent stops the pool.
    os.setpgid(0, 0)
    torch.set_num_threads(1)
    try:
        policy = FocusPoolPolicy(PolicyConfig.model_validate(cfg_json))
        policy.load_state_dict(weights)
        _WORKER["runner"] = TorchPolicyRunner(policy)
        _WORKER["env"] = make_env(task, robot, render=True)  # lives as long as the worker
    except Exception:
        # Raised from the initializer, the pool would start a new worker forever; the first
        # episode reports it instead, as text, since not every exception survives pickling.
        _WORKER["error"] = traceback.format_exc()


def _worker_episode(job: tuple[int, int | None, str | None]) -> EpisodeResult:
    if "error" in _WORKER:
        raise RuntimeError(f"simulator worker failed to start:\n{_WORKER['error']}")
    seed, max_steps, video = job
    return run_episode(_WORKER["runner"], _WORKER["env"], seed, max_steps, video)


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
    """Run ``episodes`` seeded episodes (seeds ``seed_start`` on); the first ``videos`` of
    them are recorded into ``video_dir``. ``progress`` shows a bar with successes so far."""
    seeds = list(range(seed_start, seed_start + episodes))
    jobs = [
        (seed, max_steps, str(Path(video_dir) / f"seed_{seed}.mp4") if video_dir and i < videos else None)
        for i, seed in enumerate(seeds)
    ]
    result = EvalResult(task, robot)
    policy = policy.eval()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="episode", dynamic_ncols=True, desc=f"{task}/{robot}")

    def record(episode: EpisodeResult) -> None:
        result.episodes.append(episode)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{sum(e.success for e in result.episodes)}/{len(result.episodes)}")

    try:
        if workers <= 1:
            runner = TorchPolicyRunner(policy)
            with make_env(task, robot, render=True) as env:
                for seed, steps, video in jobs:
                    record(run_episode(runner, env, seed, steps, video))
        else:
            init = (policy.cfg.model_dump(mode="json"), {k: v.cpu() for k, v in policy.state_dict().items()}, task, robot)
            with mp.get_context("spawn").Pool(min(workers, len(jobs)), _init_worker, init) as pool:
                for episode in pool.imap_unordered(_worker_episode, jobs):
                    record(episode)
    finally:
        if bar is not None:
            bar.close()
    result.episodes.sort(key=lambda e: e.seed)
    return result


def default_out_dir(ckpt: str | Path, step: int, seed_start: int, episodes: int) -> Path:
    """RUN/evals/CKPTNAME-stepN-seedsA-B: beside the checkpoint, not inside it, because the
    trainer replaces a checkpoint directory whole when it rewrites it."""
    ckpt = Path(ckpt).resolve()
    return ckpt.parent / "evals" / f"{ckpt.name}-step{step}-seeds{seed_start}-{seed_start + episodes - 1}"


def main(argv: list[str] | None = None) -> int:
    from .checkpoint import load_policy

    parser = argparse.ArgumentParser(
        prog="focuspool-eval",
        description="Run a checkpoint's EMA policy closed-loop in the simulator and report its success rate "
        "(95%% Wilson interval), episode lengths and per-seed results.",
    )
    parser.add_argument("--ckpt", required=True, help="checkpoint directory, e.g. runs/NAME/best")
    parser.add_argument("--task", help="task (default: the one the checkpoint was evaluated on)")
    parser.add_argument("--robot", help="robot (default: the checkpoint's evaluation robot)")
    parser.add_argument("--episodes", type=int, default=50, help="episodes, one seed each (default 50)")
    parser.add_argument(
        "--seed-start", type=int, default=200_000,
        help="first seed; seeds are consecutive (default 200000, disjoint from the 100000+ seeds that "
        "training's own evaluations use to pick `best`)",
    )
    parser.add_argument("--workers", type=int, default=2, help="parallel simulator processes (default 2)")
    parser.add_argument("--max-steps", type=int, help="step limit per episode (default: the task's horizon)")
    parser.add_argument("--sampler", choices=["ddpm", "ddim", "flow"], help="inference sampler (default: the checkpoint's)")
    parser.add_argument("--steps", type=int, help="inference steps of the sampler (default: the checkpoint's)")
    parser.add_argument("--videos", type=int, default=0, help="record the first N episodes with attention overlays")
    parser.add_argument(
        "--out", help="where summary.json and the videos go (default: RUN/evals/CKPTNAME-stepN-seedsA-B, "
        "beside the checkpoint)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        if args.episodes < 1 or args.workers < 1:
            raise ValueError("--episodes and --workers must be at least 1")
        policy, meta = load_policy(args.ckpt)
        policy.use_sampler(args.sampler, args.steps)
    except Exception as exc:
        print(f"focuspool-eval: error: {exc}", file=sys.stderr)
        return 2
    ev = meta.get("train_config", {}).get("eval", {})
    task = args.task or ev.get("task", "lift")
    robot = args.robot or ev.get("robot", "Panda")
    out = Path(args.out) if args.out else default_out_dir(args.ckpt, int(meta.get("step", 0)), args.seed_start, args.episodes)
    out.mkdir(parents=True, exist_ok=True)
    result = evaluate_policy(
        policy, task, robot, args.episodes, seed_start=args.seed_start, workers=args.workers,
        max_steps=args.max_steps, video_dir=str(out / "videos") if args.videos else None, videos=args.videos,
        progress=not args.no_progress,
    )
    summary = {
        "checkpoint": str(Path(args.ckpt).resolve()),
        "step": meta.get("step"),
        "sampler": policy.cfg.head.sampler,
        "inference_steps": policy.cfg.head.inference_steps,
        **result.summary(),
    }
    tmp = out / "summary.json.partial"
    tmp.write_text(json.dumps(summary, indent=2))
    tmp.replace(out / "summary.json")
    lo, hi = summary["ci95"]
    print(f"{task}/{robot}: success {summary['successes']}/{summary['episodes']} = {summary['success_rate']:.1%} "
          f"(95% CI {lo:.1%}-{hi:.1%}), mean steps {summary['mean_steps']:.0f}; per-seed results in {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
