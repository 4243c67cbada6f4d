"""Closed-loop evaluation of a checkpoint in the simulator (``focuspool-eval``).

The episodes are the simulator client's (``clients.sim.episodes``), with the torch
policy behind the same policy interface a server's clients have."""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

from clients.cli_support import add_debug_flag, run_cli
from clients.files import write_json_atomic
from clients.sim.episodes import EpisodesResult, run_episodes, sim_executor_config
from model.policy import FocusPoolPolicy

from .torch_policy import TorchPolicy, torch_policy_from_state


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
    noise: int | None = None,
) -> EpisodesResult:
    """Run ``episodes`` seeded episodes (seeds ``seed_start`` on) of the torch policy
    through the simulator client's episode loop (``clients.sim.episodes``); the first
    ``videos`` of them are recorded into ``video_dir``. ``progress`` shows a bar with
    successes so far. ``noise`` names a noise stream for like-for-like comparisons
    (``clients.policy.noise_stream``)."""
    policy = policy.eval()
    if workers <= 1:
        adapter = TorchPolicy(policy)

        def factory(_tag: str) -> TorchPolicy:
            return adapter
    else:
        state = {k: v.cpu() for k, v in policy.state_dict().items()}
        factory = partial(_worker_policy, policy.cfg.model_dump(mode="json"), state)
    seeds = range(seed_start, seed_start + episodes)
    result = run_episodes(factory, task, robot, seeds, workers=workers, max_steps=max_steps, video_dir=video_dir,
                          videos=videos, progress=progress, config=sim_executor_config(max_failures=1),
                          noise=noise)
    if result.aborted:  # an in-process policy that fails is a bug to see, not a lost episode
        raise RuntimeError(f"evaluation failed: {result.aborted}")
    return result


def _worker_policy(cfg_json: dict, weights: dict, _tag: str) -> TorchPolicy:
    return torch_policy_from_state(cfg_json, weights, threads=1)


def default_out_dir(ckpt: str | Path, step: int, seed_start: int, episodes: int) -> Path:
    """RUN/evals/CKPTNAME-stepN-seedsA-B: beside the checkpoint, not inside it, because the
    trainer replaces a checkpoint directory whole when it rewrites it."""
    ckpt = Path(ckpt).resolve()
    return ckpt.parent / "evals" / f"{ckpt.name}-step{step}-seeds{seed_start}-{seed_start + episodes - 1}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="focuspool-eval",
        description="Run a checkpoint's EMA policy closed-loop in the simulator and report its success rate "
        "(95% Wilson interval), episode lengths and per-seed results.",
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
    parser.add_argument("--sampler", choices=["ddpm", "ddim", "flow"], help="inference sampler (default: the "
                                                                            "checkpoint's)")
    parser.add_argument("--steps", type=int, help="inference steps of the sampler (default: the checkpoint's)")
    parser.add_argument("--ddim-start", type=int, metavar="T",
                        help="DDIM's first timestep, the steps spaced evenly below it (focuspool-export --ddim-start)")
    parser.add_argument("--videos", type=int, default=0, help="record the first N episodes with attention overlays")
    parser.add_argument("--noise-stream", type=int, metavar="N",
                        help="draw each chunk's initial noise from stream N (depends on stream, seed and tick only: "
                        "the same as focuspool-sim --noise-stream N sends to a server)")
    parser.add_argument(
        "--out", help="where summary.json and the videos go (default: RUN/evals/CKPTNAME-stepN-seedsA-B, "
        "beside the checkpoint)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    return run_cli("focuspool-eval", lambda: _evaluate(args), args.debug)


def _evaluate(args: argparse.Namespace) -> int:
    from .checkpoint import load_policy

    if args.episodes < 1 or args.workers < 1:
        raise ValueError("--episodes and --workers must be at least 1")
    policy, meta = load_policy(args.ckpt)
    policy.use_sampler(args.sampler, args.steps, "keep" if args.ddim_start is None else args.ddim_start)
    ev = meta.get("train_config", {}).get("eval", {})
    task = args.task or ev.get("task", "lift")
    robot = args.robot or ev.get("robot", "Panda")
    out = (
        Path(args.out)
        if args.out
        else default_out_dir(args.ckpt, int(meta.get("step", 0)), args.seed_start, args.episodes)
    )
    out.mkdir(parents=True, exist_ok=True)
    result = evaluate_policy(
        policy, task, robot, args.episodes, seed_start=args.seed_start, workers=args.workers,
        max_steps=args.max_steps, video_dir=str(out / "videos") if args.videos else None, videos=args.videos,
        progress=not args.no_progress, noise=args.noise_stream,
    )
    summary = {
        "checkpoint": str(Path(args.ckpt).resolve()),
        "step": meta.get("step"),
        "sampler": policy.cfg.head.sampler,
        "inference_steps": policy.cfg.head.inference_steps,
        "ddim_start": policy.cfg.head.ddim_start,
        "noise_stream": args.noise_stream,
        **result.summary(),
    }
    write_json_atomic(out / "summary.json", summary, indent=2)
    lo, hi = summary["ci95"]
    print(
        f"{task}/{robot}: success {summary['successes']}/{summary['episodes']} = {summary['success_rate']:.1%} "
        f"(95% CI {lo:.1%}-{hi:.1%}), mean steps {summary['mean_steps']:.0f}; "
        f"per-seed results in {out / 'summary.json'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
