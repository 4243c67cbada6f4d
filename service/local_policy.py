"""An exported bundle, in this process, behind the clients' policy interface.

    policy = LocalBundlePolicy("bundles/lift_fp_l2")
    chunk = policy.act(Observation(images, state))

The same ``PolicyRuntime`` the server runs, without a server: for evaluating a bundle
closed-loop (``focuspool-sim --bundle``) and comparing it with the torch policy and
the served one on the same seeds.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from clients import layout
from clients.policy import Chunk, Observation, PolicySpec, Prefix

from .runtime import PolicyRuntime


class LocalBundlePolicy:
    def __init__(self, bundle: str | Path | PolicyRuntime, session_id: str = "local", **runtime_kwargs):
        self.runtime = bundle if isinstance(bundle, PolicyRuntime) else PolicyRuntime(bundle, **runtime_kwargs)
        self._own = not isinstance(bundle, PolicyRuntime)
        self.session_id = session_id
        self._reset_next = True

    @property
    def spec(self) -> PolicySpec:
        m = self.runtime.manifest
        return PolicySpec(
            name=m.name, cameras=tuple(self.runtime.cameras),
            image_hw={c.name: tuple(c.image_hw) for c in m.cameras},
            crop_hw={c.name: tuple(c.crop_hw) for c in m.cameras},
            state=tuple((s.key, s.dim) for s in m.state), horizon=m.horizon, n_action_steps=m.n_action_steps,
            n_obs_steps=m.n_obs_steps, trained=m.trained, version=self.runtime.version, action_dim=m.action.dim,
            prefix_conditioning=m.sampler.prefix if m.supports_prefix else None,
            robot=m.action.robot, action_frame=m.action.frame, rate_hz=m.action.rate_hz)

    def reset(self) -> None:
        self._reset_next = True

    def act(self, observation: Observation, noise: np.ndarray | None = None, prefix: Prefix | None = None) -> Chunk:
        t0 = time.perf_counter()
        res = self.runtime.act(self.session_id, observation.images, observation.state, noise=noise,
                               frame_id=observation.frame_id, reset=self._reset_next,
                               prefix=prefix,
                               history=None if observation.history is None else [
                                   (f.images, f.state) for f in observation.history])
        self._reset_next = False
        m = self.runtime.manifest
        timing = dict(res.timing)
        timing["round_trip_ms"] = (time.perf_counter() - t0) * 1e3
        return Chunk(actions=res.action, start=layout.action_start(m.n_obs_steps), n_steps=m.n_action_steps,
                     attention=dict(res.attention),
                     model={"name": m.name, "version": self.runtime.version, "trained": m.trained},
                     timing=timing, frame_id=res.frame_id, actions_sim7=res.action_sim7)

    def close(self) -> None:
        if self._own:
            self.runtime.close()
