"""focuspool-suite: the grid, the results arithmetic, and a real (smoke-sized) run that
resumes instead of redoing finished steps."""

import json
import sys

import pytest

from clients.stats import paired_rate_ratio_interval, rate_ratio_interval, wilson_interval
from training import suite, suite_cells, suite_results


@pytest.fixture(autouse=True)
def _no_repository_records(monkeypatch, tmp_path):
    """The repository's own committed cells (docs/results/suite) stay out of these tests."""
    monkeypatch.setattr(suite_cells, "DEFAULT_DIR", tmp_path / "repository-cells")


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
        # another robot is another comparison, not more seeds of this one
        {"task": "stack", "robot": "XArm7", "method": "focuspool", "stage": "l2", "seed": 0, "episodes": 50,
         "successes": 5},
    ]
    for r in rows:
        r.setdefault("robot", "Panda")
    s = suite_results.summarise(rows)
    fp = next(c for c in s["cells"] if c["method"] == "focuspool" and c["robot"] == "Panda")
    assert (fp["successes"], fp["episodes"], fp["seeds"]) == (54, 100, [0, 1])
    assert fp["ci95"] == list(wilson_interval(54, 100))
    assert set(s["tasks"]) == {"stack/Panda", "stack/XArm7"}
    t = s["tasks"]["stack/Panda"]
    assert t["best_baseline"]["method"] == "spatial_softmax"
    assert t["relative_gain"] == pytest.approx(0.54 / 0.60 - 1)
    assert t["seeds_differ"]  # FocusPool-L2 pooled two training seeds, the baseline one
    text = suite_results.render_markdown(s, rows)
    # the gain's interval from the two counts (the seeds differ, so nothing is paired)
    lo, hi = rate_ratio_interval(54, 100, 30, 50)
    assert t["relative_gain_ci95"] == pytest.approx([lo - 1, hi - 1]) and t["relative_gain_ci95_from"] == "unpaired"
    assert ("| stack/Panda | 54.0% (l2) | 60.0% (spatial_softmax l4) | -10% (-33% to +20%, unpaired) "
            "(training seeds differ) |") in text
    assert "| stack | XArm7 | focuspool | l2 | 1 | 5/50 = 10.0% |" in text
    assert "best stage" not in text  # one stage per method: nothing was picked
    assert "Not evaluated yet: stack/afa_l4_s0." in text and "arithmetic" not in text
    for r, a in zip(rows, ["float32", "float32", "bfloat16", "float32", "float32", "float32"], strict=True):
        r["arithmetic"] = a
    assert "**Training arithmetic differs between these runs** (" in suite_results.render_markdown(s, rows)
    rows[2]["arithmetic"] = "float32"
    assert "Training arithmetic: float32 in every run." in suite_results.render_markdown(s, rows)


def test_the_headline_is_focuspool_l2_against_the_l4_baselines_and_best_stages_are_reported_apart():
    def row(method, stage, successes):
        return {"task": "lift", "robot": "Panda", "method": method, "stage": stage, "seed": 0, "episodes": 50,
                "successes": successes}

    rows = [row("focuspool", "l1", 45), row("focuspool", "l2", 40), row("avgpool", "l2", 35),
            row("avgpool", "l4", 20), row("rvt2_crop", "l2", 25)]
    t = suite_results.summarise(rows)["tasks"]["lift/Panda"]
    # L2 is the paper's FocusPool; AvgPool read out at L2 is not its headline readout, the crop at L2 is
    assert (t["focuspool"]["stage"], t["best_baseline"]["method"]) == ("l2", "rvt2_crop")
    assert t["relative_gain"] == pytest.approx(40 / 25 - 1) and "seeds_differ" not in t
    assert t["focuspool_best_stage"]["stage"] == "l1" and t["baseline_best_stage"]["stage"] == "l2"
    assert t["relative_gain_best_stages"] == pytest.approx(45 / 35 - 1)
    text = suite_results.render_markdown(suite_results.summarise(rows), rows)
    assert "| lift/Panda | 80.0% (l2) | 50.0% (rvt2_crop l2) | +60% (+17% to +118%, unpaired) |" in text
    assert "| lift/Panda | 90.0% (l1) | 70.0% (avgpool l2) | +29% |" in text


def test_a_step_stops_on_the_suites_signal_passed_on_once_and_is_waited_for(tmp_path):
    import os
    import signal
    import threading
    import time

    child = ("import signal, sys, time\n"
             "got = []\n"
             "signal.signal(signal.SIGINT, lambda *a: got.append(1))\n"
             "print('ready', flush=True)\n"
             "deadline = time.monotonic() + 30\n"
             "while not got and time.monotonic() < deadline: time.sleep(0.01)\n"
             "time.sleep(0.5)\n"  # finishing its step and saving
             f"open({str(tmp_path / 'saved')!r}, 'w').write(str(len(got)))\n"
             "sys.exit(130)\n")
    log = tmp_path / "log"

    def interrupt_when_ready():
        while "ready" not in (log.read_text() if log.exists() else ""):
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGINT)  # a Ctrl-C that reaches the suite alone

    # as at a terminal (a shell's background job starts with SIGINT ignored, which the suite keeps)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=interrupt_when_ready, daemon=True).start()
        with open(log, "w") as f:
            assert suite.run_step([sys.executable, "-c", child], f) == suite.STOPPED
        assert (tmp_path / "saved").read_text() == "1"  # waited for, and signalled exactly once
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the suite's own handling is back
        with open(log, "a") as f:
            assert suite.run_step([sys.executable, "-c", "raise SystemExit(3)"], f) == 3
    finally:
        signal.signal(signal.SIGINT, before)


@pytest.mark.slow  # a subprocess start of about 2 s: out of the fast subset
def test_a_step_whose_suite_is_killed_outright_gets_a_sigterm(tmp_path):
    import signal
    import subprocess
    import time

    step = ("import signal, sys, time\n"
            f"signal.signal(signal.SIGTERM, lambda *a: (open({str(tmp_path / 'term')!r}, 'w').write('1'), "
            "sys.exit(130)))\n"
            "print('ready', flush=True)\n"
            "time.sleep(30)\n")
    runner = ("import sys\nfrom training import suite\n"
              f"suite.run_step([sys.executable, '-c', {step!r}], open({str(tmp_path / 'log')!r}, 'w'))\n")
    parent = subprocess.Popen([sys.executable, "-c", runner], cwd=suite.Path(suite.__file__).parents[1])
    try:
        deadline = time.monotonic() + 60
        while "ready" not in ((tmp_path / "log").read_text() if (tmp_path / "log").exists() else ""):
            assert time.monotonic() < deadline and parent.poll() is None
            time.sleep(0.05)
        parent.send_signal(signal.SIGKILL)  # no handler runs: the kernel tells the step
        parent.wait()
        while not (tmp_path / "term").exists():
            assert time.monotonic() < deadline, "the step outlived its suite without a signal"
            time.sleep(0.05)
    finally:
        parent.kill()


def _fake_run(out, method, stage, *, step=100, best_step=100, successes=10, **overrides):
    """A run directory as focuspool-train and focuspool-eval leave it, without training."""
    from training.config import build_config, parse_override

    run = out / "lift_panda" / f"{method}_{stage}_s0"
    cfg = build_config("cpu", overrides=[{"data": "d.hdf5", "out": str(run)},
                                         {"policy": {"encoder": {"stage": stage, "pooling": {"method": method}}}},
                                         {"eval": {"task": "lift", "robot": "Panda"}},
                                         *[parse_override(f"{k}={v}") for k, v in overrides.items()]])
    tc = cfg.model_dump(mode="json")
    for name, at in (("latest", step), ("best", best_step)):
        (run / name).mkdir(parents=True)
        (run / name / "meta.json").write_text(json.dumps({"step": at, "train_config": tc, "dataset_sha256": "ab"}))
    (run / "config.json").write_text(json.dumps(tc))
    ev = run / "eval_200000x50_noise0"
    ev.mkdir()
    # per_seed as focuspool-eval writes it: the first `successes` seeds succeed
    per_seed = [{"seed": 200000 + i, "success": i < successes, "steps": 100, "error": None, "stopped": None}
                for i in range(50)]
    (ev / "summary.json").write_text(json.dumps({"episodes": 50, "successes": successes, "step": step,
                                                 "per_seed": per_seed}))
    return run


def test_the_headline_pairs_the_two_methods_episode_by_episode():
    from clients.stats import mcnemar_exact

    assert mcnemar_exact(9, 10) == 1.0 and mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(10, 0) == pytest.approx(2 / 2 ** 10) and mcnemar_exact(0, 10) == mcnemar_exact(10, 0)
    assert mcnemar_exact(7, 2) == pytest.approx(2 * (1 + 9 + 36) / 2 ** 9)

    def row(method, stage, wins):  # wins: the evaluation seeds it solved, of 200000-200009
        return {"task": "stack", "robot": "Panda", "method": method, "stage": stage, "seed": 0, "episodes": 10,
                "successes": len(wins), "outcomes": {200000 + i: i in wins for i in range(10)}}

    rows = [row("focuspool", "l2", {0, 1, 2, 3, 4, 5, 6}), row("avgpool", "l4", {0, 1, 7}),
            row("spatial_softmax", "l4", {0, 8})]
    t = suite_results.summarise(rows)["tasks"]["stack/Panda"]
    assert t["best_baseline"]["method"] == "avgpool"
    assert t["paired"] == {"episodes": 10, "both": 2, "focuspool_only": 5, "baseline_only": 1, "neither": 2,
                           "mcnemar_p": pytest.approx(mcnemar_exact(5, 1))}
    text = suite_results.render_markdown(suite_results.summarise(rows), rows)
    # every episode paired: the gain's interval is the paired one (2 both, 5 and 1 alone)
    lo, hi = paired_rate_ratio_interval(2, 5, 1)
    assert t["relative_gain_ci95"] == pytest.approx([lo - 1, hi - 1]) and t["relative_gain_ci95_from"] == "paired"
    assert (f"| stack/Panda | 70.0% (l2) | 30.0% (avgpool l4) | +133% (-18% to +565%, paired) | "
            f"5 / 1 of 10 (p = {mcnemar_exact(5, 1):.2f}) |") in text
    # an episode that errored is in neither side's count: the pairing says how many it covers
    rows[0]["outcomes"].pop(200009)
    text = suite_results.render_markdown(suite_results.summarise(rows), rows)
    assert "| 5 / 1 of 9 (p = 0.22; 9 of 10 episodes paired) |" in text
    # evaluations without per-seed results (or on other seeds) cannot be paired
    for r in rows:
        r.pop("outcomes")
    assert "paired" not in suite_results.summarise(rows)["tasks"]["stack/Panda"]
    text = suite_results.render_markdown(suite_results.summarise(rows), rows)
    assert "| stack/Panda | 70.0% (l2) | 30.0% (avgpool l4) | +133% (-17% to +554%, unpaired) | - |" in text


def test_results_hold_every_run_evaluated_alike_under_out_and_say_where_recipes_differ(tmp_path):
    out = tmp_path / "suite"
    _fake_run(out, "focuspool", "l2", successes=40)
    _fake_run(out, "avgpool", "l4", successes=20, **{"optim.lr": 5e-4})  # from an earlier grid
    _fake_run(out, "spatial_softmax", "l4", step=100, best_step=200)  # trained on after its evaluation
    args = suite._parser().parse_args(["--tasks", "lift", "--methods", "focuspool:l2", "--out", str(out)])
    st = suite.Suite(args)
    cells = suite.grid(["lift"], "Panda", [("focuspool", "l2")], [0])
    reported = st.reported(cells)
    assert [c.name for c in reported] == ["focuspool_l2_s0", "avgpool_l4_s0", "spatial_softmax_l4_s0"]
    summary = suite_results.write_results(out, reported, st.eval_dir)
    assert summary["tasks"]["lift/Panda"]["best_baseline"]["method"] == "avgpool"  # the stale one is left out
    text = (out / "results.md").read_text()
    assert ("| lift/Panda | 80.0% (l2) | 40.0% (avgpool l4) | +100% (+47% to +173%, paired) | "
            "20 / 0 of 50 (p < 0.001) |") in text
    assert summary["tasks"]["lift/Panda"]["paired"]["both"] == 20
    # an episode that errored counts for neither side, in the pairing as in the success count
    avg_summary = next(out.glob("lift_panda/avgpool_l4_s0/eval_200000x50_noise0/summary.json"))
    ev = json.loads(avg_summary.read_text())
    ev["per_seed"][49].update(error="RuntimeError: boom")
    avg_summary.write_text(json.dumps(ev))
    paired = suite_results.summarise(suite_results.collect_rows(reported, st.eval_dir))["tasks"]["lift/Panda"]["paired"]
    assert (paired["episodes"], paired["of_episodes"]) == (49, 50)
    assert "**lift/avgpool_l4_s0 was trained with another recipe than lift/focuspool_l2_s0**: optim.lr (" in text
    assert "Evaluations left out, their run trained on since: lift/spatial_softmax_l4_s0 (of step 100" in text
    # another noise stream is another evaluation: those runs are not reported under it
    other = suite.Suite(suite._parser().parse_args(["--out", str(out), "--noise-stream", "none"]))
    assert other.reported(cells) == cells
    # one directory is one run, however the grid spelled its robot
    assert len(st.reported(suite.grid(["lift"], "panda", [("focuspool", "l2")], [0]))) == 3

    # the stale evaluation is set aside and measured again, of the `best` there now
    called = []
    st._call = lambda what, cmd, log: called.append(cmd) or True
    cell = next(c for c in reported if c.method == "spatial_softmax")
    assert st.ensure_evaluated(cell) and called and called[0][called[0].index("--ckpt") + 1].endswith("/best")
    aside = [p.name for p in st.run_dir(cell).iterdir() if p.name.startswith("eval_200000x50_noise0.of-step-100.")]
    assert aside and not st.eval_dir(cell).exists()


def test_results_say_when_different_code_trained_the_runs_of_one_comparison(tmp_path):
    out = tmp_path / "suite"
    fp = _fake_run(out, "focuspool", "l2", successes=40)
    avg = _fake_run(out, "avgpool", "l4", successes=20)
    _fake_run(out, "spatial_softmax", "l4", successes=20)  # no metrics log: not started, not counted
    old = {"source_sha256": "a" * 64, "git_commit": "1" * 40, "git_dirty": False}
    docs_only = {"source_sha256": "a" * 64, "git_commit": "2" * 40, "git_dirty": False}  # same sources
    new = {"source_sha256": "b" * 64}

    def log(run, records):
        (run / "metrics.jsonl").write_text("\n".join(x if isinstance(x, str) else json.dumps(x) for x in records))

    log(fp, [{"event": "data", "step": 0, "code": old}, {"event": "eval", "step": 50, "code": new},
             '{"event": "da', {"event": "data", "step": 60, "code": docs_only}])
    st = suite.Suite(suite._parser().parse_args(["--out", str(out)]))
    cells = st.reported([])
    suite_results.write_results(out, cells, st.eval_dir)
    assert ("lift/Panda: every run was trained by one version of model/, training/ and clients/ "
            "(aaaaaaaaaaaa@111111111)") in (out / "results.md").read_text()
    # a start by code from before versions were logged counts as another version
    log(avg, [{"event": "data", "step": 0}])
    log(fp, [{"event": "data", "step": 0}])
    suite_results.write_results(out, cells, st.eval_dir)
    assert "lift/Panda: which code trained its runs is not recorded" in (out / "results.md").read_text()
    log(fp, [{"event": "data", "step": 0, "code": old}, {"event": "data", "step": 60, "code": docs_only}])
    log(avg, [{"event": "data", "step": 0}, {"event": "data", "step": 90, "code": new}])
    rows = suite_results.collect_rows(cells, st.eval_dir)
    assert {r["method"]: r["trained_by"] for r in rows} == {
        "focuspool": ["aaaaaaaaaaaa@111111111"], "avgpool": ["not recorded", "bbbbbbbbbbbb"], "spatial_softmax": []}
    suite_results.write_results(out, cells, st.eval_dir)
    text = (out / "results.md").read_text()
    assert ("lift/Panda: its runs were trained (or resumed) by 2 recorded version(s) of model/, training/ and "
            "clients/ and by code from before versions were recorded (avgpool_l4_s0: not recorded, bbbbbbbbbbbb; "
            "focuspool_l2_s0: aaaaaaaaaaaa@111111111).") in text


def test_dry_run_says_how_far_a_partly_trained_run_is(tmp_path, capsys):
    out = tmp_path / "suite"
    run = _fake_run(out, "focuspool", "l2")
    (run / "eval_200000x50_noise0" / "summary.json").unlink()
    records = [{"event": "data", "step": 0}, {"step": 1220, "loss": 0.1},
               {"event": "eval", "step": 1230, "successes": 3, "episodes": 10}, {"step": 2100, "loss": 0.05}]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records) + '{"step": 21')
    assert suite.main(["--tasks", "lift", "--methods", "focuspool:l2", "avgpool:l4", "--out", str(out),
                       "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert ("lift_panda/focuspool_l2_s0: partly trained (step 2,100; in-training evaluation 3/10 at step 1,230)"
            in printed)
    assert "lift_panda/avgpool_l4_s0: to do" in printed


def test_a_finished_run_trained_otherwise_than_asked_is_kept_and_named(tmp_path, capsys):
    out = tmp_path / "suite"
    _fake_run(out, "focuspool", "l2")
    cell = suite.grid(["lift"], "Panda", [("focuspool", "l2")], [0])[0]
    suite.Suite(suite._parser().parse_args(["--out", str(out), "--preset", "cpu"])).check_recipe(cell)
    assert "warning" not in capsys.readouterr().err
    suite.Suite(suite._parser().parse_args(["--out", str(out), "--set", "optim.lr=1e-3"])).check_recipe(cell)
    assert "warning" not in capsys.readouterr().err  # YAML's "1e-3" is the config's 0.001
    asked = ["--out", str(out), "--preset", "smoke", "--set", "optim.lr=0.002", "ema.enabled=true"]
    suite.Suite(suite._parser().parse_args(asked)).check_recipe(cell)
    err = capsys.readouterr().err
    assert "lift_panda/focuspool_l2_s0 was trained with preset 'cpu' (asked: 'smoke'); optim.lr 0.001 (asked: 0.002)" \
        in err and "ema.enabled" not in err and "kept as it is" in err


def test_held_out_seeds_that_picked_best_are_refused(tmp_path):
    out = tmp_path / "suite"
    _fake_run(out, "focuspool", "l2", **{"eval.seed_start": 200040, "eval.every_epochs": 10})
    st = suite.Suite(suite._parser().parse_args(["--out", str(out)]))
    cell = suite.grid(["lift"], "Panda", [("focuspool", "l2")], [0])[0]
    assert "overlap the seeds 200040..200049 that pick `best` in training" in st.selection_overlap(cell)
    st.a.eval_seed_start = 300000
    assert st.selection_overlap(cell) is None
    # known before any training: refused at the start
    planned = suite.Suite(suite._parser().parse_args(["--out", str(out), "--set", "eval.seed_start=200045"]))
    with pytest.raises(ValueError, match="--set: the held-out seeds 200000..200049 overlap the seeds 200045"):
        planned.check_plan()
    suite.Suite(suite._parser().parse_args(["--out", str(out)])).check_plan()  # the defaults are apart


def test_bad_arguments_exit_2_naming_them(capsys):
    assert suite.main(["--methods", "maxpool", "--dry-run"]) == 2
    assert "unknown method 'maxpool'" in capsys.readouterr().err
    assert suite.main(["--data", "lift", "--dry-run"]) == 2
    assert "'lift' is not TASK=FILE" in capsys.readouterr().err
    # a key that names no task of the grid (a typo, another case) would quietly be scripted demos
    assert suite.main(["--tasks", "PickPlaceCan", "--data", "pickplace=x.hdf5", "--dry-run"]) == 2
    assert "--data names pickplace, which --tasks does not run (pickplacecan)" in capsys.readouterr().err
    assert suite.data_files(["PickPlaceCan=x.hdf5"]) == {"pickplacecan": "x.hdf5"}
    for bad, why in (("-1", "negative"), ("zero", "neither a stream number nor 'none'")):
        with pytest.raises(SystemExit) as exc:
            suite.main(["--noise-stream", bad, "--dry-run"])
        assert exc.value.code == 2 and why in capsys.readouterr().err


@pytest.mark.slow
def test_a_real_run_then_the_same_command_resumes(tmp_path, capsys):
    out = tmp_path / "suite"
    argv = ["--tasks", "lift", "--methods", "focuspool:l2", "--preset", "smoke", "--demos", "2",
            "--episodes", "1", "--workers", "1", "--out", str(out), "--cells", "none"]
    assert suite.main(argv) == 0
    first = capsys.readouterr().out
    assert "collect 2 lift demos" in first and "train lift_panda/focuspool_l2_s0" in first
    res = json.loads((out / "results.json").read_text())
    assert res["rows"][0]["episodes"] == 1 and res["cells"][0]["method"] == "focuspool"
    assert res["rows"][0]["arithmetic"] == "float32"  # read from the run's own checkpoint
    from training.provenance import code_version, short

    assert res["rows"][0]["trained_by"] == [short(code_version())]  # logged by the trainer as it started
    assert f"every run was trained by one version of model/, training/ and clients/ ({short(code_version())})" in (
        out / "results.md").read_text()
    assert (out / "results.png").stat().st_size > 0
    assert (out / "lift_panda" / "focuspool_l2_s0" / "train.done.json").is_file()

    # the same command again: every step is found done
    assert suite.main(argv) == 0
    again = capsys.readouterr().out
    assert "collect" not in again and "train lift" not in again and "evaluate" not in again

    # an evaluation that did not finish (no summary) is redone, and only it
    summary = out / "lift_panda" / "focuspool_l2_s0" / "eval_200000x1_noise0" / "summary.json"
    before = json.loads(summary.read_text())
    assert before["noise_stream"] == 0
    summary.unlink()
    assert suite.main(argv) == 0
    third = capsys.readouterr().out
    assert "evaluate lift_panda/focuspool_l2_s0" in third and "train lift" not in third
    # the same noise stream on the same seed: the same actions again, to the last digit
    after = json.loads(summary.read_text())
    assert after["executor"]["jerk_mean"] == before["executor"]["jerk_mean"]
    assert after["executor"]["step_m_mean"] == before["executor"]["step_m_mean"]


@pytest.mark.slow
def test_a_failed_cell_is_named_and_the_suite_exits_3(tmp_path, capsys):
    # a real training step that fails (the demo file is not HDF5): reported with its log,
    # the grid goes on, and the exit status says "some cells failed", not "a bug" (1)
    bad = tmp_path / "bad.hdf5"
    bad.write_text("not hdf5")
    out = tmp_path / "suite"
    rc = suite.main(["--tasks", "lift", "--data", f"lift={bad}", "--methods", "focuspool:l2", "--preset", "smoke",
                     "--episodes", "1", "--out", str(out), "--cells", str(tmp_path / "cells")])
    assert rc == suite.EXIT_CELLS_FAILED == 3
    err = capsys.readouterr().err
    assert "focuspool-suite: failed: train lift_panda/focuspool_l2_s0" in err and "exit 2" in err
    assert (out / "results.md").is_file()


def test_an_evaluated_cell_is_recorded_and_a_recorded_cell_is_skipped_and_reported(tmp_path, capsys):
    out, cells = tmp_path / "suite", tmp_path / "cells"
    run = _fake_run(out, "focuspool", "l2", successes=40)
    (run / "train.done.json").write_text("{}")
    (out / "data").mkdir()
    (out / "data" / "lift_panda.hdf5").write_bytes(b"")
    argv = ["--tasks", "lift", "--methods", "focuspool:l2", "--out", str(out), "--cells", str(cells)]
    st = suite.Suite(suite._parser().parse_args(argv))
    st._call = lambda *a: pytest.fail(f"nothing is left to run: {a}")
    assert st.run(suite.grid(["lift"], "Panda", [("focuspool", "l2")], [0])) == 0
    record = json.loads((cells / "lift_focuspool_l2.json").read_text())
    assert (record["successes"], record["episodes"], record["checkpoint_step"]) == (40, 50, 100)
    assert record["evaluation"] == {"seed_start": 200000, "episodes": 50, "noise_stream": 0, "sampler": None,
                                    "inference_steps": None}
    assert [e["seed"] for e in record["per_seed"]] == list(range(200000, 200050)) and not record["per_seed_lost"]
    assert record["train_config"]["policy"]["encoder"]["pooling"]["method"] == "focuspool" and record["cpu"]
    assert record["wall_s"]["evaluate"] is None  # evaluated before this command: its time is not known here

    # the machine changes: the run is gone, the record stays and stands in for it
    import shutil

    shutil.rmtree(out)
    capsys.readouterr()
    assert suite.main([*argv, "--dry-run"]) == 0
    assert "lift_panda/focuspool_l2_s0: committed" in capsys.readouterr().out
    again = suite.Suite(suite._parser().parse_args(argv))
    again._call = lambda *a: pytest.fail(f"a committed cell is not run again: {a}")
    assert again.run(suite.grid(["lift"], "Panda", [("focuspool", "l2")], [0])) == 0
    assert "committed in" in capsys.readouterr().out
    assert "| lift | Panda | focuspool | l2 | 1 | 40/50 = 80.0% |" in (out / "results.md").read_text()
    # another evaluation (unseeded noise) is another measurement: not skipped
    other = suite.Suite(suite._parser().parse_args([*argv, "--noise-stream", "none"]))
    assert other.committed(suite.grid(["lift"], "Panda", [("focuspool", "l2")], [0])[0]) is None


def _lost(method, stage, successes):
    return suite_cells.lost_record(
        suite_results.Cell("stack", "Panda", method, stage, 0), episodes=50, successes=successes,
        evaluation=suite_cells.protocol(200000, 50, 0), note="run lost with the machine", trained_steps=6150)


def test_a_lost_result_is_reported_with_its_counts_and_never_paired(tmp_path):
    cells = tmp_path / "cells"
    for record in (_lost("focuspool", "l2", 37), _lost("avgpool", "l4", 38)):
        suite_cells.write_record(cells, record)
    records = suite_cells.read_records(cells)
    table = suite_cells.render_table(records)
    # counts, no pairing: the gain's interval from the counts alone
    assert "| stack/Panda | 74.0% (l2) | 76.0% (avgpool l4) | -3% (-22% to +22%, unpaired) | - |" in table
    assert "Per-seed outcomes lost with their runs (counts only, never paired): stack/avgpool_l4, " in table
    doc = tmp_path / "results.md"
    doc.write_text("# Results\n\nby hand\n")
    suite_cells.write_table(doc, records)
    suite_cells.write_table(doc, records)  # a second time replaces the block, nothing else
    text = doc.read_text()
    assert text.startswith("# Results\n\nby hand\n") and text.count(suite_cells.TABLE_BEGIN) == 1
    assert suite.main(["--cells", str(cells), "--table", str(doc)]) == 0 and doc.read_text() == text


def test_a_record_that_is_not_whole_stops_the_suite_naming_the_file_and_field(tmp_path, capsys):
    cells = tmp_path / "cells"
    path = suite_cells.write_record(cells, _lost("avgpool", "l4", 38))
    record = json.loads(path.read_text())
    for broken, field in (({**record, "successes": None}, "'successes'"),
                          ({**record, "per_seed_lost": False}, "'per_seed' must list all 50"),
                          ({**record, "successes": 51}, "is not a count")):
        path.write_text(json.dumps(broken))
        assert suite.main(["--cells", str(cells), "--dry-run"]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and field in err
    path.write_text('{"schema": 1, "task": "st')  # cut off
    assert suite.main(["--cells", str(cells), "--dry-run"]) == 2
    assert "not JSON" in capsys.readouterr().err
    # a record being written is never read as one
    assert not list(cells.glob("*.partial"))


def test_commit_puts_the_record_alone_into_git(tmp_path):
    import subprocess

    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True,
                               text=True).stdout

    git("init", "-q")
    git("config", "user.email", "t@example.org")
    git("config", "user.name", "t")
    (tmp_path / "other.txt").write_text("staged, not the suite's")
    git("add", "other.txt")
    path = suite_cells.write_record(tmp_path / "docs" / "results" / "suite", _lost("avgpool", "l4", 38))
    assert suite_cells.git_commit_record(path, "suite: stack avgpool-l4") is None
    assert git("show", "--name-only", "--format=%s", "HEAD").split() == [
        "suite:", "stack", "avgpool-l4", "docs/results/suite/stack_avgpool_l4.json"]
    assert git("diff", "--cached", "--name-only").split() == ["other.txt"]  # still staged
