"""Diffusion Policy's sequence sampler, as index arithmetic only.

A sample is one window of ``horizon`` consecutive frames of one episode. Its
first ``n_obs_steps`` (To) frames are the observations, the last of which is the
current frame t; the ``horizon`` actions start at the window's first frame,
t - To + 1. Windows may hang over either episode edge by up to
``pad_before = To - 1`` frames before the start and ``pad_after =
n_action_steps - 1`` frames after the end; an overhanging frame repeats the
episode's first / last frame (and action), i.e. indices are clipped.

Window starts of an episode of length L run from ``-pad_before`` to
``L - horizon + pad_after``, so an episode gives ``L - horizon + pad_before +
pad_after + 1`` samples (L - 7 with the defaults); t runs over
``0 .. L - n_action_steps``, so the ``n_action_steps`` actions a policy executes
from t on are always real ones. Episodes too short for any window give none.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


class SequenceSampler:
    def __init__(
        self,
        episode_lengths: Sequence[int],
        n_obs_steps: int = 2,
        horizon: int = 16,
        n_action_steps: int = 8,
        pad_before: int | None = None,
        pad_after: int | None = None,
    ):
        if not 1 <= n_obs_steps <= horizon:
            raise ValueError(f"need 1 <= n_obs_steps <= horizon, got {n_obs_steps}, {horizon}")
        if not 1 <= n_action_steps <= horizon - n_obs_steps + 1:
            raise ValueError(
                f"need 1 <= n_action_steps <= horizon - n_obs_steps + 1, got {n_action_steps}"
            )
        self.n_obs_steps = n_obs_steps
        self.horizon = horizon
        self.n_action_steps = n_action_steps
        self.pad_before = n_obs_steps - 1 if pad_before is None else pad_before
        self.pad_after = n_action_steps - 1 if pad_after is None else pad_after
        self.lengths = np.asarray(episode_lengths, dtype=np.int64)
        # offsets[e] is the first row of episode e in the concatenated frame arrays.
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        episodes, starts = [], []
        for e, L in enumerate(self.lengths):
            first = -self.pad_before
            last = int(L) - horizon + self.pad_after
            if last >= first:
                s = np.arange(first, last + 1, dtype=np.int64)
                starts.append(s)
                episodes.append(np.full_like(s, e))
        self.episode = np.concatenate(episodes) if episodes else np.zeros(0, np.int64)
        self.start = np.concatenate(starts) if starts else np.zeros(0, np.int64)

    def __len__(self) -> int:
        return int(self.episode.shape[0])

    def current_frame(self, i: int) -> int:
        """Episode-local index of the current observation t of sample i."""
        return int(self.start[i]) + self.n_obs_steps - 1

    def local_frames(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Episode-local (obs frames (To,), action frames (horizon,)) of sample i."""
        L = int(self.lengths[self.episode[i]])
        s = int(self.start[i])
        obs = np.clip(np.arange(s, s + self.n_obs_steps), 0, L - 1)
        act = np.clip(np.arange(s, s + self.horizon), 0, L - 1)
        return obs, act

    def frames(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`local_frames`, as rows of the concatenated frame arrays."""
        obs, act = self.local_frames(i)
        off = int(self.offsets[self.episode[i]])
        return obs + off, act + off
