"""The trainer's torch policy behind the clients' policy interface (``clients.policy``).

It crops, stacks the last ``n_obs_steps`` frames and samples exactly as the policy
server does with an exported bundle (same crop origin, same history rule: the first
frame of an episode fills the history), so evaluation, the simulator client and the
robot clients can swap a checkpoint for a server without changing anything else.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any, Mapping

import numpy as np
import torch

from clients import layout
from clients.policy import Chunk, Observation, PolicySpec, Prefix
from model.policy import FocusPoolPolicy
from service.runtime import crop_chw


class TorchPolicy:
    """``reset`` / ``act`` for a :class:`model.policy.FocusPoolPolicy` (in eval mode)."""

    def __init__(
        self, policy: FocusPoolPolicy, name: str = "torch", state_keys: tuple[tuple[str, int], ...] | None = None
    ):
        from clients.layout import STATE_LAYOUT

        self.policy = policy.eval()
        self.cfg = policy.cfg
        self.name = name
        self.state_keys = tuple(state_keys or STATE_LAYOUT)
        if sum(d for _, d in self.state_keys) != self.cfg.state_dim:
            raise ValueError(f"state keys {self.state_keys} do not add up to the policy's state_dim "
                             f"{self.cfg.state_dim}")
        self.history: deque = deque(maxlen=self.cfg.n_obs_steps)
        self._image_hw: dict[str, tuple[int, int]] = {}

    @property
    def spec(self) -> PolicySpec:
        crop = tuple(self.cfg.encoder.image_hw)
        cams = tuple(self.cfg.encoder.cameras)
        return PolicySpec(name=self.name, cameras=cams, image_hw=dict(self._image_hw),
                          crop_hw={c: crop for c in cams}, state=self.state_keys, horizon=self.cfg.horizon,
                          n_action_steps=self.cfg.n_action_steps, n_obs_steps=self.cfg.n_obs_steps,
                          action_dim=self.cfg.action_dim,
                          prefix_conditioning=self.policy.prefix_kind)

    def reset(self) -> None:
        self.history.clear()

    def close(self) -> None:
        pass

    def _state(self, state: Mapping[str, Any] | np.ndarray) -> torch.Tensor:
        if isinstance(state, Mapping):
            vec = np.concatenate([np.asarray(state[k], np.float32).reshape(-1) for k, _ in self.state_keys])
        else:
            vec = np.asarray(state, np.float32).reshape(-1)
        if vec.shape != (self.cfg.state_dim,):
            raise ValueError(f"state must have {self.cfg.state_dim} numbers, got {vec.shape}")
        return torch.from_numpy(vec)

    def _frame(self, obs: Observation) -> dict[str, Any]:
        ch, cw = self.cfg.encoder.image_hw
        images = {}
        for cam in self.cfg.encoder.cameras:
            img = obs.images[cam]
            self._image_hw[cam] = tuple(img.shape[:2])
            images[cam] = torch.from_numpy(crop_chw(img, (ch, cw)))
        return {"images": images, "state": self._state(obs.state)}

    def act(self, observation: Observation, noise: np.ndarray | None = None, prefix: Prefix | None = None) -> Chunk:
        t0 = time.perf_counter()
        if observation.history is not None:  # the caller's frames: the stored history stays as it is
            frames = [self._frame(o) for o in observation.frames(self.cfg.n_obs_steps)]
        else:
            layout.observe(self.history, self._frame(observation), self.cfg.n_obs_steps)
            frames = list(self.history)
        # The policy may live on a GPU (evaluation inside a CUDA training run).
        device = next(self.policy.parameters()).device
        cams = self.cfg.encoder.cameras
        batch = {
            "images": {c: torch.stack([f["images"][c] for f in frames])[None].to(device) for c in cams},
            "state": torch.stack([f["state"] for f in frames])[None].to(device),
        }
        nz = None if noise is None else torch.as_tensor(np.asarray(noise, np.float32))[None].to(device)
        guide = None
        if prefix is not None:
            target, weight = prefix.placed(self.cfg.horizon, layout.action_start(self.cfg.n_obs_steps))
            guide = (torch.from_numpy(target)[None].to(device), torch.from_numpy(weight)[None].to(device))
        action, attention = self.policy.predict_action(batch, noise=nz, prefix=guide)
        ms = (time.perf_counter() - t0) * 1e3
        return Chunk(
            actions=action[0].float().cpu().numpy(),
            start=layout.action_start(self.cfg.n_obs_steps),
            n_steps=self.cfg.n_action_steps,
            attention={c: a[0, -1].float().cpu().numpy() for c, a in attention.items()},
            model={"name": self.name, "trained": None},
            timing={"inference_ms": ms, "round_trip_ms": ms},
            frame_id=observation.frame_id,
        )


def torch_policy_from_state(cfg_json: dict, weights: dict, threads: int | None = 1) -> TorchPolicy:
    """Build a :class:`TorchPolicy` from plain data (for simulator worker processes)."""
    from model.config import PolicyConfig

    if threads:
        torch.set_num_threads(threads)
    policy = FocusPoolPolicy(PolicyConfig.model_validate(cfg_json))
    policy.load_state_dict(weights)
    return TorchPolicy(policy)
