"""Checks made before the arm moves, each refusing with a message that names the
setting at fault (``GuardError``, a ``ValueError``: the command line exits 2).

- :func:`check_model_fits`: the served model was trained for this robot, in this
  backend's frame, at this control rate (the bundle's ``action.robot``,
  ``action.frame`` and ``action.rate_hz``). A model of another robot or frame would
  still produce poses, just the wrong ones: the shipped Panda model's world-frame
  targets (z 0.82-1.03 m) would all be clipped to the top of a base-frame box.
"""

from __future__ import annotations

from ..policy import PolicySpec


class GuardError(ValueError):
    """A start-up check failed; nothing has moved."""


def control_rate(spec: PolicySpec, asked: float | None) -> float:
    """The control rate to run at: the model's own (``action.rate_hz``) unless asked
    otherwise; asking for another one is refused, since the chunk rows are spaced at
    the training rate and would play faster or slower than they were shown."""
    if asked is not None and not asked > 0:
        raise GuardError(f"--rate must be positive, got {asked}")
    if spec.rate_hz is None:
        return 10.0 if asked is None else float(asked)
    if asked is not None and abs(float(asked) - spec.rate_hz) > 1e-6:
        raise GuardError(f"--rate {asked:g} Hz differs from the model's control rate (action.rate_hz "
                         f"{spec.rate_hz:g} Hz of bundle {spec.name!r}); leave --rate out to run at the model's rate")
    return float(spec.rate_hz)


def check_model_fits(spec: PolicySpec, robot: str, frame: str) -> None:
    """The model's robot and action frame against the backend's."""
    if spec.robot is None:
        raise GuardError(f"bundle {spec.name!r} does not say which robot it was trained for (action.robot is "
                         "missing: exported before focuspool recorded it); re-export it from its checkpoint with "
                         "this version's focuspool-export")
    if spec.robot.lower() != robot.lower():
        raise GuardError(f"bundle {spec.name!r} was trained for the {spec.robot} (action.robot), not the {robot}: "
                         "its poses would mean nothing on this arm. Serve a model trained on this robot's "
                         "demonstrations (docs/xarm.md)")
    if spec.action_frame != frame:
        raise GuardError(f"bundle {spec.name!r} acts in the {spec.action_frame!r} frame (action.frame), this arm in "
                         f"its {frame!r} frame; its targets would land elsewhere. Train on recordings in the arm's "
                         "frame (focuspool-xarm record, or focuspool-collect --through xarm)")
