"""Smoke runs of the service benchmarks (short, so that they keep working; the
performance targets themselves are not asserted: the shared CI cores make them noisy)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def test_transport_overhead_runs(tmp_path):
    out = tmp_path / "overhead.json"
    proc = subprocess.run([sys.executable, "benchmarks/transport_overhead.py", "--n", "30", "--warmup", "5",
                           "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode in (0, 1), proc.stderr[-2000:]  # 1: a target missed on a busy machine
    res = json.loads(out.read_text())
    for name in ("zenoh", "http", "http_json"):
        assert res[name]["n"] >= 10 and res[name]["overhead_ms"]["p50"] is not None
    assert "zenoh" in proc.stdout and "target" in proc.stdout and "load average" in proc.stdout


def test_serve_load_runs(tmp_path):
    out = tmp_path / "load.json"
    # Generous reply timeout and freshness limit: on a loaded 2-core CI machine, with the robot
    # processes starting beside the server, one slow reply says nothing about losing requests.
    # Lost, refused or unanswered requests still fail it.
    proc = subprocess.run([sys.executable, "benchmarks/serve_load.py", "--duration", "8", "--robots", "2",
                           "--reply-timeout", "5", "--server-args", "--max-age-s 5",
                           "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=240)
    report = json.loads(out.read_text())
    rows = {k: v for k, v in report.items() if "/" in k}
    assert set(rows) == {"http/http", "zenoh/query", "zenoh/stream"}, proc.stdout
    for name, r in rows.items():
        assert r["not_ok_outside_restart"] == 0, (name, r["not_ok_examples"])
        assert r["all_resumed"], (name, r["recovery_after_kill_s"])
    assert report["events"]["victim_http_exit"] == -9 and report["events"]["victim_zenoh_exit"] == -9
    assert len(report["load_average"]) == 2 and "load average" in proc.stdout
    assert proc.returncode == 0, proc.stdout[-2000:]


def test_sim_client_benchmark_runs(tmp_path):
    out = tmp_path / "sim.json"
    proc = subprocess.run([sys.executable, "benchmarks/sim_client.py", "--episodes", "1", "--max-steps", "20",
                           "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    runs = json.loads(out.read_text())["runs"]
    assert len(runs) == 4 and "http, wall clock" in runs and "zenoh stream, wall clock" in runs
    for name, s in runs.items():
        ex = s["executor"]
        assert s["failed_episodes"] == 0 and ex["chunks"] >= 2 and ex["round_trip_ms"]["p50"] > 0, name
    assert "underruns/min" in proc.stdout


def test_robots_benchmark_runs(tmp_path):
    out = tmp_path / "robots.json"
    proc = subprocess.run([sys.executable, "benchmarks/robots.py", "--counts", "1", "2", "--duration", "3",
                           "--warmup", "3", "--baseline-count", "1", "--json", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode in (0, 1), proc.stderr[-2000:]  # 1: no 8-robot row here, so never
    res = json.loads(out.read_text())
    assert [r["robots"] for r in res["rows"]] == [1, 2] and res["baseline"]["mode"] == "per_tick"
    for r in res["rows"]:
        assert r["chunks"] >= 2 * r["robots"] and r["rtt_ms"]["p50"] > 0 and r["tick_hz_per_robot"] > 2
    assert "largest robot count that holds" in proc.stdout


def test_frame_history_benchmark_runs():
    proc = subprocess.run([sys.executable, "benchmarks/frame_history.py", "--calls", "5"], cwd=ROOT,
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = {ln.split("|")[1].strip(): ln.split("|")[2].strip() for ln in proc.stdout.splitlines()
            if ln.startswith(("| server", "| request", "| tick"))}
    # frames encoded per request: the frame cache holds the previous request's frame (only the
    # first request encodes two), not the tick's
    encoded = {k: float(v) for k, v in rows.items()}
    assert encoded["server"] == 1.0 and encoded["tick"] == 2.0 and 1.0 <= encoded["request"] < 1.2, rows
    assert "tick / server" in proc.stdout and "load average" in proc.stdout


def test_the_lerobot_benchmark_without_lerobot_explains_the_setup_and_reports_nothing():
    try:
        import lerobot  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("lerobot imports in this interpreter: the benchmark would run it here")
    cmd = [sys.executable, "benchmarks/lerobot_peer.py", "--calls", "1"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--lerobot-python" in proc.stderr and "ratio:" not in proc.stdout, proc.stderr
    # an interpreter without lerobot given as the peer's: its failure is shown with the set-up, no figure
    proc = subprocess.run(cmd + ["--lerobot-python", sys.executable], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode != 0 and "the LeRobot side failed" in proc.stderr and "No module named" in proc.stderr
    assert "peer:" not in proc.stdout and "ours:" not in proc.stdout
