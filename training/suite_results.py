"""The paper comparison's results (``focuspool-suite``'s table): what a run's records
say (its checkpoints' metadata, the code versions that trained it, its recipe), one row
per cell, the summary per task (success with Wilson intervals, FocusPool's gain over the
best baseline, the exact McNemar test of paired cells) and its Markdown table and plot.
``training.suite`` runs the grid; this module only reads what the runs left."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clients.files import write_text_atomic
from clients.stats import mcnemar_exact, paired_rate_ratio_interval, rate_ratio_interval, wilson_interval

from .checkpoint import CheckpointError, read_meta
from .config import arithmetic, dotted_differences, normalised_train_config
from .plots import read_metrics
from .provenance import short as short_code_version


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



def checkpoint_meta(directory: Path) -> dict | None:
    """A checkpoint's metadata, or None where there is no whole one (found through an
    interrupted save's aside copy too)."""
    try:
        return read_meta(directory)
    except (CheckpointError, OSError, ValueError):
        return None


def config_leaf(tree: dict, dotted: str) -> Any:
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
        meta = checkpoint_meta(run / "latest")
        if meta is not None:
            tc = meta.get("train_config", {})
            device_type = str(tc.get("device", "cpu")).split(":")[0]
            row["arithmetic"] = arithmetic(tc.get("precision", "auto"), device_type)
            row["preset"] = tc.get("preset")
            recipes[name] = recipe(tc, meta.get("dataset_sha256"))
            first.setdefault(c.task, (name, recipes[name]))
        if f.is_file():
            s = json.loads(f.read_text())
            best = checkpoint_meta(run / "best")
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


def _gain_interval(mine: dict, base: dict, paired: dict | None) -> dict:
    """The relative gain's 95% interval: from the paired split where every episode of both
    is paired, else from the two counts as independent samples. Empty where a side has no
    success (no finite interval)."""
    if paired is not None and "of_episodes" not in paired:
        ratio = paired_rate_ratio_interval(paired["both"], paired["focuspool_only"], paired["baseline_only"])
        how = "paired"
    else:
        ratio = rate_ratio_interval(mine["successes"], mine["episodes"], base["successes"], base["episodes"])
        how = "unpaired"
    if ratio is None:
        return {}
    return {"relative_gain_ci95": [ratio[0] - 1, ratio[1] - 1], "relative_gain_ci95_from": how}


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
        if "relative_gain" in entry:
            entry.update(_gain_interval(fp, bb, entry.get("paired")))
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
    if key not in e:
        return "-"
    ci = e.get(f"{key}_ci95")
    interval = f" ({100 * ci[0]:+.0f}% to {100 * ci[1]:+.0f}%, {e[f'{key}_ci95_from']})" if ci else ""
    return f"{100 * e[key]:+.0f}%{interval}"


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
              "McNemar p-value of that split, for these checkpoints (the baseline was picked on these episodes). "
              "The relative gain's 95% interval is that of the ratio of the two success rates: from the paired "
              "split where every episode is paired, else from the two counts as independent samples (Katz's log "
              "method).",
              "", "| task | FocusPool-L2 | best baseline | relative gain (95% CI) | paired: FocusPool only / "
              "baseline only |",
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


def write_results(out: Path, cells: list[Cell], eval_dir, plot: bool = False,
                  committed_rows: list[dict] | None = None) -> dict:
    """``committed_rows``: cells kept in the repository (``training.suite_cells``), which
    stand in for those cells' runs."""
    rows = [*collect_rows(cells, eval_dir), *(committed_rows or [])]
    summary = summarise(rows)
    for name, text in (("results.json", json.dumps({"rows": rows, **summary}, indent=1)),
                       ("results.md", render_markdown(summary, rows))):
        write_text_atomic(out / name, text)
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
