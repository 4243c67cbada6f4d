"""focuspool-suite: the paper's comparison as one resumable command.

A grid of tasks x methods x stages x seeds. For every cell it collects the task's
demonstrations once (``focuspool-collect``), trains (``focuspool-train``), and evaluates
the run's ``best`` checkpoint on the same held-out seeds, with the same sampler noise
stream, for every cell (``focuspool-eval``); then it writes a results table (success with
95% Wilson intervals, FocusPool's relative gain over the best baseline per task, and the
two paired episode by episode with an exact McNemar p-value) and a plot.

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clients.cli_support import EXIT_INTERRUPTED, add_debug_flag, run_cli
from clients.hashing import sha256_file
from clients.lifetime import die_with_parent
from clients.stats import mcnemar_exact, wilson_interval
from model.config import PoolingMethod

from .checkpoint import CheckpointError, read_meta
from .config import (
    arithmetic,
    build_config,
    dotted_differences,
    merge_overrides,
    normalised_train_config,
    parse_override,
)
from .plots import read_metrics
from .provenance import short as short_code_version

METHODS: tuple[str, ...] = typing.get_args(PoolingMethod)
STAGES = ("l1", "l2", "l3", "l4")
# What the paper compares FocusPool against (all other methods are baselines).
PROPOSED = "focuspool"
# The paper's headline: FocusPool read out at L2 against the baselines at their own readout,
# L4, except the RVT-2-style crop, whose stage is its heatmap's (design reference).
HEADLINE_STAGE = "l2"
BASELINE_STAGE = "l4"
ANY_STAGE_BASELINES = ("rvt2_crop",)
# Training settings that may differ between the cells of one comparison: they name the
# cell (method, stage, seed, task) or where and how a run is kept, not its recipe.
_NOT_RECIPE = ("out", "data", "seed", "eval.task", "eval.robot", "eval.workers", "progress", "device", "num_workers",
               "checkpoint_every_steps", "log_every_steps", "cache_dir", "preset", "precision",
               "policy.encoder.stage", "policy.encoder.pooling.method")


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


def _checkpoint_meta(directory: Path) -> dict | None:
    """A checkpoint's metadata, or None where there is no whole one (found through an
    interrupted save's aside copy too)."""
    try:
        return read_meta(directory)
    except (CheckpointError, OSError, ValueError):
        return None


def _leaf(tree: dict, dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(tree, dict) or part not in tree:
            return None
        tree = tree[part]
    return tree


def _metrics(run: Path) -> list[dict]:
    """A run's metrics log as one history (empty before it started)."""
    try:
        return read_metrics(run / "metrics.jsonl")
    except OSError:
        return []


NOT_RECORDED = "not recorded"


def trained_by(run: Path) -> list[str]:
    """The code versions that started or resumed a run, in order, one name per source
    digest (from its metrics log): ``not recorded`` for a start by code from before the
    trainer logged its version. Empty for a run that has not started."""
    seen: dict[str, str] = {}
    for record in _metrics(run):
        if record.get("event") != "data":  # logged at every start and resume
            continue
        code = record.get("code")
        if isinstance(code, dict) and code.get("source_sha256"):
            seen.setdefault(str(code["source_sha256"]), short_code_version(code))
        else:
            seen.setdefault(NOT_RECORDED, NOT_RECORDED)
    return list(seen.values())


def progress_note(run: Path) -> str:
    """How far a run has trained, for ``--dry-run``: its last logged step and its last
    in-training evaluation."""
    records = _metrics(run)
    steps = [r["step"] for r in records if isinstance(r.get("step"), int)]
    evals = [r for r in records if r.get("event") == "eval" and "successes" in r]
    note = f"step {max(steps):,}" if steps else "no step logged"
    if evals:
        e = evals[-1]
        note += f"; in-training evaluation {e['successes']}/{e.get('episodes', '?')} at step {e['step']:,}"
    return note


def recipe(train_config: dict, dataset_sha256: str | None) -> dict:
    """What must be the same for every cell of one task's comparison: the training config
    without what names the cell or where it is kept, and the data's hash."""
    r = normalised_train_config(train_config)
    for dotted in _NOT_RECIPE:
        *parents, last = dotted.split(".")
        node = r
        for part in parents:
            node = node.get(part, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(last, None)
    r["dataset_sha256"] = dataset_sha256
    return r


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
        dt = time.monotonic() - t0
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
        if _checkpoint_meta(run / "latest") is not None:
            cmd.append("--resume")
        elif run.exists():
            cmd.append("--overwrite")  # a run that died before its first checkpoint holds nothing to keep
        if not self._call(f"train {cell.group}/{cell.name} ({self.preset} preset, {self.device})", cmd,
                          run.parent / f"{cell.name}.train.log"):
            return False
        meta = read_meta(run / "latest")
        tmp = done.with_suffix(".partial")
        tmp.write_text(json.dumps({"step": meta.get("step"), "finished": time.time()}))
        tmp.replace(done)
        return True

    def check_recipe(self, cell: Cell) -> None:
        """A finished run is kept as it is; say so when it was trained otherwise than this
        command asks (another preset, precision or ``--set`` value, or other data)."""
        meta = _checkpoint_meta(self.run_dir(cell) / "latest")
        if meta is None:
            return
        stored = normalised_train_config(meta.get("train_config", {}))
        asked: list[tuple[str, Any, Any]] = [("preset", stored.get("preset"), self.preset)]
        if self.a.precision != "auto" or stored.get("precision", "auto") != "auto":
            asked.append(("precision", stored.get("precision", "auto"), self.a.precision))
        for kv in self.a.set:
            key = kv.split("=", 1)[0].strip()
            # as the config reads it (YAML "1e-4" is a string until the model makes it 0.0001)
            wanted = _leaf(normalised_train_config(merge_overrides(stored, [parse_override(kv)])), key)
            asked.append((key, _leaf(stored, key), wanted))
        differ = [f"{k} {old!r} (asked: {new!r})" for k, old, new in asked if old != new]
        data = self.data_path(cell)
        if data.is_file() and meta.get("dataset_sha256") not in (None, _data_sha256(data)):
            differ.append(f"data: not {data} as it is now (sha256 differs)")
        if differ:
            print(f"focuspool-suite: warning: {cell.group}/{cell.name} was trained with {'; '.join(differ)}; it is "
                  "kept as it is (delete its directory to train it again)", file=sys.stderr, flush=True)

    def ensure_evaluated(self, cell: Cell) -> bool:
        out = self.eval_dir(cell)
        if (out / "summary.json").is_file():
            done = json.loads((out / "summary.json").read_text()).get("step")
            best = (_checkpoint_meta(self.run_dir(cell) / "best") or {}).get("step")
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

    def selection_overlap(self, cell: Cell) -> str | None:
        """Held-out seeds that the run's own in-training evaluation (which picks ``best``)
        also used would make the held-out figure a selected one."""
        meta = _checkpoint_meta(self.run_dir(cell) / "latest")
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
            if (self.run_dir(cell) / "train.done.json").is_file():
                self.check_recipe(cell)
            if self.ensure_data(cell) and self.ensure_trained(cell):
                self.ensure_evaluated(cell)
            write_results(self.out, self.reported(cells), self.eval_dir)
        write_results(self.out, self.reported(cells), self.eval_dir, plot=True)
        for f in self.failures:
            print(f"focuspool-suite: failed: {f}", file=sys.stderr)
        print(f"focuspool-suite: results in {self.out / 'results.md'}", flush=True)
        return EXIT_CELLS_FAILED if self.failures else 0


# ------------------------------------------------------------------------ results


def collect_rows(cells: list[Cell], eval_dir) -> list[dict]:
    """One row per cell: its evaluation if one of its current ``best`` exists, its training
    arithmetic, and, where its recipe differs from the first run of its task, how."""
    rows, recipes = [], {}
    first: dict[str, tuple[str, dict]] = {}
    for c in cells:
        f = eval_dir(c) / "summary.json"
        run = f.parent.parent
        name = f"{c.task}/{c.name}"
        row = {"task": c.task, "robot": c.robot, "method": c.method, "stage": c.stage, "seed": c.seed,
               "trained_by": trained_by(run)}
        meta = _checkpoint_meta(run / "latest")
        if meta is not None:
            tc = meta.get("train_config", {})
            device_type = str(tc.get("device", "cpu")).split(":")[0]
            row["arithmetic"] = arithmetic(tc.get("precision", "auto"), device_type)
            row["preset"] = tc.get("preset")
            recipes[name] = recipe(tc, meta.get("dataset_sha256"))
            first.setdefault(c.task, (name, recipes[name]))
        if f.is_file():
            s = json.loads(f.read_text())
            best = _checkpoint_meta(run / "best")
            if best is not None and s.get("step") is not None and best.get("step") != s["step"]:
                # trained on after it was evaluated: the figure is not of the checkpoint there now
                row["stale_evaluation"] = f"of step {s['step']}; best is now step {best.get('step')}"
            else:
                row.update(episodes=int(s["episodes"]), successes=int(s["successes"]),
                           mean_steps_success=s.get("mean_steps_success"), step=s.get("step"),
                           # episodes that errored are not in the success count either
                           outcomes={int(e["seed"]): bool(e["success"]) for e in s.get("per_seed", [])
                                     if isinstance(e, dict) and "seed" in e and "success" in e
                                     and e.get("error") is None})
        if name in recipes and first[c.task][0] != name:
            differs = dotted_differences(first[c.task][1], recipes[name])
            if differs:
                row["recipe_differs_from"] = {"run": first[c.task][0], "settings": differs}
        rows.append(row)
    return rows


def _is_headline_baseline(cell: dict) -> bool:
    return cell["method"] != PROPOSED and (cell["stage"] == BASELINE_STAGE or cell["method"] in ANY_STAGE_BASELINES)


def _gain(mine: dict | None, base: dict | None) -> float | None:
    return mine["rate"] / base["rate"] - 1 if mine and base and base["rate"] > 0 else None


def summarise(rows: list[dict]) -> dict:
    """Per (task, method, stage): successes pooled over seeds with a Wilson interval. Per
    task, the paper's headline (FocusPool-L2 against the best baseline at its own readout:
    L4, or any stage for the crop baseline) and, separately, each side's best stage, which
    is picked on the evaluation seeds themselves and so flatters both sides."""
    cells: dict[tuple, dict] = {}
    for r in rows:
        if "episodes" not in r:
            continue
        key = (r["task"], r["robot"], r["method"], r["stage"])
        agg = cells.setdefault(key, {"task": r["task"], "robot": r["robot"], "method": r["method"],
                                     "stage": r["stage"], "episodes": 0, "successes": 0, "seeds": [],
                                     "outcomes": {}})
        agg["episodes"] += r["episodes"]
        agg["successes"] += r["successes"]
        agg["seeds"].append(r["seed"])
        # (training seed, evaluation seed) -> success, for the paired comparison
        agg["outcomes"].update({(r["seed"], es): ok for es, ok in r.get("outcomes", {}).items()})
    for agg in cells.values():
        agg["rate"] = agg["successes"] / agg["episodes"]
        agg["ci95"] = list(wilson_interval(agg["successes"], agg["episodes"]))
    tasks = {}
    for task, robot in sorted({k[:2] for k in cells}):
        here = [v for k, v in cells.items() if k[:2] == (task, robot)]
        mine = [v for v in here if v["method"] == PROPOSED]
        base = [v for v in here if v["method"] != PROPOSED]
        headline_base = [v for v in base if _is_headline_baseline(v)]
        entry: dict = {}
        fp = next((v for v in mine if v["stage"] == HEADLINE_STAGE), None)
        bb = max(headline_base, key=lambda v: v["rate"]) if headline_base else None
        if fp:
            entry["focuspool"] = fp
        if bb:
            entry["best_baseline"] = bb
        if (gain := _gain(fp, bb)) is not None:
            entry["relative_gain"] = gain
            if sorted(fp["seeds"]) != sorted(bb["seeds"]):
                entry["seeds_differ"] = True
        if fp and bb and (paired := paired_outcomes(fp["outcomes"], bb["outcomes"])) is not None:
            entry["paired"] = paired
            if paired["episodes"] < max(fp["episodes"], bb["episodes"]):  # other seeds, or no per-seed results
                paired["of_episodes"] = max(fp["episodes"], bb["episodes"])
        if mine:
            entry["focuspool_best_stage"] = max(mine, key=lambda v: v["rate"])
        if base:
            entry["baseline_best_stage"] = max(base, key=lambda v: v["rate"])
        if (gain := _gain(entry.get("focuspool_best_stage"), entry.get("baseline_best_stage"))) is not None:
            entry["relative_gain_best_stages"] = gain
        tasks[f"{task}/{robot}"] = entry
    for agg in cells.values():  # keyed by tuples: for the comparison above, not for summary.json
        del agg["outcomes"]
    return {"cells": sorted(cells.values(), key=lambda v: (v["task"], v["robot"], v["method"], v["stage"])),
            "tasks": tasks}


def paired_outcomes(mine: dict, base: dict) -> dict | None:
    """FocusPool against a baseline on the episodes both ran (the same training and
    evaluation seeds; with a noise stream, the same initial sampler noise too): how many
    each solved alone, and the exact McNemar p-value of that split. None where no episode
    is shared (evaluations from before per-seed results, or other seeds)."""
    shared = sorted(set(mine) & set(base))
    if not shared:
        return None
    both = sum(mine[k] and base[k] for k in shared)
    only_mine = sum(mine[k] and not base[k] for k in shared)
    only_base = sum(base[k] and not mine[k] for k in shared)
    return {"episodes": len(shared), "both": both, "focuspool_only": only_mine, "baseline_only": only_base,
            "neither": len(shared) - both - only_mine - only_base, "mcnemar_p": mcnemar_exact(only_mine, only_base)}


def _pct(v: float) -> str:
    return f"{100 * v:.1f}%"


def _cell_s(c: dict | None, with_method: bool = False) -> str:
    if not c:
        return "-"
    return f"{_pct(c['rate'])} ({c['method'] + ' ' if with_method else ''}{c['stage']})"


def _gain_s(e: dict, key: str) -> str:
    return f"{100 * e[key]:+.0f}%" if key in e else "-"


def render_markdown(summary: dict, rows: list[dict]) -> str:
    lines = ["# focuspool-suite results", "",
             "Success over the held-out evaluation seeds, pooled over training seeds; 95% Wilson intervals.", "",
             "| task | robot | method | stage | seeds | success | 95% CI |", "|---|---|---|---|---|---|---|"]
    for c in summary["cells"]:
        lines.append(f"| {c['task']} | {c['robot']} | {c['method']} | {c['stage']} | {len(c['seeds'])} | "
                     f"{c['successes']}/{c['episodes']} = {_pct(c['rate'])} | "
                     f"{_pct(c['ci95'][0])}-{_pct(c['ci95'][1])} |")
    lines += ["", "The paper's comparison: FocusPool-L2 against the best baseline at its own readout (L4; the "
              "RVT-2-style crop at any stage). The paper reports +36% (52.7% against 38.7%, the mean of six tasks).",
              "", "Paired: on the episodes both ran (the same scenes; with a noise stream, the same initial "
              "sampler noise), how many FocusPool-L2 solved and the baseline did not, the reverse, and the exact "
              "McNemar p-value of that split, for these checkpoints (the baseline was picked on these episodes).",
              "", "| task | FocusPool-L2 | best baseline | relative gain | paired: FocusPool only / baseline only |",
              "|---|---|---|---|---|"]
    for task, e in summary["tasks"].items():
        note = " (training seeds differ)" if e.get("seeds_differ") else ""
        pr = e.get("paired")
        paired = "-"
        if pr:
            p = pr["mcnemar_p"]
            p_s = "p < 0.001" if p < 0.001 else f"p = {p:.3f}" if p < 0.01 else f"p = {p:.2f}"
            part = f"; {pr['episodes']} of {pr['of_episodes']} episodes paired" if "of_episodes" in pr else ""
            paired = f"{pr['focuspool_only']} / {pr['baseline_only']} of {pr['episodes']} ({p_s}{part})"
        lines.append(f"| {task} | {_cell_s(e.get('focuspool'))} | {_cell_s(e.get('best_baseline'), True)} | "
                     f"{_gain_s(e, 'relative_gain')}{note} | {paired} |")
    stages: dict[tuple, set] = {}
    for c in summary["cells"]:
        stages.setdefault((c["task"], c["robot"], c["method"]), set()).add(c["stage"])
    if any(len(v) > 1 for v in stages.values()):
        lines += ["", "Each side at its best stage (picked on these same evaluation seeds, so optimistic for "
                  "both):", "", "| task | FocusPool, best stage | baseline, best stage | relative gain |",
                  "|---|---|---|---|"]
        for task, e in summary["tasks"].items():
            lines.append(f"| {task} | {_cell_s(e.get('focuspool_best_stage'))} | "
                         f"{_cell_s(e.get('baseline_best_stage'), True)} | {_gain_s(e, 'relative_gain_best_stages')} |")
    arithmetic = sorted({r["arithmetic"] for r in rows if "arithmetic" in r})
    if len(arithmetic) > 1:
        mixed = ", ".join(f"{r['task']}/{r['method']}_{r['stage']}_s{r['seed']}: {r['arithmetic']}"
                          for r in rows if "arithmetic" in r)
        lines += ["", f"**Training arithmetic differs between these runs** ({mixed}): not one comparison."]
    elif arithmetic:
        lines += ["", f"Training arithmetic: {arithmetic[0]} in every run."]
    lines += _code_notes(rows)
    for r in rows:
        if "recipe_differs_from" in r:
            d = r["recipe_differs_from"]
            lines += ["", f"**{r['task']}/{r['method']}_{r['stage']}_s{r['seed']} was trained with another recipe "
                      f"than {d['run']}**: {'; '.join(d['settings'])}."]
    stale = [f"{r['task']}/{r['method']}_{r['stage']}_s{r['seed']} ({r['stale_evaluation']})"
             for r in rows if "stale_evaluation" in r]
    if stale:
        lines += ["", f"Evaluations left out, their run trained on since: {', '.join(stale)}."]
    pending = sorted(f"{r['task']}/{r['method']}_{r['stage']}_s{r['seed']}" for r in rows
                     if "episodes" not in r and "stale_evaluation" not in r)
    if pending:
        lines += ["", f"Not evaluated yet: {', '.join(pending)}."]
    return "\n".join(lines) + "\n"


def _code_notes(rows: list[dict]) -> list[str]:
    """Per task and robot, whether one version of the code trained every run that has
    started (a recipe can be the same while the code that runs it changed)."""
    notes = []
    for task, robot in sorted({(r["task"], r["robot"]) for r in rows}):
        here = [r for r in rows if (r["task"], r["robot"]) == (task, robot) and r.get("trained_by")]
        versions = {v for r in here for v in r["trained_by"]}
        if versions == {NOT_RECORDED}:
            notes += ["", f"{task}/{robot}: which code trained its runs is not recorded (they were trained before "
                      "the trainer logged its version)."]
        elif len(versions) > 1 or NOT_RECORDED in versions:
            runs = "; ".join(f"{r['method']}_{r['stage']}_s{r['seed']}: {', '.join(r['trained_by'])}" for r in here)
            recorded = len(versions - {NOT_RECORDED})
            before = " and by code from before versions were recorded" if NOT_RECORDED in versions else ""
            notes += ["", f"{task}/{robot}: its runs were trained (or resumed) by {recorded} recorded "
                      f"version(s) of model/, training/ and clients/{before} ({runs})."]
        elif versions:
            notes += ["", f"{task}/{robot}: every run was trained by one version of model/, training/ and "
                      f"clients/ ({next(iter(versions))})."]
    return notes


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
    add("--precision", default="auto", choices=("auto", "float32", "bfloat16"),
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
    if args.dry_run:
        for c in cells:
            state = ("evaluated" if (suite.eval_dir(c) / "summary.json").is_file() else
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
