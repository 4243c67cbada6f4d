"""Does a checkpoint use its cameras? An offline ablation on a demo file.

Windows are drawn from the file (centre crop, as at run time); the policy predicts
each window's executed actions (``[To - 1, To - 1 + n_action_steps)``) once as it is,
then with one camera's images swapped between windows (the frames of another moment
of another demo), then with every camera's swapped. The state stays the window's own.
A policy that reads where the object is from a camera loses position accuracy when
that camera's images are swapped; one that acts from the state alone does not. The
same initial noise is used for every variant, so the differences are the images'.

    .venv/bin/python scripts/vision_use.py --ckpt runs/lift_xarm7/best --data data/lift_xarm7.hdf5

Prints the mean xy and z error (cm) of the predicted positions against the
demonstrated ones for each variant.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from training.checkpoint import load_policy
from training.data.dataset import DemoDataset


def executed(policy, images: dict, state: torch.Tensor, noise: torch.Tensor, batch: int = 64) -> np.ndarray:
    """The predicted actions each window executes (``[To - 1, To - 1 + n_action_steps)``)."""
    to, n = policy.cfg.n_obs_steps, policy.cfg.n_action_steps
    out = []
    with torch.no_grad():
        for b in range(0, len(state), batch):
            obs = {"images": {c: v[b:b + batch] for c, v in images.items()}, "state": state[b:b + batch]}
            action, _ = policy.predict_action(obs, noise=noise[b:b + batch])
            out.append(action.numpy()[:, to - 1:to - 1 + n])
    return np.concatenate(out)


def errors(policy, images: dict, state: torch.Tensor, noise: torch.Tensor, truth: np.ndarray) -> tuple[float, float]:
    pred = executed(policy, images, state, noise)
    xy = np.linalg.norm(pred[..., :2] - truth[..., :2], axis=-1).mean()
    z = np.abs(pred[..., 2] - truth[..., 2]).mean()
    return float(xy) * 100, float(z) * 100


def demo_windows(policy, data: str, split: str, count: int,
                 rng: np.random.Generator) -> tuple[dict, torch.Tensor, np.ndarray]:
    """``count`` windows drawn with ``rng`` from the demo file (centre crop, as at run
    time): their images per camera, states and demonstrated executed actions."""
    dataset = DemoDataset(data, split=split, random_crop=False, n_obs_steps=policy.cfg.n_obs_steps,
                          horizon=policy.cfg.horizon, n_action_steps=policy.cfg.n_action_steps)
    items = [dataset[int(i)] for i in rng.choice(len(dataset), min(count, len(dataset)), replace=False)]
    images = {c: torch.stack([it["obs"]["images"][c] for it in items]) for c in items[0]["obs"]["images"]}
    state = torch.stack([it["obs"]["state"] for it in items])
    to, n = policy.cfg.n_obs_steps, policy.cfg.n_action_steps
    truth = torch.stack([it["action"] for it in items]).numpy()[:, to - 1:to - 1 + n]
    return images, state, truth


def window_arguments(doc: str, split: str, windows: int) -> argparse.ArgumentParser:
    """The arguments of a check on a checkpoint's demo windows: --ckpt, --data, --split,
    --windows and --seed."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default=split, help=f"demo split (default {split}; train or valid)")
    p.add_argument("--windows", type=int, default=windows)
    p.add_argument("--seed", type=int, default=0)
    return p


def main() -> None:
    p = window_arguments(__doc__, "train", 256)
    p.add_argument("--steps", type=int, default=5, help="DDIM steps (default 5, the shipped sampler)")
    args = p.parse_args()
    torch.manual_seed(args.seed)
    policy, _ = load_policy(args.ckpt)
    policy.eval()
    policy.use_sampler("ddim", args.steps)
    rng = np.random.default_rng(args.seed)
    images, state, truth = demo_windows(policy, args.data, args.split, args.windows, rng)
    noise = torch.randn(len(state), policy.cfg.horizon, policy.cfg.action_dim)
    swap = torch.from_numpy(rng.permutation(len(state)))
    print(f"{args.ckpt} on {args.data} ({args.split}), "
          f"{len(state)} windows, DDIM-{args.steps}")
    variants = {"as recorded": images}
    variants.update({f"{c} swapped": {**images, c: images[c][swap]} for c in images})
    variants["all cameras swapped"] = {c: v[swap] for c, v in images.items()}
    base = None
    for name, imgs in variants.items():
        xy, z = errors(policy, imgs, state, noise, truth)
        base = base or (xy, z)
        print(f"vision use: {name:32s} xy {xy:5.2f} cm  z {z:5.2f} cm  (xy x{xy / base[0]:.2f})")


if __name__ == "__main__":
    main()
