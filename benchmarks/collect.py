"""Demonstration benchmarks: rendered Lift demos per minute per worker, and the
scripted experts' success table (task x robot).

    .venv/bin/python benchmarks/collect.py                 # speed + table over 10 seeds
    .venv/bin/python benchmarks/collect.py --seeds 50      # the full table
    .venv/bin/python benchmarks/collect.py --skip-table --demos 20

Everything runs in this one process (one core): the speed figure is per worker,
and the table runs without rendering. Pass --json FILE to keep the numbers.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from clients.sim.env import ROBOTS, TASKS, make_env  # noqa: E402
from training.sim.experts import run_episode  # noqa: E402


def measure_speed(demos: int, *, fast_render: bool = True, task: str = "lift", robot: str = "Panda") -> dict:
    """Record ``demos`` successful rendered episodes exactly as a collection worker
    does (``training.collect.record_episode``) and time them."""
    from training.collect import record_episode

    env = make_env(task, robot, render=True, fast_render=fast_render)
    try:
        record_episode(env, 10_000)  # warm-up: first render, numba/torch caches
        kept, attempts, steps = 0, 0, 0
        start, cpu_start = time.perf_counter(), time.process_time()
        seed = 0
        while kept < demos:
            episode = record_episode(env, seed)
            attempts += 1
            seed += 1
            if episode is not None:
                kept += 1
                steps += len(episode["actions"])
        elapsed = time.perf_counter() - start
        cpu = time.process_time() - cpu_start  # all of this process's threads
    finally:
        env.close()
    return {
        "task": task,
        "robot": robot,
        "fast_render": fast_render,
        "demos": kept,
        "attempts": attempts,
        "seconds": elapsed,
        "cpu_seconds": cpu,
        "demos_per_minute": 60.0 * kept / elapsed,
        # what one worker with a core to itself manages (wall time suffers when
        # other processes share the cores)
        "demos_per_cpu_minute": 60.0 * kept / cpu,
        "steps_per_second": steps / elapsed,
        "mean_steps": steps / max(kept, 1),
    }


def success_table(tasks, robots, seeds: int, seed_start: int = 0) -> list[dict]:
    rows = []
    for task in tasks:
        for robot in robots:
            env = make_env(task, robot, render=False)
            start = time.perf_counter()
            try:
                results = [run_episode(env, s) for s in range(seed_start, seed_start + seeds)]
            finally:
                env.close()
            ok = [r for r in results if r.success]
            row = {
                "task": task,
                "robot": robot,
                "seeds": seeds,
                "successes": len(ok),
                "rate": len(ok) / seeds,
                "failed_seeds": [r.seed for r in results if not r.success],
                "mean_steps_success": sum(r.steps for r in ok) / max(len(ok), 1),
                "seconds": time.perf_counter() - start,
            }
            rows.append(row)
            print(
                f"  {task:12s} {robot:6s} {row['successes']:3d}/{seeds}  ({100 * row['rate']:5.1f}%)"
                f"  mean steps {row['mean_steps_success']:6.1f}  failed {row['failed_seeds']}",
                flush=True,
            )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", type=int, default=10, help="rendered Lift demos to time (default 10)")
    p.add_argument("--full-quality", action="store_true", help="also time robosuite's full-quality rendering")
    p.add_argument("--seeds", type=int, default=10, help="seeds per task and robot for the success table (default 10; "
                                                         "use 50 for the reported table)")
    p.add_argument("--seed-start", type=int, default=0, help="first seed of the success table (default 0)")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), help=f"tasks for the table (default: {' '.join(TASKS)})")
    p.add_argument(
        "--robots", nargs="+", default=list(ROBOTS), help=f"robots for the table (default: {' '.join(ROBOTS)})"
    )
    p.add_argument("--skip-speed", action="store_true", help="skip the rendered-demo timing")
    p.add_argument("--skip-table", action="store_true", help="skip the success table")
    p.add_argument("--json", type=Path, help="also write the results to this JSON file")
    args = p.parse_args(argv)

    torch.set_num_threads(1)
    out: dict = {}
    if not args.skip_speed:
        print(f"Rendered Lift demos, one worker (this process), {args.demos} demos:", flush=True)
        runs = [measure_speed(args.demos, fast_render=True)]
        if args.full_quality:
            runs.append(measure_speed(args.demos, fast_render=False))
        for r in runs:
            label = "fast render" if r["fast_render"] else "full quality"
            print(
                f"  {label:12s}: {r['demos_per_minute']:5.1f} demos/min/worker (wall clock),"
                f" {r['demos_per_cpu_minute']:5.1f} per CPU-minute"
                f"  ({r['steps_per_second']:5.1f} steps/s, {r['mean_steps']:.1f} steps/demo,"
                f" {r['demos']}/{r['attempts']} kept, load average {os.getloadavg()[0]:.1f})",
                flush=True,
            )
        out["speed"] = runs
    if not args.skip_table:
        print(
            f"Expert success without rendering, seeds {args.seed_start}..{args.seed_start + args.seeds - 1}:",
            flush=True,
        )
        out["success"] = success_table(args.tasks, args.robots, args.seeds, args.seed_start)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
