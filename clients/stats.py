"""Small statistics for reports: the Wilson interval of a success rate, percentiles."""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval for a success rate (sensible at 0 and n successes)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def percentiles(values: Iterable[float], qs: Iterable[float] = (50, 99)) -> dict[str, float | None]:
    """``{"p50": ..., "p99": ...}`` (None for no values)."""
    v = np.asarray(list(values), dtype=np.float64)
    return {f"p{q:g}": (float(np.percentile(v, q)) if v.size else None) for q in qs}
