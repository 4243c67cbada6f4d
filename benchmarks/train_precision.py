"""One training step (forward, backward, optimiser) in float32 and under bfloat16 autocast
on the CPU, for a method and stage, on the same batch, in the same process.

    .venv/bin/python benchmarks/train_precision.py --data runs/suite/data/stack_panda.hdf5 \\
        --method focuspool --stage l2
    .venv/bin/python benchmarks/train_precision.py --data ... --precisions float32   # one of the two

Training runs float32 on the CPU unless ``precision: bfloat16`` is set (bfloat16 autocast
is the default on CUDA). This measures what autocast buys on a CPU with bf16 matrix units
(AMX on Sapphire Rapids and later). The timed step is the model's forward and backward
and the optimiser step; the scheduler and the EMA update (a few percent of a training
step, in float32 either way) are left out. The two precisions alternate, twice each, so
drift in the machine's load shows up as a difference between the two rounds.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import tempfile
import time

import torch
from torch.utils.data import DataLoader

from training.config import build_config
from training.data.synthetic import write_synthetic_file
from training.determinism import SeededWindows
from training.provenance import cpu_description
from training.train import Trainer, _to_device


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="demo file (default: a synthetic one)")
    ap.add_argument("--method", default="focuspool")
    ap.add_argument("--stage", default="l2")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--steps", type=int, default=6, help="timed steps per round, at least 2 (the first is left out)")
    ap.add_argument("--precisions", nargs="+", choices=("float32", "bfloat16"), default=["float32", "bfloat16"],
                    help="which to time (default both; float32 alone on a CPU without bf16 units)")
    args = ap.parse_args()
    if args.steps < 2:
        ap.error("--steps must be at least 2 (the first step of each round is warm-up)")
    with tempfile.TemporaryDirectory(prefix="focuspool-precision-") as tmp:
        return measure(args, tmp)


def measure(args: argparse.Namespace, tmp: str) -> int:
    data = args.data
    if data is None:
        data = f"{tmp}/synthetic.hdf5"
        write_synthetic_file(data, n_demos=10, length=120)
    cfg = build_config(args.preset, overrides=[{
        "data": data, "out": f"{tmp}/run", "progress": False, "eval": {"every_epochs": 0},
        "policy": {"encoder": {"stage": args.stage, "pooling": {"method": args.method}}}}])
    trainer = Trainer(cfg)  # it reports its own (float32) arithmetic; this script switches per round
    loader = DataLoader(SeededWindows(trainer.dataset, cfg.seed), batch_size=cfg.batch_size,
                        sampler=trainer.order, drop_last=True)
    batch = _to_device(next(iter(loader)), trainer.device)
    modes = {"float32": contextlib.nullcontext, "bfloat16": lambda: torch.autocast("cpu", dtype=torch.bfloat16)}
    modes = {k: v for k, v in modes.items() if k in args.precisions}
    print(f"{args.method}-{args.stage}, {args.preset} preset, batch {cfg.batch_size}, "
          f"{torch.get_num_threads()} threads, CPU: {cpu_description()}")
    for rnd in (1, 2):
        for name, ctx in modes.items():
            times = []
            for _ in range(args.steps):
                t = time.perf_counter()
                with ctx():
                    losses = trainer.model(batch, prior_weight=0.0)
                trainer.optimizer.zero_grad(set_to_none=True)
                losses["loss"].backward()
                trainer.optimizer.step()
                times.append(time.perf_counter() - t)
            print(f"round {rnd}  {name:<9} median step {statistics.median(times[1:]):.3f} s  "
                  f"(loss {losses['loss'].item():.4f}; load average {os.getloadavg()[0]:.2f})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
