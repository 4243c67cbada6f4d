"""Training throughput: samples per second and the share of step time spent waiting
for data, for the `cpu` and `paper` presets, through the real Trainer and DataLoader.

    .venv/bin/python benchmarks/train_throughput.py                       # synthetic demo file
    .venv/bin/python benchmarks/train_throughput.py --data data/lift_panda.hdf5 --steps 30

The first `--skip` logged steps (warm-up, worker start) are left out of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from training.config import build_config  # noqa: E402
from training.data.synthetic import write_synthetic_file  # noqa: E402
from training.train import Trainer  # noqa: E402


def measure(preset: str, data: str, out: Path, steps: int, skip: int, workers: int) -> dict:
    cfg = build_config(preset, overrides=[{
        "data": data, "out": str(out), "max_steps": steps, "log_every_steps": 1, "num_workers": workers,
        "checkpoint_every_steps": 10**9, "progress": False, "eval": {"every_epochs": 0},
    }])
    trainer = Trainer(cfg)
    trainer.fit()
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if "samples_per_s" in r][skip:]
    return {
        "preset": preset,
        "batch": cfg.batch_size,
        "unet": list(cfg.policy.head.down_dims),
        "steps": len(rows),
        "samples_per_s": float(np.median([r["samples_per_s"] for r in rows])),
        "data_wait": float(np.mean([r["data_wait_frac"] for r in rows])),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="demo file (default: a synthetic one, 20 demos x 150 frames)")
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--steps", type=int, default=12, help="optimiser steps per preset")
    ap.add_argument("--paper-steps", type=int, default=4, help="steps for the paper preset (~30 s each on 2 cores)")
    ap.add_argument("--skip", type=int, default=2, help="warm-up steps left out")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers")
    args = ap.parse_args()
    results = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = str(Path(tmp) / "synthetic.hdf5")
            write_synthetic_file(data, n_demos=20, length=150)
        for preset in args.presets:
            steps = args.paper_steps if preset == "paper" else args.steps
            results.append(measure(preset, data, Path(tmp) / preset, steps + args.skip, args.skip, args.workers))
    print(f"\n{'preset':<7} {'batch':>5} {'unet':<18} {'steps':>5} {'samples/s':>10} {'data wait':>10}")
    for r in results:
        print(f"{r['preset']:<7} {r['batch']:>5} {str(r['unet']):<18} {r['steps']:>5} {r['samples_per_s']:>10.1f} "
              f"{100 * r['data_wait']:>9.1f}%")
    worst = max(r["data_wait"] for r in results)
    print(f"\ndata-wait target (< 10% of step time): {'MET' if worst < 0.10 else 'NOT MET'} (worst {100 * worst:.1f}%)")
    print(f"load average {load0[0]:.2f} before, {os.getloadavg()[0]:.2f} after")
    return 0


if __name__ == "__main__":
    sys.exit(main())
