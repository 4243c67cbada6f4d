"""The comparison's finished cells, kept in the repository (``docs/results/suite/``).

A run directory lives on one machine and is lost with it; a file committed on main is
not. So when the suite has evaluated a cell, it writes one JSON record of it here: what
was compared (task, robot, method, stage, training seed), how it was evaluated (the
held-out seeds, the noise stream, the sampler), what came out (successes and every
seed's outcome), what produced it (the training config, steps, data hash and the code
versions that trained and evaluated it) and what it cost (wall time, CPU). The suite
reads these records back: a committed cell is not trained or evaluated again, and its
row enters the results table as the run's own would. ``focuspool-suite --table FILE``
writes the table of every record into FILE between two markers (docs/results.md).

A result from before records existed (its run lost with a machine) can be entered with
its counts alone, ``per_seed: null`` and ``per_seed_lost: true``: it is reported, and
never paired episode by episode with another cell.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

from clients.files import write_json_atomic, write_text_atomic

from .config import arithmetic
from .provenance import code_version, cpu_model, short
from .suite_results import NOT_RECORDED, Cell, checkpoint_meta, render_markdown, summarise, trained_by

SCHEMA = 1
#: where the project keeps its records (relative to the repository root)
DEFAULT_DIR = Path("docs/results/suite")
#: the marked block of ``--table FILE``: everything between the two lines is generated
TABLE_BEGIN = "<!-- focuspool-suite --table: generated from docs/results/suite/*.json; do not edit by hand -->"
TABLE_END = "<!-- end of the generated suite table -->"
#: a gap in a run's metrics log longer than this is a pause (a stopped session), not training
_PAUSE_S = 600.0


class CellRecordError(ValueError):
    """A record file that is not a whole, consistent cell record; the message names the file and field."""


def record_name(cell: Cell) -> str:
    """``<task>_<method>_<stage>.json`` for the grid's usual cell (Panda, training seed 0),
    with the robot and the seed added where they are not those."""
    name = f"{cell.task}_{cell.method}_{cell.stage}"
    if cell.robot.lower() != "panda":
        name = f"{cell.task}_{cell.robot.lower()}_{cell.method}_{cell.stage}"
    if cell.seed != 0:
        name += f"_s{cell.seed}"
    return name + ".json"


def protocol(seed_start: int, episodes: int, noise_stream: int | None) -> dict[str, Any]:
    """What makes two evaluations the same measurement (and so comparable, and pairable)."""
    return {"seed_start": int(seed_start), "episodes": int(episodes), "noise_stream": noise_stream}


def training_wall_s(run: Path) -> float | None:
    """Seconds the run spent training, summed over its sessions (from its metrics log's
    timestamps; a gap over ten minutes is a stop, not training)."""
    try:
        times = [json.loads(line).get("time") for line in (run / "metrics.jsonl").read_text().splitlines() if line]
    except (OSError, ValueError):
        return None
    times = [t for t in times if isinstance(t, (int, float))]
    gaps = [b - a for a, b in zip(times, times[1:]) if 0 <= b - a <= _PAUSE_S]
    return round(sum(gaps), 1) if times else None


def build_record(cell: Cell, run: Path, summary: dict, evaluation: dict, evaluate_s: float | None) -> dict:
    """The record of a cell the suite has just evaluated (``summary``: focuspool-eval's)."""
    best = checkpoint_meta(run / "best") or {}
    latest = checkpoint_meta(run / "latest") or {}
    per_seed = [{"seed": int(e["seed"]), "success": bool(e["success"]), **({"error": e["error"]} if e.get("error")
                                                                               else {})}
                for e in summary.get("per_seed", [])]
    version = code_version()
    return {
        "schema": SCHEMA,
        "task": cell.task, "robot": cell.robot, "method": cell.method, "stage": cell.stage, "seed": cell.seed,
        "evaluation": {**evaluation, "sampler": summary.get("sampler"),
                       "inference_steps": summary.get("inference_steps")},
        "episodes": int(summary["episodes"]), "successes": int(summary["successes"]),
        "per_seed": per_seed, "per_seed_lost": False,
        "mean_steps_success": summary.get("mean_steps_success"),
        "checkpoint_step": best.get("step"), "trained_steps": latest.get("step"),
        "train_config": best.get("train_config"), "dataset_sha256": best.get("dataset_sha256"),
        "trained_by": trained_by(run), "evaluated_by": short(version), "git_commit": version.get("git_commit"),
        "wall_s": {"train": training_wall_s(run), "evaluate": None if evaluate_s is None else round(evaluate_s, 1)},
        "cpu": cpu_model(), "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def lost_record(cell: Cell, *, evaluation: dict, episodes: int, successes: int, note: str,
                **known: Any) -> dict:
    """The record of a result measured before records existed whose run is gone: its
    counts and what is known of it (``known``: any of the record's other fields)."""
    record = {"schema": SCHEMA, "task": cell.task, "robot": cell.robot, "method": cell.method, "stage": cell.stage,
              "seed": cell.seed, "evaluation": evaluation, "episodes": episodes, "successes": successes,
              "per_seed": None, "per_seed_lost": True, "note": note}
    record.update(known)
    return record


def write_record(directory: Path, record: dict) -> Path:
    """Written under a temporary name and renamed, so a half-written record never exists."""
    check_record(record, "the new record")
    directory.mkdir(parents=True, exist_ok=True)
    cell = Cell(record["task"], record["robot"], record["method"], record["stage"], record["seed"])
    path = directory / record_name(cell)
    return write_json_atomic(path, record, indent=1)


_REQUIRED: dict[str, type | tuple[type, ...]] = {
    "schema": int, "task": str, "robot": str, "method": str, "stage": str, "seed": int, "evaluation": dict,
    "episodes": int, "successes": int, "per_seed_lost": bool,
}


def check_record(record: Any, where: str) -> dict:
    """``record`` if it is a whole cell record; a CellRecordError naming ``where`` and the field if not."""
    if not isinstance(record, dict):
        raise CellRecordError(f"{where}: not a JSON object")
    for key, kind in _REQUIRED.items():
        if not isinstance(record.get(key), kind) or (kind is int and isinstance(record.get(key), bool)):
            raise CellRecordError(f"{where}: field '{key}' is missing or not {getattr(kind, '__name__', kind)}")
    if record["schema"] != SCHEMA:
        raise CellRecordError(f"{where}: schema {record['schema']} is not {SCHEMA}, the one this version reads")
    for key in ("seed_start", "episodes"):
        if not isinstance(record["evaluation"].get(key), int):
            raise CellRecordError(f"{where}: field 'evaluation.{key}' is missing or not an integer")
    if not 0 <= record["successes"] <= record["episodes"] or record["episodes"] < 1:
        raise CellRecordError(f"{where}: successes {record['successes']} of episodes {record['episodes']} "
                              "is not a count")
    per_seed = record.get("per_seed")
    if record["per_seed_lost"]:
        if per_seed is not None:
            raise CellRecordError(f"{where}: field 'per_seed' must be null when 'per_seed_lost' is true")
    elif not isinstance(per_seed, list) or len(per_seed) != record["episodes"]:
        raise CellRecordError(f"{where}: field 'per_seed' must list all {record['episodes']} episodes")
    elif sum(bool(e.get("success")) and not e.get("error") for e in per_seed) != record["successes"]:
        raise CellRecordError(f"{where}: field 'per_seed' does not add up to successes {record['successes']}")
    return record


def read_records(directory: Path) -> list[dict]:
    """Every record in ``directory`` (none if it does not exist), each checked; a file that
    is not a whole record stops the suite with its name rather than being skipped."""
    if not directory.is_dir():
        return []
    records = []
    for path in sorted(directory.glob("*.json")):
        try:
            record = json.loads(path.read_text())
        except ValueError as exc:
            raise CellRecordError(f"{path}: not JSON ({exc})") from None
        records.append(check_record(record, str(path)))
    return records


def same_cell(record: dict, cell: Cell) -> bool:
    return (record["task"], record["robot"].lower(), record["method"], record["stage"], record["seed"]) == (
        cell.task, cell.robot.lower(), cell.method, cell.stage, cell.seed)


def same_protocol(record: dict, evaluation: dict) -> bool:
    ev = record["evaluation"]
    return all(ev.get(k) == evaluation[k] for k in ("seed_start", "episodes", "noise_stream"))


def committed(records: list[dict], cell: Cell, evaluation: dict) -> dict | None:
    return next((r for r in records if same_cell(r, cell) and same_protocol(r, evaluation)), None)


def row(record: dict) -> dict:
    """The record as a row of ``training.suite_results`` (the run's own rows have the same keys)."""
    tc = record.get("train_config") or {}
    out = {"task": record["task"], "robot": record["robot"], "method": record["method"], "stage": record["stage"],
           "seed": record["seed"], "trained_by": record.get("trained_by") or [NOT_RECORDED],
           "episodes": record["episodes"], "successes": record["successes"],
           "mean_steps_success": record.get("mean_steps_success"), "step": record.get("checkpoint_step"),
           "outcomes": {int(e["seed"]): bool(e["success"]) for e in record["per_seed"] or []
                        if not e.get("error")},
           "committed": True}
    if tc.get("precision") is not None or tc.get("device") is not None:
        out["arithmetic"] = arithmetic(tc.get("precision", "auto"), str(tc.get("device", "cpu")).split(":")[0])
    if record["per_seed_lost"]:
        out["per_seed_lost"] = True
    return out


def render_table(records: list[dict]) -> str:
    """The results table of every record, one block per evaluation protocol."""
    if not records:
        return "No cell is committed yet.\n"
    blocks = []
    measured = {(r["evaluation"]["seed_start"], r["evaluation"]["episodes"], r["evaluation"].get("noise_stream"))
                for r in records}
    for seed_start, episodes, noise_stream in sorted(measured, key=str):
        ev = protocol(seed_start, episodes, noise_stream)
        mine = [r for r in records if same_protocol(r, ev)]
        rows = [row(r) for r in mine]
        noise = "unseeded noise" if ev["noise_stream"] is None else f"noise stream {ev['noise_stream']}"
        head = (f"Held-out seeds {ev['seed_start']}-{ev['seed_start'] + ev['episodes'] - 1}, {noise}; "
                f"{len(mine)} committed cell(s).")
        text = render_markdown(summarise(rows), rows).split("\n", 2)[2]  # without its title
        lost = sorted(f"{r['task']}/{r['method']}_{r['stage']}" for r in mine if r["per_seed_lost"])
        if lost:
            text += (f"\nPer-seed outcomes lost with their runs (counts only, never paired): {', '.join(lost)}.\n")
        notes = [f"- {r['task']}/{r['method']}_{r['stage']}: {r['note']}" for r in mine if r.get("note")]
        if notes:
            text += "\n" + "\n".join(notes) + "\n"
        blocks.append(f"{head}\n\n{text}")
    return "\n".join(blocks)


def write_table(path: Path, records: list[dict]) -> None:
    """Replace the marked block of ``path`` (appended at its end the first time)."""
    text = path.read_text() if path.exists() else ""
    block = f"{TABLE_BEGIN}\n\n{render_table(records)}\n{TABLE_END}"
    if TABLE_BEGIN in text:
        start, end = text.index(TABLE_BEGIN), text.find(TABLE_END)
        if end < start:
            raise CellRecordError(f"{path}: the suite table's end marker is missing ({TABLE_END})")
        text = text[:start] + block + text[end + len(TABLE_END):]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    write_text_atomic(path, text)


def git_commit_record(path: Path, message: str) -> str | None:
    """Commit this one file (other staged changes stay staged); the error text, or None."""
    cwd = path.parent
    for cmd in (["git", "add", "--", path.name], ["git", "commit", "-q", "-m", message, "--", path.name]):
        done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
        if done.returncode != 0:
            return (done.stderr or done.stdout).strip() or f"{' '.join(cmd)} exited {done.returncode}"
    return None

