"""Which DDIM timesteps keep a checkpoint's actions? An offline check on a demo file.

For each schedule (``--schedules "80,60,40,20,0" "80,40" ...``: the timesteps, first to
last, evenly spaced below the first as ``focuspool-export --steps K --ddim-start T``
spaces them), the policy predicts each window's executed actions from the same initial
noise. Printed per schedule: the error against the demonstrated actions (xy, z in cm,
the gripper, rot6d) and the position distance from the first schedule's output.

    .venv/bin/python scripts/ddim_schedules.py --ckpt runs/lift_xarm7_wrist/best \\
        --data data/lift_xarm7_wrist.hdf5 --split valid --schedules 80,60,40,20,0 80,40 50,0

An offline screen only: a schedule it passes still needs the closed-loop check.
"""

from __future__ import annotations

import numpy as np
import torch
from vision_use import demo_windows, executed, window_arguments

from training.checkpoint import load_policy


def schedule_of(text: str, sampler) -> tuple[int, int | None]:
    """"80,40" -> (2 steps, start 80); "80,60,40,20,0" -> (5 steps, None), the leading
    spacing of ``sampler`` (the policy's DiffusionSampler)."""
    ts = [int(t) for t in text.split(",")]
    return len(ts), None if ts == sampler.ddim_timesteps(len(ts)) else ts[0]


def main() -> None:
    p = window_arguments(__doc__, "valid", 192)
    p.add_argument("--schedules", nargs="+", default=["80,60,40,20,0", "80,40", "50,0", "80"])
    args = p.parse_args()
    torch.manual_seed(args.seed)
    policy, _ = load_policy(args.ckpt)
    policy.eval()
    images, state, truth = demo_windows(policy, args.data, args.split, args.windows, np.random.default_rng(args.seed))
    noise = torch.randn(len(state), policy.cfg.horizon, policy.cfg.action_dim)
    first = None
    for text in args.schedules:
        steps, start = schedule_of(text, policy.sampler)
        policy.use_sampler("ddim", steps, start)
        wanted = [int(t) for t in text.split(",")]
        if policy.net_timesteps() != [float(t) for t in wanted]:
            raise SystemExit(f"{text}: --steps {steps} --ddim-start {start} spaces the steps as "
                             f"{[int(t) for t in policy.net_timesteps()]}; give those")
        pred = executed(policy, images, state, noise)
        first = pred if first is None else first
        xy = np.linalg.norm(pred[..., :2] - truth[..., :2], axis=-1).mean() * 100
        z = np.abs(pred[..., 2] - truth[..., 2]).mean() * 100
        grip = np.abs(pred[..., 9] - truth[..., 9]).mean()
        rot = np.abs(pred[..., 3:9] - truth[..., 3:9]).mean()
        apart = np.linalg.norm(pred[..., :3] - first[..., :3], axis=-1).mean() * 100
        print(f"ddim schedule {text:18s} xy {xy:5.2f} cm  z {z:5.2f} cm  gripper {grip:.3f}  rot6d {rot:.3f}  "
              f"from the first {apart:5.2f} cm", flush=True)


if __name__ == "__main__":
    main()
