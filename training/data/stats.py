"""Normaliser statistics for the 10-d state and action.

Per dimension min / max over the training split, and an ``identity`` mask: the
rot6d dimensions (3..8) are left as they are (they already lie in [-1, 1]),
everything else is min-max scaled to [-1, 1] by the model's Normalizer. A
dimension whose range is below ``range_eps`` (constant in the data) gets its
range widened to ``[mid - 1, mid + 1]``: it then normalises to ``x - mid``
(0 on the training data) instead of dividing by ~0.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .reader import ROT6D_SLICE, Episode

RANGE_EPS = 1e-4


def identity_mask(dim: int = 10) -> np.ndarray:
    mask = np.zeros(dim, dtype=bool)
    mask[ROT6D_SLICE] = True
    return mask


def minmax_stats(x: np.ndarray, identity: np.ndarray, range_eps: float = RANGE_EPS) -> dict[str, np.ndarray]:
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"need a non-empty (N, D) array, got shape {x.shape}")
    lo = x.min(axis=0).astype(np.float64)
    hi = x.max(axis=0).astype(np.float64)
    flat = (hi - lo) < range_eps
    mid = (hi + lo) / 2
    lo[flat] = mid[flat] - 1.0
    hi[flat] = mid[flat] + 1.0
    return {"min": lo.astype(np.float32), "max": hi.astype(np.float32), "identity": identity.copy()}


def compute_stats(episodes: Sequence[Episode], range_eps: float = RANGE_EPS) -> dict[str, dict[str, np.ndarray]]:
    """``{"state": {"min", "max", "identity"}, "action": {...}}`` over ``episodes``.

    Pass the training split's episodes. min / max are float32 (10,), identity bool (10,).
    """
    if not episodes:
        raise ValueError("no episodes to compute statistics over")
    state = np.concatenate([e.state for e in episodes])
    action = np.concatenate([e.action for e in episodes])
    return {
        "state": minmax_stats(state, identity_mask(state.shape[1]), range_eps),
        "action": minmax_stats(action, identity_mask(action.shape[1]), range_eps),
    }


def stats_to_lists(stats: dict) -> dict:
    """The same dict with plain Python lists (for JSON / a bundle manifest)."""
    return {k: {kk: np.asarray(vv).tolist() for kk, vv in v.items()} for k, v in stats.items()}
