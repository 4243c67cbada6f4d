"""Training throughput, two measurements.

Presets (the default): samples per second and the share of step time spent waiting for
data, for the `cpu` and `paper` presets, through the real Trainer and DataLoader.

    .venv/bin/python benchmarks/train_throughput.py                       # synthetic demo file
    .venv/bin/python benchmarks/train_throughput.py --data data/lift_panda.hdf5 --steps 30

The first `--skip` logged steps (warm-up, worker start) are left out of the figures.

Speed-up (`--speedup`): one `cpu`-preset training step (forward, backward, optimiser, on
one batch) with the optimised FocusPool against the reference implementation it replaced
(`model/reference.py`) in float32, in the same process, alternating over two rounds, for
each method at L1, L2 and L4. The optimised step runs in the arithmetic `--precision`
names: `auto` (the default) is `bfloat16_encoder` (the vision encoder under bfloat16
autocast, the head in float32) on a CPU with bf16 units (AVX512_BF16, AMX) and float32
elsewhere; the float32 optimised step is timed beside it, so the line shows what the
same-numerics reordering gives alone. Methods without an optimised pooling path have
their float32 step as the reference. One line per row:

    train speed-up: method=focuspool stage=l2 x=1.95 (bfloat16_encoder 0.61 s; float32 0.94 s, x1.27; reference 1.19 s;
        rounds 1.95, 1.93; convolutions 67% of the step, ceiling x2.90)

The ceiling is the reference step's time over the optimised step's convolution seconds
(its best time times the convolutions' share of two profiled steps): what the row could
reach if everything but the convolutions took no time, with the convolutions' work (images,
shapes, layout) as it is. A target above it needs faster convolutions (bf16 units, or
another convolution library) or fewer of them, not a faster pooling.

    .venv/bin/python benchmarks/train_throughput.py --speedup --quick     # under 10 min on 2 cores
    .venv/bin/python benchmarks/train_throughput.py --speedup --methods focuspool afa avgpool --steps 5
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from clients.files import write_json_atomic
from model.reference import reference_pooling
from training.config import build_config
from training.data.synthetic import write_synthetic_file
from training.determinism import SeededWindows
from training.provenance import bf16_units, code_version, cpu_description
from training.train import Trainer, _to_device

SPEEDUP_METHODS = ("focuspool", "afa", "avgpool", "spatial_softmax", "rcp")
SPEEDUP_STAGES = ("l1", "l2", "l4")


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


def optimiser_step(trainer: Trainer, batch: dict) -> None:
    """One training step on ``batch``: forward, backward, AdamW (no data loading)."""
    losses = trainer.model(batch, prior_weight=0.0)
    trainer.optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    trainer.optimizer.step()


def step_seconds(trainer: Trainer, batch: dict, steps: int) -> float:
    """Median time of one optimiser step on ``batch`` over ``steps`` steps, the first
    left out as warm-up."""
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        optimiser_step(trainer, batch)
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def convolution_share(trainer: Trainer, batch: dict, steps: int = 2) -> float:
    """The share of an optimiser step on ``batch`` spent in convolutions (forward and
    backward), from torch.profiler's self time of the aten convolution ops over ``steps``
    profiled steps against their wall time.

    A share, not seconds: on a shared machine one profiled step can take twice another,
    and the share moves much less. Times the best step's seconds, it estimates the
    convolutions' part of that step; the reference step over that is the most any change
    that leaves the convolutions as they are could give, the ceiling printed beside each row."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        for _ in range(steps):
            optimiser_step(trainer, batch)
        wall = time.perf_counter() - start
    # Self time, so the wrappers (aten::convolution -> aten::_convolution -> the kernel)
    # are not counted twice; the names cover oneDNN's, the slow path's and conv1d's.
    # Layout copies inside a convolution are filed under aten::copy_ and the like, so the
    # share errs low and the ceiling high: still a bound, a loose one.
    conv = sum(e.self_cpu_time_total for e in prof.key_averages()
               if e.key.startswith("aten::") and "conv" in e.key and "convert" not in e.key) / 1e6
    if conv <= 0:
        raise RuntimeError("the profiled step ran no convolution: no ceiling to report")
    return conv / wall


def speedup_row(method: str, stage: str, data: str, out: Path, steps: int, precision: str) -> dict:
    """The optimised step (in ``precision``, and in float32) against the float32 reference
    step for a method and stage, alternating over two rounds."""
    cfg = build_config("cpu", overrides=[{
        "data": data, "out": str(out), "progress": False, "eval": {"every_epochs": 0},
        "policy": {"encoder": {"stage": stage, "pooling": {"method": method}}}}])
    trainer = Trainer(cfg)
    loader = DataLoader(SeededWindows(trainer.dataset, cfg.seed), batch_size=cfg.batch_size,
                        sampler=trainer.order, drop_last=True)
    batch = _to_device(next(iter(loader)), trainer.device)
    fast, fp32, ref = [], [], []
    for _ in range(2):
        if precision == "bfloat16_encoder":
            trainer.policy.encoder_autocast = torch.bfloat16
            fast.append(step_seconds(trainer, batch, steps))
            trainer.policy.encoder_autocast = None
        fp32.append(step_seconds(trainer, batch, steps))
        with reference_pooling(trainer.model) if method in ("focuspool", "afa") else contextlib.nullcontext():
            ref.append(step_seconds(trainer, batch, steps))
    fast = fast or fp32
    try:
        if precision == "bfloat16_encoder":
            trainer.policy.encoder_autocast = torch.bfloat16
        share = convolution_share(trainer, batch)
    finally:
        trainer.policy.encoder_autocast = None
    return {"method": method, "stage": stage, "precision": precision, "optimised_s": min(fast),
            "float32_s": min(fp32), "reference_s": min(ref), "rounds": [r / f for f, r in zip(fast, ref)],
            "x": min(ref) / min(fast), "x_float32": min(ref) / min(fp32),
            "convolution_share": share, "ceiling_x": min(ref) / (share * min(fast))}


def speedup(args: argparse.Namespace) -> int:
    methods = args.methods or (("focuspool", "avgpool") if args.quick else SPEEDUP_METHODS)
    steps = args.steps if args.steps is not None else (3 if args.quick else 5)
    if steps < 2:
        raise SystemExit("--steps must be at least 2 with --speedup (the first step of each round is warm-up)")
    precision = args.precision
    if precision == "auto":
        precision = "bfloat16_encoder" if bf16_units() else "float32"
    load0 = os.getloadavg()
    units = ", ".join(bf16_units()) or "none: bfloat16 would be emulated"
    print(f"CPU: {cpu_description()}; bf16 units: {units}; {torch.get_num_threads()} threads; cpu preset; "
          f"optimised step in {precision}, reference in float32; {steps} steps a round (the first left out), "
          f"two rounds; load average {load0[0]:.2f}", flush=True)
    rows = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="focuspool-speedup-") as tmp:
        data = args.data or str(Path(tmp) / "synthetic.hdf5")
        if args.data is None:
            write_synthetic_file(data, n_demos=8, length=100)
        for method in methods:
            for stage in args.stages:
                row = speedup_row(method, stage, data, Path(tmp) / f"{method}_{stage}", steps, precision)
                rows.append(row)
                fp32 = (f"; float32 {row['float32_s']:.2f} s, x{row['x_float32']:.2f}"
                        if precision != "float32" else "")
                print(f"train speed-up: method={method} stage={stage} x={row['x']:.2f} ({precision} "
                      f"{row['optimised_s']:.2f} s{fp32}; reference {row['reference_s']:.2f} s; rounds "
                      f"{', '.join(f'{r:.2f}' for r in row['rounds'])}; convolutions "
                      f"{100 * row['convolution_share']:.0f}% of the step, ceiling x{row['ceiling_x']:.2f})",
                      flush=True)
    load1 = os.getloadavg()
    print(f"load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    if args.json:
        record = {"command": " ".join(["python", "benchmarks/train_throughput.py", *sys.argv[1:]]),
                  "cpu": cpu_description(), "bf16_units": list(bf16_units()), "threads": torch.get_num_threads(),
                  "code": code_version(), "precision": precision, "steps_a_round": steps,
                  "load_before": round(load0[0], 2), "load_after": round(load1[0], 2),
                  "wall_s": round(time.perf_counter() - start), "rows": rows}
        write_json_atomic(Path(args.json), record, indent=1)
        print(f"record: {args.json}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="demo file (default: a synthetic one, 20 demos x 150 frames)")
    ap.add_argument("--speedup", action="store_true", help="the optimised step against the reference implementation")
    ap.add_argument("--quick", action="store_true", help="with --speedup: FocusPool and AvgPool only, 3 steps a round")
    ap.add_argument("--methods", nargs="+", choices=SPEEDUP_METHODS, help="with --speedup: which methods")
    ap.add_argument("--stages", nargs="+", choices=("l1", "l2", "l3", "l4"), default=list(SPEEDUP_STAGES),
                    help="with --speedup: which stages")
    ap.add_argument("--precision", choices=("auto", "float32", "bfloat16_encoder"), default="auto",
                    help="with --speedup: the optimised step's arithmetic (auto: bfloat16_encoder where the CPU has "
                         "bf16 units, else float32)")
    ap.add_argument("--json", metavar="PATH", help="with --speedup: also write the rows, the CPU, the code version "
                                                   "and the load average to this JSON file")
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--steps", type=int, help="optimiser steps per preset (default 12); with --speedup, per round "
                                                 "(default 5, 3 with --quick)")
    ap.add_argument("--paper-steps", type=int, default=4, help="steps for the paper preset (~30 s each on 2 cores)")
    ap.add_argument("--skip", type=int, default=2, help="warm-up steps left out")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers")
    args = ap.parse_args()
    if args.speedup:
        return speedup(args)
    args.steps = 12 if args.steps is None else args.steps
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
