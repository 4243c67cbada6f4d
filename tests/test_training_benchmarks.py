"""benchmarks/train_throughput.py --speedup, run once small: the line it prints per row
and the record it writes (the speed-up itself is not asserted: shared cores are noisy)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # a few real training steps of the cpu preset

ROOT = Path(__file__).resolve().parents[1]


def test_the_speedup_benchmark_prints_each_row_and_writes_its_record(tmp_path):
    out = tmp_path / "speedup.json"
    proc = subprocess.run([sys.executable, "benchmarks/train_throughput.py", "--speedup", "--methods", "focuspool",
                           "--stages", "l2", "--steps", "2", "--precision", "float32", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert re.search(r"^CPU: .+; bf16 units: .+; \d+ threads", proc.stdout, re.M), proc.stdout
    line = re.search(r"^train speed-up: method=focuspool stage=l2 x=(\d+\.\d\d) \(float32 (\d+\.\d\d) s; "
                     r"reference (\d+\.\d\d) s; rounds (\d+\.\d\d), (\d+\.\d\d); "
                     r"convolutions (\d+)% of the step, ceiling x(\d+\.\d\d)\)$", proc.stdout, re.M)
    assert line, proc.stdout
    record = json.loads(out.read_text())
    assert record["precision"] == "float32" and record["steps_a_round"] == 2
    assert record["cpu"] and isinstance(record["bf16_units"], list) and record["load_before"] >= 0
    assert len(record["code"]["source_sha256"]) == 64
    (row,) = record["rows"]
    assert (row["method"], row["stage"]) == ("focuspool", "l2")
    # the printed ratio is the record's, and it is the reference's time over the optimised one
    assert row["x"] == pytest.approx(row["reference_s"] / row["optimised_s"])
    assert float(line.group(1)) == pytest.approx(row["x"], abs=0.006)
    assert len(row["rounds"]) == 2 and all(r > 0 for r in row["rounds"])
    # the ceiling: the reference step over the optimised step's convolution seconds; a
    # cpu-preset step has some (the ResNet trunk is convolutions), and not all of it is
    assert 0 < row["convolution_share"] < 1
    assert row["ceiling_x"] == pytest.approx(row["reference_s"] / (row["convolution_share"] * row["optimised_s"]))
    assert row["ceiling_x"] > row["x"]
    assert int(line.group(6)) == round(100 * row["convolution_share"])
    assert float(line.group(7)) == pytest.approx(row["ceiling_x"], abs=0.006)
