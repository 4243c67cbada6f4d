"""focuspool-suite: the paper's comparison as one resumable command.

A grid of tasks x methods x stages x seeds. For every cell it collects the task's
demonstrations once (``focuspool-collect``), trains (``focuspool-train``), and evaluates
the run's ``best`` checkpoint on the same held-out seeds, with the same sampler noise
stream, for every cell (``focuspool-eval``); then it writes a results table (success with
95% Wilson intervals, FocusPool's relative gain over the best baseline per task with its
95% interval, and the two paired episode by episode with an exact McNemar p-value) and a
plot.

Each step runs as its own process and leaves a marker only when it finished, so the
suite can be stopped at any point (Ctrl-C, a reboot) and started again with the same
command: finished steps are skipped, an interrupted training continues with
``--resume`` and an interrupted collection with ``--resume``. A failed step is reported
and the suite goes on with the other cells.

Layout under ``--out``::

    data/<task>_<robot>.hdf5
    <task>_<robot>/<method>_<stage>_s<seed>/          a focuspool-train run directory
        train.done.json                               written when training finished
        eval_<seed-start>x<episodes>_noise<N>/summary.json   written when evaluation finished
                                                      (no ``_noise<N>``: unseeded noise)
    results.md, results.json, results.png
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import typing
from pathlib import Path
from typing import Any

from clients.cli_support import EXIT_INTERRUPTED, add_debug_flag, run_cli
from clients.files import write_json_atomic
from clients.hashing import sha256_file
from clients.lifetime import die_with_parent
from model.config import PoolingMethod

from . import suite_cells
from .checkpoint import read_meta
from .config import (
    build_config,
    merge_overrides,
    normalised_train_config,
    parse_override,
)
from .suite_results import Cell, checkpoint_meta, config_leaf, progress_note, write_results

METHODS: tuple[str, ...] = typing.get_args(PoolingMethod)
STAGES = ("l1", "l2", "l3", "l4")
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


def data_files(items: list[str]) -> dict[str, str]:
    """``--data TASK=FILE`` entries by task, the task lowercased as ``--tasks`` are."""
    out: dict[str, str] = {}
    for kv in items:
        task, sep, path = kv.partition("=")
        if not sep or not task.strip() or not path:
            raise ValueError(f"--data: {kv!r} is not TASK=FILE")
        out[task.strip().lower()] = path
    return out


def _robot_name(robot: str) -> str:
    """The simulator's spelling of a robot (one row and one directory however it was typed);
    a robot this version does not know is kept as given."""
    from clients.sim.env import canonical_robot  # robosuite: imported only when the suite runs

    try:
        return canonical_robot(robot)
    except ValueError:
        return robot


def discover_cells(out: Path) -> list[Cell]:
    """The runs under a suite directory, read from their own configs (a directory whose
    config does not name it, a copy say, is left out)."""
    cells = []
    for cfg_file in sorted(out.glob("*/*/config.json")):
        run = cfg_file.parent
        try:
            c = json.loads(cfg_file.read_text())
            enc = c["policy"]["encoder"]
            cell = Cell(str(c["eval"]["task"]), _robot_name(str(c["eval"]["robot"])), str(enc["pooling"]["method"]),
                        str(enc["stage"]), int(c["seed"]))
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if cell.group == run.parent.name and cell.name == run.name:
            cells.append(cell)
    return cells


# The exit code of a step that stopped because the suite was asked to stop (its own
# signal handler saved what it had): the suite stops too, instead of going on to the next cell.
STOPPED = -1
# The suite's own outcome when some cells failed and the rest ran (1 is kept for bugs)
EXIT_CELLS_FAILED = 3


def run_step(cmd: list[str], log: Any) -> int:
    """Run one step in its own process group, so that a Ctrl-C at the terminal reaches the
    suite alone; the suite passes each SIGINT/SIGTERM/SIGHUP on once and waits for the step
    to stop (a trainer finishes its step, or an evaluation in progress, and saves; a second
    Ctrl-C makes it stop at once). If the suite itself dies (kill -9), the step gets a
    SIGTERM and stops the same way. Returns the exit code, or ``STOPPED``.

    A process group, not a session: with the kernel's autogroup scheduling a new session is
    a new scheduling group, where ``nice`` no longer yields to the user's other work and a
    step's threads, given one core's share, ran four times slower here."""
    received: list[int] = []
    child: subprocess.Popen | None = None

    def forward(signum: int, _frame: Any) -> None:
        received.append(signum)
        if child is not None:
            try:
                child.send_signal(signal.SIGTERM if signum == signal.SIGHUP else signum)
            except ProcessLookupError:
                pass

    # a signal the suite was started to ignore (SIGHUP under nohup, SIGINT in a shell's
    # background job) stays ignored
    watched = [sig for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP) if signal.getsignal(sig) != signal.SIG_IGN]
    previous = {sig: signal.signal(sig, forward) for sig in watched}
    try:
        child = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                 preexec_fn=_own_group_dying_with_parent)
        if received:  # a signal that came while it started
            child.send_signal(signal.SIGTERM if received[-1] == signal.SIGHUP else received[-1])
        rc = child.wait()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return STOPPED if received else rc


def _own_group_dying_with_parent() -> None:  # runs in the child, between fork and exec
    os.setpgrp()
    die_with_parent(signal.SIGTERM)


_HASHES: dict[tuple[str, int, int], str] = {}


def _data_sha256(path: Path) -> str:
    """A demo file's hash, read once per suite run and file state (they run to gigabytes)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        _HASHES[key] = sha256_file(path)
    return _HASHES[key]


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
        self.cells_dir = None if args.cells is None else Path(args.cells)
        self.records = suite_cells.read_records(self.cells_dir) if self.cells_dir else []
        self.protocol = suite_cells.protocol(args.eval_seed_start, args.episodes, args.noise_stream)
        self._step_s: float | None = None  # wall time of the last step run (the record's evaluation time)

    # -------------------------------------------------------------------- paths
    def data_path(self, cell: Cell) -> Path:
        given = data_files(self.a.data)
        if cell.task in given:
            return Path(given[cell.task])
        return self.out / "data" / f"{cell.group}.hdf5"

    def run_dir(self, cell: Cell) -> Path:
        return self.out / cell.group / cell.name

    def reported(self, cells: list[Cell]) -> list[Cell]:
        """This command's cells and every other run under ``--out`` evaluated the same way
        (same seeds, episodes and noise), so that a second grid into the same directory
        (the Lift sweep after Stack) adds to the table instead of replacing it."""
        mine = {self.run_dir(c) for c in cells}
        others = [c for c in discover_cells(self.out)
                  if self.run_dir(c) not in mine and (self.eval_dir(c) / "summary.json").is_file()]
        return [*cells, *others]

    def eval_dir(self, cell: Cell) -> Path:
        noise = "" if self.a.noise_stream is None else f"_noise{self.a.noise_stream}"
        return self.run_dir(cell) / f"eval_{self.a.eval_seed_start}x{self.a.episodes}{noise}"

    # -------------------------------------------------------------------- steps
    def _call(self, what: str, cmd: list[str], log: Path) -> bool:
        log.parent.mkdir(parents=True, exist_ok=True)
        print(f"focuspool-suite: {what}\n  $ {' '.join(cmd)}\n  log: {log}", flush=True)
        t0 = time.monotonic()
        with open(log, "a") as f:
            f.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(cmd)}\n")
            f.flush()
            rc = run_step(cmd, f)
        dt = self._step_s = time.monotonic() - t0
        if rc == STOPPED:
            raise KeyboardInterrupt  # the step stopped as asked and saved what it had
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
        if checkpoint_meta(run / "latest") is not None:
            cmd.append("--resume")
        elif run.exists():
            cmd.append("--overwrite")  # a run that died before its first checkpoint holds nothing to keep
        if not self._call(f"train {cell.group}/{cell.name} ({self.preset} preset, {self.device})", cmd,
                          run.parent / f"{cell.name}.train.log"):
            return False
        meta = read_meta(run / "latest")
        write_json_atomic(done, {"step": meta.get("step"), "finished": time.time()})
        return True

    def check_recipe(self, cell: Cell) -> None:
        """A finished run is kept as it is; say so when it was trained otherwise than this
        command asks (another preset, precision or ``--set`` value, or other data)."""
        meta = checkpoint_meta(self.run_dir(cell) / "latest")
        if meta is None:
            return
        stored = normalised_train_config(meta.get("train_config", {}))
        asked: list[tuple[str, Any, Any]] = [("preset", stored.get("preset"), self.preset)]
        if self.a.precision != "auto" or stored.get("precision", "auto") != "auto":
            asked.append(("precision", stored.get("precision", "auto"), self.a.precision))
        for kv in self.a.set:
            key = kv.split("=", 1)[0].strip()
            # as the config reads it (YAML "1e-4" is a string until the model makes it 0.0001)
            wanted = config_leaf(normalised_train_config(merge_overrides(stored, [parse_override(kv)])), key)
            asked.append((key, config_leaf(stored, key), wanted))
        differ = [f"{k} {old!r} (asked: {new!r})" for k, old, new in asked if old != new]
        data = self.data_path(cell)
        if data.is_file() and meta.get("dataset_sha256") not in (None, _data_sha256(data)):
            differ.append(f"data: not {data} as it is now (sha256 differs)")
        if differ:
            print(f"focuspool-suite: warning: {cell.group}/{cell.name} was trained with {'; '.join(differ)}; it is "
                  "kept as it is (delete its directory to train it again)", file=sys.stderr, flush=True)

    def ensure_evaluated(self, cell: Cell) -> bool:
        self._step_s = None  # the evaluation's own wall time, or unknown where it ran before
        out = self.eval_dir(cell)
        if (out / "summary.json").is_file():
            done = json.loads((out / "summary.json").read_text()).get("step")
            best = (checkpoint_meta(self.run_dir(cell) / "best") or {}).get("step")
            if done is None or best is None or done == best:
                return True
            # the run trained on after it was evaluated: keep that figure aside, measure this one
            out.rename(out.with_name(f"{out.name}.of-step-{done}.{int(time.time())}"))
            print(f"focuspool-suite: {cell.group}/{cell.name}: its evaluation was of step {done}, `best` is now "
                  f"step {best}: evaluating again", flush=True)
        clash = self.selection_overlap(cell)
        if clash:
            self.failures.append(f"evaluate {cell.group}/{cell.name}: {clash}")
            print(f"focuspool-suite: evaluate {cell.group}/{cell.name} refused: {clash}", file=sys.stderr, flush=True)
            return False
        cmd = [*self._cli("training.evaluate"), "--ckpt", str(self.run_dir(cell) / "best"), "--task", cell.task,
               "--robot", cell.robot, "--episodes", str(self.a.episodes), "--workers", str(self.a.workers),
               "--seed-start", str(self.a.eval_seed_start), "--out", str(out), "--no-progress"]
        if self.a.noise_stream is not None:
            cmd += ["--noise-stream", str(self.a.noise_stream)]
        return self._call(f"evaluate {cell.group}/{cell.name} on seeds {self.a.eval_seed_start}+{self.a.episodes}",
                          cmd, self.run_dir(cell).parent / f"{cell.name}.eval.log")

    def committed(self, cell: Cell) -> dict | None:
        return suite_cells.committed(self.records, cell, self.protocol)

    def commit_cell(self, cell: Cell) -> None:
        """The evaluated cell into the repository's records (and, with --commit, into git)."""
        if self.cells_dir is None:
            return
        summary = json.loads((self.eval_dir(cell) / "summary.json").read_text())
        record = suite_cells.build_record(cell, self.run_dir(cell), summary, self.protocol, self._step_s)
        path = suite_cells.write_record(self.cells_dir, record)
        self.records = [r for r in self.records if not suite_cells.same_cell(r, cell)
                        or not suite_cells.same_protocol(r, self.protocol)] + [record]
        print(f"focuspool-suite: {cell.group}/{cell.name}: {record['successes']}/{record['episodes']} recorded in "
              f"{path}", flush=True)
        if self.a.commit:
            error = suite_cells.git_commit_record(
                path, f"suite: {cell.task} {cell.method}-{cell.stage} (seed {cell.seed}): "
                      f"{record['successes']}/{record['episodes']} on held-out seeds")
            if error:
                self.failures.append(f"git commit {path}: {error}")
                print(f"focuspool-suite: could not commit {path}: {error}", file=sys.stderr, flush=True)

    def results(self, cells: list[Cell], plot: bool = False) -> dict:
        """The table of this grid's runs and of every committed cell evaluated alike; a
        committed cell's record stands in for its run."""
        rows = [suite_cells.row(r) for r in self.records if suite_cells.same_protocol(r, self.protocol)]
        mine = [c for c in self.reported(cells) if self.committed(c) is None]
        return write_results(self.out, mine, self.eval_dir, plot=plot, committed_rows=rows)

    def selection_overlap(self, cell: Cell) -> str | None:
        """Held-out seeds that the run's own in-training evaluation (which picks ``best``)
        also used would make the held-out figure a selected one."""
        meta = checkpoint_meta(self.run_dir(cell) / "latest")
        return self._overlap(normalised_train_config((meta or {}).get("train_config", {})).get("eval", {}))

    def check_plan(self) -> None:
        """What can be known before hours of training: the runs this command would train
        must not pick `best` on the held-out seeds."""
        cfg = build_config(self.preset, overrides=[parse_override(kv) for kv in self.a.set])
        clash = self._overlap(cfg.eval.model_dump(mode="json"))
        if clash:
            raise ValueError(f"--set: {clash}")

    def _overlap(self, ev: dict) -> str | None:
        if not ev or not ev.get("every_epochs"):
            return None
        lo, hi = int(ev["seed_start"]), int(ev["seed_start"]) + int(ev["episodes"])
        a, b = self.a.eval_seed_start, self.a.eval_seed_start + self.a.episodes
        if lo < b and a < hi:
            return (f"the held-out seeds {a}..{b - 1} overlap the seeds {lo}..{hi - 1} that pick `best` in "
                    "training; choose another --eval-seed-start or eval.seed_start")
        return None

    # -------------------------------------------------------------------- main
    def run(self, cells: list[Cell]) -> int:
        self.check_plan()
        self.out.mkdir(parents=True, exist_ok=True)
        noise = "unseeded" if self.a.noise_stream is None else f"noise stream {self.a.noise_stream}"
        print(f"focuspool-suite: {len(cells)} runs, preset {self.preset}, device {self.device}, "
              f"evaluation on seeds {self.a.eval_seed_start}..{self.a.eval_seed_start + self.a.episodes - 1} "
              f"({noise})", flush=True)
        for i, cell in enumerate(cells, 1):
            print(f"focuspool-suite: [{i}/{len(cells)}] {cell.group}/{cell.name}", flush=True)
            if self.committed(cell) is not None:
                name = suite_cells.record_name(cell)
                print(f"focuspool-suite: committed in {self.cells_dir / name}: skipped", flush=True)
                continue
            if (self.run_dir(cell) / "train.done.json").is_file():
                self.check_recipe(cell)
            if self.ensure_data(cell) and self.ensure_trained(cell) and self.ensure_evaluated(cell):
                self.commit_cell(cell)
            self.results(cells)
        self.results(cells, plot=True)
        for f in self.failures:
            print(f"focuspool-suite: failed: {f}", file=sys.stderr)
        print(f"focuspool-suite: results in {self.out / 'results.md'}", flush=True)
        return EXIT_CELLS_FAILED if self.failures else 0


# ------------------------------------------------------------------------ results


def _noise_stream(text: str) -> int | None:
    if text.lower() == "none":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a stream number nor 'none'") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is negative; streams are numbered from 0")
    return value


def _cells_dir(text: str) -> str | None:
    return None if text.lower() == "none" else text


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="focuspool-suite",
        description="Run a grid of tasks x methods x stages x seeds (collect, train, evaluate on the same "
                    "held-out seeds) and write a results table. Resumable: run the same command again.",
        epilog="Example (the paper's Stack comparison on this machine): focuspool-suite --tasks stack "
               "--methods focuspool:l2 avgpool:l4 spatial_softmax:l4 --out runs/suite. Exit status: 0 every cell "
               "done, 3 some cells failed (the others ran; each failure names its log), 2 bad arguments.")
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
    add("--precision", default="auto", choices=("auto", "float32", "bfloat16", "bfloat16_encoder"),
        help="training arithmetic for new runs (auto: bfloat16 autocast on CUDA, float32 on the CPU); resuming "
             "a run in another is refused, and results.md says when its runs differ")
    add("--set", nargs="*", default=[], metavar="KEY=VALUE", help="extra training overrides for every run")
    add("--episodes", type=int, default=50, help="evaluation episodes per run (default 50)")
    add("--eval-seed-start", type=int, default=200000, help="first held-out evaluation seed (default 200000)")
    add("--noise-stream", type=_noise_stream, default=0, metavar="N|none",
        help="the evaluation's sampler noise (focuspool-eval --noise-stream): stream N (default 0) gives every "
             "cell the same initial noise per seed and tick, so a DDIM or flow checkpoint on the same seeds gives "
             "the same result again (DDPM still draws its per-step noise); none leaves it unseeded")
    add("--workers", type=int, default=2, help="parallel simulator processes for collection and evaluation")
    add("--out", default="runs/suite", help="suite directory (default runs/suite)")
    add("--dry-run", action="store_true", help="print the grid and what is done, run nothing")
    add("--cells", type=_cells_dir, default=str(suite_cells.DEFAULT_DIR), metavar="DIR|none",
        help="where finished cells are recorded, one JSON file each, and read back: a cell recorded there "
             "with the same evaluation is skipped (default docs/results/suite, the repository's; none: off)")
    add("--commit", action="store_true", help="git-commit each cell's record as it is written (that file only)")
    add("--table", nargs="?", const="docs/results.md", default=None, metavar="FILE",
        help="write the table of the records in --cells into FILE (default docs/results.md) between its "
             "markers, and exit")
    add_debug_flag(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        unused = sorted(set(data_files(args.data)) - {t.lower() for t in args.tasks})
        if unused:
            raise ValueError(f"--data names {', '.join(unused)}, which --tasks does not run "
                             f"({', '.join(t.lower() for t in args.tasks)})")
        if args.episodes < 1 or args.demos < 1:
            raise ValueError("--episodes and --demos must be at least 1")
        from clients.sim.env import canonical_robot

        cells = grid([t.lower() for t in args.tasks], canonical_robot(args.robot),
                     parse_methods(args.methods, args.stages), args.seeds)
    except ValueError as exc:
        print(f"focuspool-suite: error: {exc}", file=sys.stderr)
        return 2
    return run_cli("focuspool-suite", lambda: _main(args, cells), args.debug)


def _main(args: argparse.Namespace, cells: list[Cell]) -> int:
    suite = Suite(args)
    if args.table is not None:
        if suite.cells_dir is None:
            raise ValueError("--table needs --cells, the directory of the records")
        suite_cells.write_table(Path(args.table), suite.records)
        print(f"focuspool-suite: the table of {len(suite.records)} committed cell(s) written into {args.table}")
        return 0
    if args.dry_run:
        for c in cells:
            state = ("committed" if suite.committed(c) is not None else
                     "evaluated" if (suite.eval_dir(c) / "summary.json").is_file() else
                     "trained" if (suite.run_dir(c) / "train.done.json").is_file() else
                     f"partly trained ({progress_note(suite.run_dir(c))})" if (suite.run_dir(c) / "latest").exists()
                     else "to do")
            print(f"{c.group}/{c.name}: {state}")
        return 0
    try:
        return suite.run(cells)
    except KeyboardInterrupt:
        print("focuspool-suite: interrupted; run the same command again to continue", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
