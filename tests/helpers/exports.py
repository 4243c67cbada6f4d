"""Small real policies and their exported bundles, shared by the export and prefix tests:
an export takes 20-30 s, so each (pooling, stage, head, prefix) bundle is exported once
per test session (``exported`` in conftest.py) and only read by the tests."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch

from model.config import EncoderConfig, HeadConfig, PolicyConfig, PoolingConfig
from model.policy import FocusPoolPolicy

#: rot6d is left as it is by the normaliser (identity); positions and the gripper are scaled
IDENTITY = [False] * 3 + [True] * 6 + [False]


def make_policy(pooling: str = "focuspool", stage: str = "l1", head: str = "diffusion") -> FocusPoolPolicy:
    """A randomly initialised policy (seed 0) with a 2-step sampler (the export unrolls
    every step: two keep it cheap and still a loop) and plausible normaliser ranges for a
    Panda-like workspace."""
    torch.manual_seed(0)
    cfg = PolicyConfig(
        encoder=EncoderConfig(stage=stage, pooling=PoolingConfig(method=pooling)),
        head=HeadConfig(kind=head, sampler="flow" if head == "flow" else "ddim", down_dims=(32, 64, 128),
                        inference_steps=2),
    )
    policy = FocusPoolPolicy(cfg)
    action = {"min": [-0.3, -0.3, 0.8] + [-1] * 6 + [-1.0], "max": [0.3, 0.3, 1.2] + [1] * 6 + [1.0],
              "identity": IDENTITY}
    state = {**action, "min": action["min"][:9] + [0.0], "max": action["max"][:9] + [0.08]}
    policy.set_normalizer({"state": state, "action": action})
    return policy.eval()


Exported = Callable[..., tuple[FocusPoolPolicy, Path]]


def exporter(root_factory: Callable[[str], Path]) -> Exported:
    """``get(pooling, stage, head, prefix=True)``: make_policy's policy and its bundle,
    exported on first use."""
    from training.export import export_bundle

    made: dict[tuple, tuple[FocusPoolPolicy, Path]] = {}

    def get(pooling: str = "focuspool", stage: str = "l1", head: str = "diffusion", *,
            prefix: bool = True) -> tuple[FocusPoolPolicy, Path]:
        key = (pooling, stage, head, prefix)
        if key not in made:
            policy = make_policy(pooling, stage, head)
            name = "-".join([pooling, stage, head] + ([] if prefix else ["plain"]))
            made[key] = (policy, export_bundle(policy, root_factory("bundles") / name, name=name, trained=False,
                                               prefix=prefix))
        return made[key]

    return get
