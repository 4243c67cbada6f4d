"""The one policy interface: ``reset()`` and ``act(observation) -> Chunk``.

Everything that produces action chunks implements it: the remote clients
(``clients.remote``: HTTP, Zenoh query, Zenoh stream), the local bundle runtime
(``service.local_policy.LocalBundlePolicy``) and the trainer's torch policy
(``training.torch_policy.TorchPolicy``). Everything that consumes chunks takes any
of them: the chunk executor, the simulator episodes behind ``focuspool-sim`` and
``focuspool-eval``, and the robot clients.

The model conditions on its last ``n_obs_steps`` (To) frames. They reach it one of two
ways (docs/protocol.md, "History"):

- **sent with the request** (``Observation.history`` set; the executor does it by
  default, ``clients.executor``'s ``frames``): the caller sends the earlier frames
  with every request, those of its earlier requests or of the last control ticks.
  The request carries everything, so any server replica can answer it and nothing
  is lost when one dies;
- **kept by the policy** (``history`` None): the policy (or its server) remembers the
  frames of earlier ``act`` calls, which are then a request apart.

``reset()`` starts a new episode either way. Policies are not thread-safe; the
executor calls one from one thread at a time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from . import layout
from .chunks import Prefix  # noqa: F401  (part of the policy interface: act(..., prefix=Prefix(...)))


@dataclass
class Observation:
    """One robot observation, as the robot measured it.

    ``images``: camera -> uint8 (H, W, 3) RGB, upright, the full frame (the policy
    crops it); ``state``: key -> values in raw units (``eef_pos``, ``eef_rot6d``,
    ``gripper`` for the project's models) or one flat vector in the model's order;
    ``timestamp``: wall clock (Unix seconds) at capture, which the server checks
    against ``max_age_s``; ``frame_id``: the camera frame counter (a repeated id is
    a retry of the same frame, docs/protocol.md); ``history``: earlier observations of
    this robot (of the previous requests or ticks), oldest first, at most To - 1 of them (fewer at an episode's
    start: the oldest one given then fills the earlier slots, as training pads an
    episode's start), or None to let the policy keep the history itself."""

    images: dict[str, np.ndarray]
    state: Mapping[str, Any] | np.ndarray
    timestamp: float = field(default_factory=time.time)
    frame_id: int | None = None
    history: tuple["Observation", ...] | None = None

    def frames(self, n_obs_steps: int) -> list["Observation"]:
        """The To frames the model sees for this observation, oldest first: the given
        history padded at the front with its oldest frame, then this one. Only for an
        observation that carries its history."""
        if self.history is None:
            raise ValueError("this observation carries no history (the policy keeps it)")
        return layout.pad_frames([*self.history, self], n_obs_steps)



@dataclass
class Chunk:
    """One action chunk and what came with it.

    ``actions`` is the whole predicted sequence (horizon, action_dim), absolute
    ``pos | rot6d | gripper`` for the project's models; the rows to execute are
    ``actions[start : start + n_steps]`` (``executable``), row ``start`` being the
    action for the observation's own instant. ``timing`` holds the server's stage
    times (docs/protocol.md section 4) where there is a server, plus
    ``round_trip_ms``, the time ``act`` took as the caller saw it."""

    actions: np.ndarray
    start: int
    n_steps: int
    attention: dict[str, np.ndarray] = field(default_factory=dict)
    model: dict[str, Any] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)
    frame_id: int | None = None
    actions_sim7: np.ndarray | None = None

    @property
    def executable(self) -> np.ndarray:
        return self.actions[self.start:self.start + self.n_steps]


@dataclass(frozen=True)
class PolicySpec:
    """What a caller needs to know to feed a policy and to draw its attention: the
    cameras with their full frame and centre-crop sizes, the state keys with their
    sizes, and the chunk geometry."""

    name: str
    cameras: tuple[str, ...]
    image_hw: dict[str, tuple[int, int]]
    crop_hw: dict[str, tuple[int, int]]
    state: tuple[tuple[str, int], ...]
    horizon: int
    n_action_steps: int
    trained: bool | None = None
    #: the model's observed frames To (the manifest's ``n_obs_steps``)
    n_obs_steps: int = 1
    version: str | None = None
    action_dim: int = 10
    #: how the model takes a :class:`Prefix` (the manifest's ``sampler.prefix``), or None
    prefix_conditioning: str | None = None
    #: the manifest's ``action.robot``, ``action.frame`` and ``action.rate_hz``: the robot
    #: the model was trained for, the frame of its poses and its chunk rows' spacing
    #: (robot and rate None where the bundle predates them)
    robot: str | None = None
    action_frame: str = "world"
    rate_hz: float | None = None

    @classmethod
    def from_model_info(cls, info: Mapping[str, Any]) -> "PolicySpec":
        """From the JSON of ``GET /v1/model`` (or the ``focuspool/<ns>/model`` queryable)."""
        manifest = info.get("manifest") or {}
        model = info.get("model") or {}
        action = manifest.get("action") or {}
        cams = manifest.get("cameras") or []
        return cls(
            name=str(model.get("name", manifest.get("name", "?"))),
            cameras=tuple(c["name"] for c in cams) or tuple(model.get("cameras", ())),
            image_hw={c["name"]: tuple(c["image_hw"]) for c in cams},
            crop_hw={c["name"]: tuple(c["crop_hw"]) for c in cams},
            state=tuple((s["key"], int(s["dim"])) for s in model.get("state", manifest.get("state", []))),
            horizon=int(model.get("horizon", manifest.get("horizon", 0))),
            n_action_steps=int(model.get("n_action_steps", manifest.get("n_action_steps", 0))),
            n_obs_steps=int(model.get("n_obs_steps", manifest.get("n_obs_steps", 1))),
            trained=info.get("trained", model.get("trained")),
            version=model.get("version"),
            action_dim=int(model.get("action_dim", action.get("dim", 10))),
            prefix_conditioning=model.get("prefix_conditioning") or (manifest.get("sampler") or {}).get("prefix"),
            robot=action.get("robot"),
            action_frame=str(action.get("frame") or "world"),
            rate_hz=None if action.get("rate_hz") is None else float(action["rate_hz"]),
        )


@runtime_checkable
class Policy(Protocol):
    """reset / act, plus the spec and close that every implementation has."""

    def reset(self) -> None:
        """Start a new episode: the next ``act`` begins a fresh observation history."""

    def act(self, observation: Observation, noise: np.ndarray | None = None, prefix: Prefix | None = None) -> Chunk:
        """One observation in, one chunk out. ``noise`` (horizon, action_dim), when
        given, is the sampler's initial sample (for like-for-like comparisons);
        ``prefix``, for a model whose spec has ``prefix_conditioning``, the committed
        actions the chunk must continue."""

    @property
    def spec(self) -> PolicySpec:
        ...

    def close(self) -> None:
        ...


def noise_stream(stream: int, seed: int, spec: PolicySpec):
    """``noise_fn(tick)`` for the executor: the sampler's initial noise of the chunk
    requested at ``tick`` of episode ``seed``, drawn from ``stream``. The same
    (stream, seed, tick) gives the same noise to any policy, so a torch policy, a
    local bundle and a served bundle can be compared like for like."""
    shape = (int(spec.horizon), int(spec.action_dim))

    def noise_fn(tick: int) -> np.ndarray:
        return np.random.default_rng([int(stream), int(seed), int(tick)]).standard_normal(shape, dtype=np.float32)

    return noise_fn


class PolicyUnavailable(RuntimeError):
    """The policy could not produce chunks any more (server gone, repeated failures)."""
