"""Chunk maths shared by the clients, the server and training: the committed prefix of a
chunk (Real-Time Chunking) and where it sits among the chunk's rows.

A chunk has ``horizon`` rows; row ``start`` (``n_obs_steps - 1``) is the observation's
tick. A :class:`Prefix` holds the actions already committed for that tick and the ticks
after it; :meth:`Prefix.placed` puts them at their rows with the guidance weights the
sampler takes (docs/protocol.md, "Prefix").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: ``hard``: only the first ``steps`` rows are imposed; ``soft``: the rows after them are
#: imposed with weights decaying to 0 at the prefix's end (Real-Time Chunking)
PREFIX_SCHEDULES = ("hard", "soft")


@dataclass
class Prefix:
    """Prefix-conditioned sampling (Real-Time Chunking): the actions the robot has
    already committed to, for the observation's tick and the ticks after it
    (``actions`` (rows, action_dim), the chunk layout), and how many of them will
    execute before the new chunk can take over (``steps``, the expected delay in
    ticks). ``schedule``: ``hard`` imposes only those rows, ``soft`` the later ones
    too, with weights decaying to 0 (:func:`prefix_weights`).

    A server takes the fields as they came off the wire and checks each, naming it
    (``prefix``, ``prefix_steps``, ``prefix_schedule``)."""

    actions: np.ndarray
    steps: int
    schedule: str = "soft"

    def placed(self, horizon: int, start: int) -> tuple[np.ndarray, np.ndarray]:
        """The prefix at its chunk rows (row ``start`` is the observation's tick): the
        (horizon, action_dim) target and the (horizon,) weights the sampler takes."""
        actions = np.asarray(self.actions, np.float32)
        target = np.zeros((horizon, actions.shape[1]), np.float32)
        weight = np.zeros(horizon, np.float32)
        target[start:start + len(actions)] = actions
        weight[start:start + len(actions)] = prefix_weights(len(actions), int(self.steps), self.schedule)
        return target, weight


def prefix_weights(rows: int, steps: int, schedule: str) -> np.ndarray:
    """Per-row guidance weights of a ``rows``-long prefix whose first ``steps`` rows
    execute before the new chunk takes over: 1 for those (they will happen whatever
    the new chunk says); after them, ``hard`` imposes nothing (0) and ``soft`` decays
    as Real-Time Chunking's mask does (Black et al. 2025, eq. 5),
    ``c (e^c - 1) / (e - 1)`` with ``c = (rows - i) / (rows - steps + 1)``, reaching 0
    at the prefix's end."""
    if schedule not in PREFIX_SCHEDULES:
        raise ValueError(f"prefix schedule must be one of {PREFIX_SCHEDULES}, got {schedule!r}")
    if not 0 <= steps <= rows:
        raise ValueError(f"prefix steps {steps} not in [0, {rows}]")
    w = np.zeros(rows, np.float32)
    w[:steps] = 1.0
    if schedule == "soft":
        i = np.arange(steps, rows)
        c = (rows - i) / (rows - steps + 1)
        w[steps:] = c * np.expm1(c) / math.expm1(1.0)
    return w
