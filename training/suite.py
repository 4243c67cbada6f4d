"""focuspool-suite: the paper's comparison as one resumable command.

A grid of tasks x methods x stages x seeds. For every cell it collects the task's
demonstrations once (``focuspool-collect``), trains (``focuspool-train``), and evaluates
the run's ``best`` checkpoint on the same held-out seeds for every cell
(``focuspool-eval``); then it writes a results table (success with 95% Wilson intervals,
FocusPool's relative gain over the best baseline per task) and a plot.

Each step runs as its own process and leaves a marker only when it finished, so the
suite can be stopped at any point (Ctrl-C, a reboot) and started again with the same
command: finished steps are skipped, an interrupted training continues with
``--resume`` and an interrupted collection with ``--resume``. A failed step is reported
and the suite goes on with the other cells.

Layout under ``--out``::

    data/<task>_<robot>.hdf5
    <task>_<robot>/<method>_<stage>_s<seed>/          a focuspool-train run directory
        train.done.json                               written when training finished
        eval_<seed-start>x<episodes>/summary.json     written when evaluation finished
    results.md, results.json, results.png
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import typing
from dataclasses import dataclass
from pathlib import Path

from clients.cli_support import EXIT_INTERRUPTED, add_debug_flag, run_cli
from clients.stats import wilson_interval
from model.config import PoolingMethod

from .config import arithmetic

METHODS: tuple[str, ...] = typing.get_args(PoolingMethod)
STAGES = ("l1", "l2", "l3", "l4")
# What the paper compares FocusPool against (all other methods are baselines).
PROPOSED = "focuspool"


@dataclass(frozen=True)
class Cell:
    task: str
    robot: str
    method: str
    stage: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.method}_{self.stage}_s{self.seed}"

    @property
    def group(self) -> str:
        return f"{self.task}_{self.robot.lower()}"


def parse_methods(items: list[str], stages: list[str]) -> list[tuple[str, str]]:
    """``focuspool`` crosses with every ``--stages`` entry; ``avgpool:l4`` fixes its stage."""
    out: list[tuple[str, str]] = []
    for item in items:
        method, _, stage = item.partition(":")
        if method not in METHODS:
            raise ValueError(f"--methods: unknown method {method!r}; choose from {', '.join(METHODS)}")
        if stage and stage not in STAGES:
            raise ValueError(f"--methods: unknown stage {stage!r} in {item!r}; choose from {', '.join(STAGES)}")
        for s in ([stage] if stage else stages):
            if (method, s) not in out:
                out.append((method, s))
    return out


def grid(tasks: list[str], robot: str, methods: list[tuple[str, str]], seeds: list[int]) -> list[Cell]:
    return [Cell(t, robot, m, s, seed) for t in tasks for (m, s) in methods for seed in seeds]


def auto_device() -> str:
    try:
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    except ImportError:  # pragma: no cover - training always has torch
        return "cpu"


class Suite:
    def __init__(self, args: argparse.Namespace) -> None:
        self.a = args
        self.out = Path(args.out)
        self.device = auto_device() if args.device == "auto" else args.device
        self.preset = args.preset if args.preset != "auto" else ("paper" if self.device.startswith("cuda") else "cpu")
        self.failures: list[str] = []

    # -------------------------------------------------------------------- paths
    def data_path(self, cell: Cell) -> Path:
        given = dict(kv.split("=", 1) for kv in self.a.data)
        if cell.task in given:
            return Path(given[cell.task])
        return self.out / "data" / f"{cell.group}.hdf5"

    def run_dir(self, cell: Cell) -> Path:
        return self.out / cell.group / cell.name

    def eval_dir(self, cell: Cell) -> Path:
        return self.run_dir(cell) / f"eval_{self.a.eval_seed_start}x{self.a.episodes}"

    # -------------------------------------------------------------------- steps
    def _call(self, what: str, cmd: list[str], log: Path) -> bool:
        log.parent.mkdir(parents=True, exist_ok=True)
        print(f"focuspool-suite: {what}\n  $ {' '.join(cmd)}\n  log: {log}", flush=True)
        t0 = time.monotonic()
        with open(log, "a") as f:
            f.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(cmd)}\n")
            f.flush()
            rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
        dt = time.monotonic() - t0
        if rc != 0:
            self.failures.append(f"{what}: exit {rc} (log {log})")
            print(f"focuspool-suite: {what} FAILED (exit {rc}) after {dt / 60:.1f} min; see {log}", flush=True)
            return False
        print(f"focuspool-suite: {what} done in {dt / 60:.1f} min", flush=True)
        return True

    def _cli(self, module: str) -> list[str]:
        return [sys.executable, "-m", module]

    def ensure_data(self, cell: Cell) -> bool:
        path = self.data_path(cell)
        if path.is_file():
            return True
        partial = path.with_name(path.name + ".partial")
        cmd = [*self._cli("training.collect"), "--task", cell.task, "--robot", cell.robot,
               "--episodes", str(self.a.demos), "--workers", str(self.a.workers), "--out", str(path)]
        if partial.exists():
            cmd.append("--resume")
        return self._call(f"collect {self.a.demos} {cell.task} demos ({cell.robot})", cmd,
                          self.out / "logs" / f"collect_{cell.group}.log")

    def ensure_trained(self, cell: Cell) -> bool:
        run = self.run_dir(cell)
        done = run / "train.done.json"
        if done.is_file():
            return True
        cmd = [*self._cli("training.train"), "--data", str(self.data_path(cell)), "--out", str(run),
               "--preset", self.preset, "--pooling", cell.method, "--stage", cell.stage,
               "--seed", str(cell.seed), "--device", self.device, "--precision", self.a.precision,
               "--set", f"eval.task={cell.task}",
               "--set", f"eval.robot={cell.robot}", *[x for kv in self.a.set for x in ("--set", kv)]]
        if (run / "latest" / "meta.json").is_file():
            cmd.append("--resume")
        elif run.exists():
            cmd.append("--overwrite")  # a run that died before its first checkpoint holds nothing to keep
        if not self._call(f"train {cell.group}/{cell.name} ({self.preset} preset, {self.device})", cmd,
                          run.parent / f"{cell.name}.train.log"):
            return False
        meta = json.loads((run / "latest" / "meta.json").read_text())
        tmp = done.with_suffix(".partial")
        tmp.write_text(json.dumps({"step": meta.get("step"), "finished": time.time()}))
        tmp.replace(done)
        return True

    def ensure_evaluated(self, cell: Cell) -> bool:
        out = self.eval_dir(cell)
        if (out / "summary.json").is_file():
            return True
        cmd = [*self._cli("training.evaluate"), "--ckpt", str(self.run_dir(cell) / "best"), "--task", cell.task,
               "--robot", cell.robot, "--episodes", str(self.a.episodes), "--workers", str(self.a.workers),
               "--seed-start", str(self.a.eval_seed_start), "--out", str(out), "--no-progress"]
        return self._call(f"evaluate {cell.group}/{cell.name} on seeds {self.a.eval_seed_start}+{self.a.episodes}",
                          cmd, self.run_dir(cell).parent / f"{cell.name}.eval.log")

    # -------------------------------------------------------------------- main
    def run(self, cells: list[Cell]) -> int:
        self.out.mkdir(parents=True, exist_ok=True)
        print(f"focuspool-suite: {len(cells)} runs, preset {self.preset}, device {self.device}, "
              f"evaluation on seeds {self.a.eval_seed_start}..{self.a.eval_seed_start + self.a.episodes - 1}",
              flush=True)
        for i, cell in enumerate(cells, 1):
            print(f"focuspool-suite: [{i}/{len(cells)}] {cell.group}/{cell.name}", flush=True)
            if self.ensure_data(cell) and self.ensure_trained(cell):
                self.ensure_evaluated(cell)
            write_results(self.out, cells, self.eval_dir)
        write_results(self.out, cells, self.eval_dir, plot=True)
        for f in self.failures:
            print(f"focuspool-suite: failed: {f}", file=sys.stderr)
        print(f"focuspool-suite: results in {self.out / 'results.md'}", flush=True)
        return 1 if self.failures else 0


# ------------------------------------------------------------------------ results


def collect_rows(cells: list[Cell], eval_dir) -> list[dict]:
    rows = []
    for c in cells:
        f = eval_dir(c) / "summary.json"
        row = {"task": c.task, "robot": c.robot, "method": c.method, "stage": c.stage, "seed": c.seed}
        meta = f.parent.parent / "latest" / "meta.json"
        if meta.is_file():
            tc = json.loads(meta.read_text()).get("train_config", {})
            device_type = str(tc.get("device", "cpu")).split(":")[0]
            row["arithmetic"] = arithmetic(tc.get("precision", "auto"), device_type)
        if f.is_file():
            s = json.loads(f.read_text())
            row.update(episodes=int(s["episodes"]), successes=int(s["successes"]),
                       mean_steps_success=s.get("mean_steps_success"))
        rows.append(row)
    return rows


def summarise(rows: list[dict]) -> dict:
    """Per (task, method, stage): successes pooled over seeds with a Wilson interval; per
    task: FocusPool's best stage against the best baseline, and the relative gain."""
    cells: dict[tuple, dict] = {}
    for r in rows:
        if "episodes" not in r:
            continue
        key = (r["task"], r["method"], r["stage"])
        agg = cells.setdefault(key, {"task": r["task"], "method": r["method"], "stage": r["stage"],
                                     "episodes": 0, "successes": 0, "seeds": []})
        agg["episodes"] += r["episodes"]
        agg["successes"] += r["successes"]
        agg["seeds"].append(r["seed"])
    for agg in cells.values():
        agg["rate"] = agg["successes"] / agg["episodes"]
        agg["ci95"] = list(wilson_interval(agg["successes"], agg["episodes"]))
    tasks = {}
    for task in sorted({k[0] for k in cells}):
        mine = [v for k, v in cells.items() if k[0] == task and k[1] == PROPOSED]
        base = [v for k, v in cells.items() if k[0] == task and k[1] != PROPOSED]
        entry: dict = {}
        if mine:
            entry["focuspool"] = max(mine, key=lambda v: v["rate"])
        if base:
            entry["best_baseline"] = max(base, key=lambda v: v["rate"])
        if mine and base and entry["best_baseline"]["rate"] > 0:
            entry["relative_gain"] = entry["focuspool"]["rate"] / entry["best_baseline"]["rate"] - 1
        tasks[task] = entry
    return {"cells": sorted(cells.values(), key=lambda v: (v["task"], v["method"], v["stage"])), "tasks": tasks}


def _pct(v: float) -> str:
    return f"{100 * v:.1f}%"


def render_markdown(summary: dict, rows: list[dict]) -> str:
    lines = ["# focuspool-suite results", "",
             "Success over the held-out evaluation seeds, pooled over training seeds; 95% Wilson intervals.", "",
             "| task | method | stage | seeds | success | 95% CI |", "|---|---|---|---|---|---|"]
    for c in summary["cells"]:
        lines.append(f"| {c['task']} | {c['method']} | {c['stage']} | {len(c['seeds'])} | "
                     f"{c['successes']}/{c['episodes']} = {_pct(c['rate'])} | "
                     f"{_pct(c['ci95'][0])}-{_pct(c['ci95'][1])} |")
    lines += ["", "| task | FocusPool (best stage) | best baseline | relative gain |", "|---|---|---|---|"]
    for task, e in summary["tasks"].items():
        fp, bb = e.get("focuspool"), e.get("best_baseline")
        fp_s = f"{_pct(fp['rate'])} ({fp['stage']})" if fp else "-"
        bb_s = f"{_pct(bb['rate'])} ({bb['method']} {bb['stage']})" if bb else "-"
        gain = f"{100 * e['relative_gain']:+.0f}%" if "relative_gain" in e else "-"
        lines.append(f"| {task} | {fp_s} | {bb_s} | {gain} |")
    arithmetic = sorted({r["arithmetic"] for r in rows if "arithmetic" in r})
    if len(arithmetic) > 1:
        mixed = ", ".join(f"{r['task']}/{r['method']}_{r['stage']}_s{r['seed']}: {r['arithmetic']}"
                          for r in rows if "arithmetic" in r)
        lines += ["", f"**Training arithmetic differs between these runs** ({mixed}): not one comparison."]
    elif arithmetic:
        lines += ["", f"Training arithmetic: {arithmetic[0]} in every run."]
    pending = sorted(f"{r['task']}/{r['method']}_{r['stage']}_s{r['seed']}" for r in rows if "episodes" not in r)
    if pending:
        lines += ["", f"Not evaluated yet: {', '.join(pending)}."]
    return "\n".join(lines) + "\n"


def write_results(out: Path, cells: list[Cell], eval_dir, plot: bool = False) -> dict:
    rows = collect_rows(cells, eval_dir)
    summary = summarise(rows)
    for name, text in (("results.json", json.dumps({"rows": rows, **summary}, indent=1)),
                       ("results.md", render_markdown(summary, rows))):
        tmp = out / (name + ".partial")
        tmp.write_text(text)
        tmp.replace(out / name)
    if plot and summary["cells"]:
        plot_results(summary, out / "results.png")
    return summary


def plot_results(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = summary["cells"]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.6 * len(cells) + 1.5), 3.2))
    xs = range(len(cells))
    rates = [c["rate"] for c in cells]
    err = [[c["rate"] - c["ci95"][0] for c in cells], [c["ci95"][1] - c["rate"] for c in cells]]
    colours = ["tab:red" if c["method"] == PROPOSED else "tab:grey" for c in cells]
    ax.bar(xs, rates, yerr=err, color=colours, capsize=3)
    ax.set_xticks(list(xs), [f"{c['task']}\n{c['method']}\n{c['stage']}" for c in cells], fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (95% Wilson CI)")
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".partial.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="focuspool-suite",
        description="Run a grid of tasks x methods x stages x seeds (collect, train, evaluate on the same "
                    "held-out seeds) and write a results table. Resumable: run the same command again.",
        epilog="Example (the paper's Stack comparison on this machine): focuspool-suite --tasks stack "
               "--methods focuspool:l2 avgpool:l4 spatial_softmax:l4 --out runs/suite")
    add = p.add_argument
    add("--tasks", nargs="+", default=["lift"], help="tasks (lift, stack, pickplacecan, square, stack_three)")
    add("--robot", default="Panda", help="robot for every task (default Panda)")
    add("--methods", nargs="+", default=["focuspool", "avgpool"],
        help=f"methods ({', '.join(METHODS)}); METHOD:STAGE fixes the stage, a bare METHOD crosses with --stages")
    add("--stages", nargs="+", default=["l2"], choices=STAGES, help="stages for bare --methods entries")
    add("--seeds", nargs="+", type=int, default=[0], help="training seeds")
    add("--demos", type=int, default=100, help="scripted demos to collect per task when no file is given")
    add("--data", nargs="*", default=[], metavar="TASK=FILE", help="use an existing demo file for a task")
    add("--preset", default="auto", choices=("auto", "paper", "cpu", "smoke"),
        help="training preset; auto: paper on a GPU, cpu otherwise")
    add("--device", default="auto", help="auto (cuda when present, else cpu), cpu, cuda or cuda:N")
    add("--precision", default="auto", choices=("auto", "float32", "bfloat16"),
        help="training arithmetic for new runs (auto: bfloat16 autocast on CUDA, float32 on the CPU); resuming "
             "a run in another is refused, and results.md says when its runs differ")
    add("--set", nargs="*", default=[], metavar="KEY=VALUE", help="extra training overrides for every run")
    add("--episodes", type=int, default=50, help="evaluation episodes per run (default 50)")
    add("--eval-seed-start", type=int, default=200000, help="first held-out evaluation seed (default 200000)")
    add("--workers", type=int, default=2, help="parallel simulator processes for collection and evaluation")
    add("--out", default="runs/suite", help="suite directory (default runs/suite)")
    add("--dry-run", action="store_true", help="print the grid and what is done, run nothing")
    add_debug_flag(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        for kv in args.data:
            if "=" not in kv:
                raise ValueError(f"--data: {kv!r} is not TASK=FILE")
        if args.episodes < 1 or args.demos < 1:
            raise ValueError("--episodes and --demos must be at least 1")
        cells = grid([t.lower() for t in args.tasks], args.robot, parse_methods(args.methods, args.stages), args.seeds)
    except ValueError as exc:
        print(f"focuspool-suite: error: {exc}", file=sys.stderr)
        return 2
    return run_cli("focuspool-suite", lambda: _main(args, cells), args.debug)


def _main(args: argparse.Namespace, cells: list[Cell]) -> int:
    suite = Suite(args)
    if args.dry_run:
        for c in cells:
            state = ("evaluated" if (suite.eval_dir(c) / "summary.json").is_file() else
                     "trained" if (suite.run_dir(c) / "train.done.json").is_file() else
                     "partly trained" if (suite.run_dir(c) / "latest").exists() else "to do")
            print(f"{c.group}/{c.name}: {state}")
        return 0
    try:
        return suite.run(cells)
    except KeyboardInterrupt:
        print("focuspool-suite: interrupted; run the same command again to continue", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
