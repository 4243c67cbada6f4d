"""Latency percentiles for the benchmarks: ``clients.stats``' definition (numpy's linear
interpolation), with p50/p90/p99 as the benchmarks' default.

``clients/stats.py`` needs numpy alone, so this loads under any interpreter that runs a
benchmark script, LeRobot's own virtualenv included (``benchmarks/lerobot_peer.py``),
where the project is not installed: the checkout's root goes on the path for it.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

try:
    from clients import stats
except ImportError:  # an interpreter without the project installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from clients import stats

percentile = stats.percentile


def percentiles(values: Sequence[float], ps: Iterable[float] = (50, 90, 99), digits: int | None = None
                ) -> dict[str, float | None]:
    """``{"p50": ..., "p90": ..., "p99": ...}`` for ``ps``, rounded to ``digits`` if given;
    None for each when there are no values."""
    return stats.percentiles(values, ps, digits=digits)
