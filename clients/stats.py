"""Small statistics for reports: the Wilson interval of a success rate, the exact McNemar
test of two methods paired on the same episodes, intervals of the ratio of two success
rates (independent or paired), percentiles."""

from __future__ import annotations

import math
from typing import Iterable, Sequence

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


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for two methods run on the same episodes, from the
    discordant pairs only: ``only_a`` episodes that A solved and B did not, ``only_b`` the
    reverse. Under "no difference" each discordant pair goes either way with chance 1/2."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def rate_ratio_interval(k_a: int, n_a: int, k_b: int, n_b: int, z: float = 1.96) -> tuple[float, float] | None:
    """The interval (95% at the default ``z``) of (k_a/n_a) / (k_b/n_b) for two independent
    samples, by Katz's log method: the log ratio's variance is 1/k_a - 1/n_a + 1/k_b - 1/n_b.

    A side that solved every episode would give that side no variance at all (both doing
    so, an interval of width zero), so then 0.5 is added to every success and failure
    count. None where either side has no success: the log ratio is unbounded."""
    if min(k_a, k_b) < 0 or k_a > n_a or k_b > n_b:
        raise ValueError(f"counts must satisfy 0 <= k <= n, got {k_a}/{n_a} and {k_b}/{n_b}")
    if min(k_a, k_b) == 0:
        return None
    ka, na, kb, nb = float(k_a), float(n_a), float(k_b), float(n_b)
    if k_a == n_a or k_b == n_b:
        ka, na, kb, nb = ka + 0.5, na + 1, kb + 0.5, nb + 1
    log_ratio = math.log((ka / na) / (kb / nb))
    half = z * math.sqrt(1 / ka - 1 / na + 1 / kb - 1 / nb)
    return math.exp(log_ratio - half), math.exp(log_ratio + half)


def paired_rate_ratio_interval(both: int, only_a: int, only_b: int, z: float = 1.96
                               ) -> tuple[float, float] | None:
    """The interval (95% at the default ``z``) of A's success rate over B's when both ran
    the same episodes: ``both`` solved by each, ``only_a`` by A alone, ``only_b`` by B alone
    (the episodes neither solved cancel). The delta method on the multinomial counts gives
    the log ratio's variance as (only_a + only_b) / ((both + only_a)(both + only_b)):
    agreement between the two narrows the interval, which is what pairing buys.

    With no discordant episode that variance is zero, which would claim the ratio exactly;
    then 0.5 is added to each of the three counts. None where either side has no success."""
    if min(both, only_a, only_b) < 0:
        raise ValueError(f"counts must not be negative, got {both}, {only_a}, {only_b}")
    if min(both + only_a, both + only_b) == 0:
        return None
    c, x, y = float(both), float(only_a), float(only_b)
    if x + y == 0:
        c, x, y = c + 0.5, 0.5, 0.5
    a, b = c + x, c + y
    log_ratio = math.log(a / b)
    half = z * math.sqrt((x + y) / (a * b))
    return math.exp(log_ratio - half), math.exp(log_ratio + half)


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0-100) of a non-empty sequence, numpy's linear interpolation."""
    if len(values) == 0:  # len, not truth: numpy arrays are welcome
        raise ValueError("percentile of no values")
    if not 0 <= q <= 100:
        raise ValueError(f"q must be within 0..100, got {q}")
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def percentiles(values: Iterable[float], qs: Iterable[float] = (50, 99), digits: int | None = None
                ) -> dict[str, float | None]:
    """``{"p50": ..., "p99": ...}`` for ``qs``, rounded to ``digits`` if given; None for
    each when there are no values (a run that measured nothing says so, not 0)."""
    v = np.asarray(list(values), dtype=np.float64)
    out: dict[str, float | None] = {}
    for q in qs:
        value = percentile(v, q) if v.size else None
        out[f"p{q:g}"] = value if value is None or digits is None else round(value, digits)
    return out
