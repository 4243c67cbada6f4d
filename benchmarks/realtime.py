"""Real-time execution under latency (issue 17): success, episode time and smoothness
of four ways to execute chunks, at injected delays, on the same held-out seeds.

    python benchmarks/realtime.py                                  # Lift, default bundle, 50 episodes a cell
    python benchmarks/realtime.py --delays 0 200 --episodes 10     # a quick look

The simulator runs "as a real robot would" in stepped time (``clients.executor``,
``delay_ms``): while a chunk is in flight the simulation keeps executing the queued
actions, and the chunk joins the queue ``ceil(delay / dt)`` ticks after its
observation. Delays are injected (fixed here), so every cell repeats exactly for its
seeds. The modes, at each delay:

* ``sync``: the simulation pauses while the chunk is computed (nothing executes
  during the delay; the pauses count in the episode time), 8 rows per chunk;
* ``naive``: asynchronous; a chunk is requested when ``d + overlap`` actions remain
  queued (d = the delay in ticks, ``--overlap`` 3), so it arrives with ``overlap``
  actions of the previous chunk still queued, and replaces them; rows of the chunk
  that are already in the past are dropped. (With no overlap, a chunk would arrive
  as the queue runs dry, and ensembling would have nothing to average);
* ``ensemble``: the same, with overlapping predictions averaged (ACT's temporal
  ensembling, ``--blend`` M);
* ``prefix``: the same, each request carrying the queued actions as a prefix and the
  expected delay (``clients.policy.Prefix``, soft schedule); the bundle inpaints them.

The asynchronous modes queue the rest of each chunk's horizon (15 rows at horizon 16),
which delays beyond 8 rows need. The simulator's control rate is robosuite's 20 Hz,
the rate the policy was trained at, so 100 ms is 2 ticks.

Smoothness: the mean jump in commanded position at ticks that switch to a newer
chunk, and the mean jerk of the commanded position (third difference / dt^3).
Writes ``OUT/realtime.json`` and ``OUT/realtime.png`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from functools import partial
from pathlib import Path

from clients.executor import ExecutorConfig, delay_ticks
from clients.sim.env import CONTROL_FREQ
from clients.sim.episodes import run_episodes, sim_executor_config

MODES = ("sync", "naive", "ensemble", "prefix")


def _factory(bundle: str, tag: str):
    from service.local_policy import LocalBundlePolicy

    return LocalBundlePolicy(bundle, session_id=f"realtime-{tag}")


def mode_config(mode: str, delay_ms: float, blend: float, horizon_rows: int, overlap: int) -> ExecutorConfig:
    d = delay_ticks(delay_ms, CONTROL_FREQ)
    if mode == "sync":
        return sim_executor_config(delay_ms=delay_ms, synchronous=True)
    common = dict(delay_ms=delay_ms, low_water=d + overlap, rows=horizon_rows)
    if mode == "naive":
        return sim_executor_config(**common)
    if mode == "ensemble":
        return sim_executor_config(**common, blend=blend)
    if mode == "prefix":
        return sim_executor_config(**common, prefix="soft")
    raise ValueError(f"unknown mode {mode!r}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="service/default_bundle")
    ap.add_argument("--task", default="lift")
    ap.add_argument("--robot", default="Panda")
    ap.add_argument("--delays", type=float, nargs="+", default=[0, 100, 200, 400], help="injected delays (ms)")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed-start", type=int, default=800_000, help="held-out seeds (default 800000)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--overlap", type=int, default=3,
                    help="asynchronous modes: actions of the previous chunk still queued when the next arrives")
    ap.add_argument("--blend", type=float, default=0.1, help="temporal-ensembling decay M of the ensemble mode")
    ap.add_argument("--noise-stream", type=int, default=1,
                    help="every chunk's initial noise from this stream (a function of seed and tick), so the modes "
                    "differ by how they execute only (clients.policy.noise_stream)")
    ap.add_argument("--out", default="runs/realtime")
    args = ap.parse_args(argv)

    from service.bundle import read_manifest

    manifest, _ = read_manifest(Path(args.bundle))
    if not manifest.supports_prefix and "prefix" in args.modes:
        print(f"note: {args.bundle} has no prefix-conditioned sampler; the prefix mode falls back to plain requests")
    horizon_rows = manifest.horizon - (manifest.n_obs_steps - 1)
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "realtime.json"
    cells = json.loads(results_path.read_text()) if results_path.exists() else {}
    load0 = os.getloadavg()
    for delay in args.delays:
        for mode in args.modes:
            key = f"{mode}@{delay:g}"
            settings = {"bundle": args.bundle, "task": args.task, "robot": args.robot, "seed_start": args.seed_start,
                        "overlap": args.overlap, "blend": args.blend, "noise_stream": args.noise_stream}
            if key in cells and cells[key]["episodes"] == args.episodes and cells[key]["settings"] == settings:
                continue  # resumable: a finished cell is kept
            t0 = time.time()
            res = run_episodes(partial(_factory, args.bundle), args.task, args.robot, seeds, workers=args.workers,
                               config=mode_config(mode, delay, args.blend, horizon_rows, args.overlap),
                               progress=True,
                               noise=args.noise_stream)
            s = res.summary()
            ex = s["executor"]
            cells[key] = {
                "mode": mode, "delay_ms": delay, "settings": settings, "episodes": s["episodes"],
                "successes": s["successes"], "ci95": s["ci95"], "mean_time_s": s["mean_time_s"],
                "boundary_jump_mm": 1e3 * (ex["boundary_jump_m_mean"] or 0.0), "jerk": ex["jerk_mean"],
                "step_mm": 1e3 * (ex["step_m_mean"] or 0.0),
                "underruns": ex["underruns"], "chunks": ex["chunks"], "prefix_requests": ex["prefix_requests"],
                "wall_s": round(time.time() - t0, 1),
            }
            tmp = results_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(cells, indent=1))
            tmp.replace(results_path)
    load1 = os.getloadavg()
    print(f"\n{args.task}/{args.robot}, {args.bundle}, seeds {args.seed_start}-{args.seed_start + args.episodes - 1}, "
          f"{CONTROL_FREQ} Hz; load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    print(f"{'delay':>6} {'mode':<9} {'success':>8} {'95% CI':>13} {'time s':>7} {'jump mm':>8} {'step mm':>8} "
          f"{'jerk':>7} {'underruns':>9}")
    for delay in args.delays:
        for mode in args.modes:
            c = cells[f"{mode}@{delay:g}"]
            lo, hi = c["ci95"]
            print(f"{delay:>4g}ms {mode:<9} {c['successes']:>3}/{c['episodes']:<4} [{lo:.2f}, {hi:.2f}] "
                  f"{c['mean_time_s']:>7.2f} {c['boundary_jump_mm']:>8.2f} {c['step_mm']:>8.2f} {c['jerk'] or 0:>7.1f} "
                  f"{c['underruns']:>9}")
    plot(cells, args.delays, args.modes, out / "realtime.png")
    print(f"\nwrote {results_path} and {out / 'realtime.png'}")
    return 0


def plot(cells: dict, delays: list[float], modes: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for mode in modes:
        rows = [cells[f"{mode}@{d:g}"] for d in delays]
        rate = [r["successes"] / max(1, r["episodes"]) for r in rows]
        err = [[p - r["ci95"][0] for p, r in zip(rate, rows)], [r["ci95"][1] - p for p, r in zip(rate, rows)]]
        axes[0].errorbar(delays, rate, yerr=err, marker="o", capsize=3, label=mode)
        axes[1].plot(delays, [r["mean_time_s"] for r in rows], marker="o", label=mode)
        axes[2].plot(delays, [r["boundary_jump_mm"] for r in rows], marker="o", label=mode)
    for ax, title in zip(axes, ("success (95% Wilson)", "mean episode time (s)", "jump at chunk boundaries (mm)")):
        ax.set_xlabel("injected delay (ms)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(0, 1.05)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
