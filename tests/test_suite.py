"""focuspool-suite: the grid, the results arithmetic, and a real (smoke-sized) run that
resumes instead of redoing finished steps."""

import json

import pytest

from clients.stats import wilson_interval
from training import suite


def test_methods_cross_with_stages_unless_a_stage_is_fixed():
    got = suite.parse_methods(["focuspool", "avgpool:l4", "spatial_softmax:l4"], ["l1", "l2"])
    assert got == [("focuspool", "l1"), ("focuspool", "l2"), ("avgpool", "l4"), ("spatial_softmax", "l4")]
    with pytest.raises(ValueError, match="unknown method 'maxpool'"):
        suite.parse_methods(["maxpool"], ["l2"])
    with pytest.raises(ValueError, match="unknown stage 'l9'"):
        suite.parse_methods(["avgpool:l9"], ["l2"])
    cells = suite.grid(["stack"], "Panda", got[:2], [0, 1])
    assert [c.name for c in cells] == ["focuspool_l1_s0", "focuspool_l1_s1", "focuspool_l2_s0", "focuspool_l2_s1"]


def test_summary_pools_seeds_and_takes_the_gain_over_the_best_baseline():
    rows = [
        {"task": "stack", "method": "focuspool", "stage": "l2", "seed": 0, "episodes": 50, "successes": 30},
        {"task": "stack", "method": "focuspool", "stage": "l2", "seed": 1, "episodes": 50, "successes": 24},
        {"task": "stack", "method": "avgpool", "stage": "l4", "seed": 0, "episodes": 50, "successes": 20},
        {"task": "stack", "method": "spatial_softmax", "stage": "l4", "seed": 0, "episodes": 50, "successes": 36 - 6},
        {"task": "stack", "method": "afa", "stage": "l4", "seed": 0},  # not evaluated yet
    ]
    s = suite.summarise(rows)
    fp = next(c for c in s["cells"] if c["method"] == "focuspool")
    assert (fp["successes"], fp["episodes"], fp["seeds"]) == (54, 100, [0, 1])
    assert fp["ci95"] == list(wilson_interval(54, 100))
    t = s["tasks"]["stack"]
    assert t["best_baseline"]["method"] == "spatial_softmax"
    assert t["relative_gain"] == pytest.approx(0.54 / 0.60 - 1)
    text = suite.render_markdown(s, rows)
    assert "| stack | 54.0% (l2) | 60.0% (spatial_softmax l4) | -10% |" in text
    assert "Not evaluated yet: stack/afa_l4_s0." in text and "arithmetic" not in text
    for r, a in zip(rows, ["float32", "float32", "bfloat16", "float32", "float32"], strict=True):
        r["arithmetic"] = a
    assert "**Training arithmetic differs between these runs** (" in suite.render_markdown(s, rows)
    rows[2]["arithmetic"] = "float32"
    assert "Training arithmetic: float32 in every run." in suite.render_markdown(s, rows)


def test_bad_arguments_exit_2_naming_them(capsys):
    assert suite.main(["--methods", "maxpool", "--dry-run"]) == 2
    assert "unknown method 'maxpool'" in capsys.readouterr().err
    assert suite.main(["--data", "lift", "--dry-run"]) == 2


@pytest.mark.slow
def test_a_real_run_then_the_same_command_resumes(tmp_path, capsys):
    out = tmp_path / "suite"
    argv = ["--tasks", "lift", "--methods", "focuspool:l2", "--preset", "smoke", "--demos", "2",
            "--episodes", "1", "--workers", "1", "--out", str(out)]
    assert suite.main(argv) == 0
    first = capsys.readouterr().out
    assert "collect 2 lift demos" in first and "train lift_panda/focuspool_l2_s0" in first
    res = json.loads((out / "results.json").read_text())
    assert res["rows"][0]["episodes"] == 1 and res["cells"][0]["method"] == "focuspool"
    assert res["rows"][0]["arithmetic"] == "float32"  # read from the run's own checkpoint
    assert (out / "results.png").stat().st_size > 0
    assert (out / "lift_panda" / "focuspool_l2_s0" / "train.done.json").is_file()

    # the same command again: every step is found done
    assert suite.main(argv) == 0
    again = capsys.readouterr().out
    assert "collect" not in again and "train lift" not in again and "evaluate" not in again

    # an evaluation that did not finish (no summary) is redone, and only it
    summary = out / "lift_panda" / "focuspool_l2_s0" / "eval_200000x1" / "summary.json"
    summary.unlink()
    assert suite.main(argv) == 0
    third = capsys.readouterr().out
    assert "evaluate lift_panda/focuspool_l2_s0" in third and "train lift" not in third
    assert summary.is_file()
