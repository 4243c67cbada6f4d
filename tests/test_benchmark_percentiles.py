"""benchmarks/percentiles.py, the one percentile definition the benchmarks report: numpy's
linear interpolation, its names, its rounding and its answer to no values."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from percentiles import percentile, percentiles  # noqa: E402


@pytest.mark.parametrize("n", [1, 2, 7, 100])
def test_percentile_is_numpys_linear_interpolation(n):
    values = list(np.random.default_rng(n).standard_normal(n))
    for q in (0, 10, 50, 90, 99, 100):
        assert percentile(values, q) == pytest.approx(float(np.percentile(values, q)), abs=1e-12)


def test_percentiles_names_rounds_and_reports_nothing_measured_as_none():
    assert percentiles([4.0, 1.0, 3.0, 2.0], (50, 99), digits=2) == {"p50": 2.5, "p99": 3.97}
    assert percentiles(np.array([4.0, 1.0, 3.0, 2.0]), digits=1) == {"p50": 2.5, "p90": 3.7, "p99": 4.0}
    assert percentiles([], (50, 90)) == {"p50": None, "p90": None}
    with pytest.raises(ValueError, match="q must be within"):
        percentile([1.0], 101)
