"""Latency percentiles, the one definition every benchmark reports.

Imports numpy only, so that it loads under any interpreter that runs a benchmark script,
LeRobot's own virtualenv included (``benchmarks/lerobot_peer.py``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0-100) of a non-empty sequence, numpy's linear interpolation."""
    if len(values) == 0:  # len, not truth: numpy arrays are welcome
        raise ValueError("percentile of no values")
    if not 0 <= q <= 100:
        raise ValueError(f"q must be within 0..100, got {q}")
    return float(np.percentile(np.asarray(values, dtype=float), q))


def percentiles(values: Sequence[float], ps: Iterable[float] = (50, 90, 99), digits: int | None = None
                ) -> dict[str, float | None]:
    """``{"p50": ..., "p90": ..., "p99": ...}`` for ``ps``, rounded to ``digits`` if given;
    None for each when there are no values (a run that measured nothing says so, not 0)."""
    out: dict[str, float | None] = {}
    for p in ps:
        value = percentile(values, p) if len(values) else None
        out[f"p{p:g}"] = value if value is None or digits is None else round(value, digits)
    return out
