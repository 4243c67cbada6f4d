"""Few-step sampling by distillation: a student denoiser that does in one (or two) DDIM
steps what a trained policy's DDIM sampler does in several.

DDIM with eta = 0 is a deterministic map from the initial noise z (and the observation's
condition) to an action chunk. The student is the teacher's own UNet, copied, and trained
to reach the teacher's chunk from the same z in ``student_steps`` steps from timestep
``start`` (regression onto the teacher's output, as in Luhman & Luhman 2021, "Knowledge
distillation in iterative generative models"). The vision encoder and pooling are the
teacher's and stay frozen, so the observation's condition is computed once per training
window and crop, and a bundle of the student has the teacher's encoder weights; only
its sampler graph differs.

    focuspool-distill --teacher runs/lift/best --out runs/lift_2step

writes ``<out>/best`` (and ``<out>/latest`` while it runs; an interrupted run resumes from
it), a checkpoint that ``focuspool-eval`` and ``focuspool-export`` take as they take any:
its head config says ``inference_steps = student_steps`` and ``ddim_start = start``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

import h5py
import torch
from torch.nn import functional as F
from torch.utils.data import DataLoader
from tqdm import tqdm

from model.policy import FocusPoolPolicy

from .checkpoint import CheckpointError, load_policy, load_train_state, save_checkpoint
from .data.dataset import DemoDataset
from .data.reader import demo_names
from .provenance import code_version


@dataclass(frozen=True)
class DistillConfig:
    teacher: str
    out: str
    data: str | None = None  #: the demos whose observations condition the student (default: the teacher's)
    teacher_steps: int = 5  #: the teacher's DDIM steps (the leading spacing, as the shipped bundles run)
    #: the defaults are the recipe measured on Lift (docs/results.md): 2 steps held the
    #: teacher's success there, 1 step did not
    student_steps: int = 2
    start: int = 80  #: the student's first DDIM timestep
    crops: int = 4  #: views of each training window: the centre crop and crops - 1 random ones
    steps: int = 2000
    batch_size: int = 256
    lr: float = 3e-4
    seed: int = 0
    checkpoint_every: int = 500
    log_every: int = 100  #: steps between lines of <out>/distill.jsonl
    progress: bool = True

    def check(self) -> None:
        if not 1 <= self.student_steps < self.teacher_steps:
            raise ValueError(f"student_steps must be at least 1 and fewer than teacher_steps ({self.teacher_steps}), "
                             f"got {self.student_steps}")
        for name in ("crops", "steps", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")


class Conditions:
    """The frozen encoder's global condition for every window of a demo split and crop."""

    def __init__(self, teacher: FocusPoolPolicy, data: str, split: str | None, crops: int, seed: int,
                 progress: bool = True) -> None:
        pcfg = teacher.cfg
        dataset = DemoDataset(data, split=split, n_obs_steps=pcfg.n_obs_steps, horizon=pcfg.horizon,
                              n_action_steps=pcfg.n_action_steps, crop=pcfg.encoder.image_hw[0],
                              cameras=pcfg.encoder.cameras, seed=seed)
        torch.manual_seed(seed)
        chunks = []
        with torch.no_grad(), tqdm(total=crops * len(dataset), desc=f"conditions ({split})", unit="window",
                                   disable=not progress, file=sys.stderr) as bar:
            for view in range(crops):
                dataset.random_crop = view > 0  # the centre crop, as served, then random ones
                for batch in DataLoader(dataset, batch_size=128, num_workers=0):
                    cond, _, _ = teacher.global_condition(batch["obs"])
                    chunks.append(cond)
                    bar.update(len(cond))
        self.cond = torch.cat(chunks)
        self.windows = len(dataset)


def _sample(policy: FocusPoolPolicy, cond: torch.Tensor, noise: torch.Tensor, clip: bool) -> torch.Tensor:
    """The policy's sampler on (cond, noise), differentiable; ``clip`` False leaves the
    final clean estimate unclipped (the earlier ones clipped, as served), so the
    regression has a gradient where a clip would cut it."""
    return policy.sample_normalized(cond, noise, clip_last=clip)


def served_difference(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared difference of an unclipped student chunk from the teacher's clipped
    one, as served: where the teacher's value sits on a clip bound, a student value
    beyond that bound is served the same and costs nothing; everywhere else the
    unclipped value is compared, so its gradient is never cut by a clip."""
    pred = torch.where(target >= 1, pred.clamp(max=1), pred)
    pred = torch.where(target <= -1, pred.clamp(min=-1), pred)
    return F.mse_loss(pred, target)


def _noise(policy: FocusPoolPolicy, n: int, generator: torch.Generator) -> torch.Tensor:
    return torch.randn((n, policy.cfg.horizon, policy.cfg.action_dim), generator=generator)


@torch.no_grad()
def gap(teacher: FocusPoolPolicy, student: FocusPoolPolicy, cond: torch.Tensor, seed: int,
        batch: int = 512) -> float:
    """Mean squared difference, in the normalised action space, between the two policies'
    chunks (clipped, as they are served) from the same noise."""
    gen = torch.Generator().manual_seed(seed)
    total = 0.0
    for i in range(0, len(cond), batch):
        c = cond[i:i + batch]
        z = _noise(teacher, len(c), gen)
        total += F.mse_loss(_sample(student, c, z, True), _sample(teacher, c, z, True), reduction="sum").item()
    return total / (len(cond) * teacher.cfg.horizon * teacher.cfg.action_dim)


class Distiller:
    def __init__(self, cfg: DistillConfig) -> None:
        cfg.check()
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.teacher, self.teacher_meta = load_policy(cfg.teacher)
        head = self.teacher.cfg.head
        if head.kind != "diffusion":
            raise ValueError(f"the teacher {cfg.teacher} has a {head.kind} head; distillation here is of DDIM")
        self.teacher.use_sampler("ddim", cfg.teacher_steps, ddim_start=None)
        self.student = copy.deepcopy(self.teacher)
        self.student.use_sampler("ddim", cfg.student_steps, ddim_start=cfg.start)
        for p in self.student.parameters():
            p.requires_grad_(False)
        for p in self.student.denoiser.parameters():
            p.requires_grad_(True)
        self.student.denoiser.train()
        self.optimizer = torch.optim.AdamW(self.student.denoiser.parameters(), lr=cfg.lr, weight_decay=1e-6)
        self.step = 0
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.data = cfg.data or self.teacher_meta.get("train_config", {}).get("data")
        if not self.data:
            raise ValueError(f"the teacher {cfg.teacher} names no demo file: pass --data")

    def _splits(self) -> tuple[str | None, str | None]:
        """(the split to distil on, the held-out one to measure the gap on, or None)."""
        with h5py.File(self.data, "r") as f:
            if "mask/train" not in f:
                return None, None
            return "train", ("valid" if "mask/valid" in f and demo_names(f, "valid") else None)

    def _resume(self) -> None:
        latest = self.out / "latest"
        if not latest.exists():
            return
        try:
            state = load_train_state(latest)
        except CheckpointError as exc:
            raise CheckpointError(f"{latest} cannot be resumed ({exc}); remove it to start over") from exc
        if state.get("config") != self._resume_key():
            raise ValueError(f"{latest} was written by another distillation ({state.get('config')}); use another "
                             "--out or remove it")
        policy, _ = load_policy(latest)
        self.student.denoiser.load_state_dict(policy.denoiser.state_dict())
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        self.generator.set_state(state["rng"])
        print(f"focuspool-distill: resumed {latest} at step {self.step}", file=sys.stderr)

    def _resume_key(self) -> dict[str, Any]:
        key = asdict(self.cfg)
        for k in ("out", "progress", "checkpoint_every", "log_every", "steps"):
            key.pop(k)
        return key

    def _save(self, name: str, extra: dict[str, Any]) -> Path:
        meta = {k: v for k, v in self.teacher_meta.items() if k not in ("files", "policy_config", "saved_at")}
        meta.update(step=self.teacher_meta.get("step"), distilled=extra)
        state = None
        if name == "latest":
            state = {"optimizer": self.optimizer.state_dict(), "step": self.step,
                     "rng": self.generator.get_state(), "config": self._resume_key()}
        self.student.eval()
        try:
            return save_checkpoint(self.out / name, self.student, meta, state)
        finally:
            self.student.denoiser.train()

    def _batches(self, cond: torch.Tensor) -> Iterator[torch.Tensor]:
        while True:
            yield cond[torch.randint(len(cond), (self.cfg.batch_size,), generator=self.generator)]

    def fit(self) -> dict[str, Any]:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        self._resume()
        train_split, valid_split = self._splits()
        train = Conditions(self.teacher, self.data, train_split, cfg.crops, cfg.seed, cfg.progress)
        valid = (Conditions(self.teacher, self.data, valid_split, 1, cfg.seed, cfg.progress).cond
                 if valid_split else None)
        eval_cond = valid if valid is not None else train.cond[: train.windows]
        untrained = copy.deepcopy(self.teacher)
        untrained.use_sampler("ddim", cfg.student_steps, ddim_start=cfg.start)
        before = gap(self.teacher, untrained, eval_cond, cfg.seed + 1)
        print(f"focuspool-distill: {train.windows} training windows x {cfg.crops} crops; "
              f"teacher DDIM-{cfg.teacher_steps}"
              f", student {cfg.student_steps} step(s) from t={cfg.start}; gap on "
              f"{'validation' if valid is not None else 'training'} windows before distilling {before:.4f}",
              file=sys.stderr)
        started = time.monotonic()
        log = (self.out / "distill.jsonl").open("a")
        batches = self._batches(train.cond)
        bar = tqdm(total=cfg.steps, initial=self.step, desc="distill", unit="step", disable=not cfg.progress,
                   file=sys.stderr)
        while self.step < cfg.steps:
            cond = next(batches)
            z = _noise(self.teacher, len(cond), self.generator)
            with torch.no_grad():
                target = _sample(self.teacher, cond, z, True)
            loss = served_difference(_sample(self.student, cond, z, False), target)
            if not math.isfinite(loss.item()):
                raise FloatingPointError(f"the distillation loss is {loss.item()} at step {self.step}; "
                                         "latest/ keeps the last finite state")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            for group in self.optimizer.param_groups:  # cosine decay to 0 over the run's steps
                group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * self.step / cfg.steps))
            self.optimizer.step()
            self.step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                log.write(json.dumps({"step": self.step, "loss": loss.item()}) + "\n")
                log.flush()
            if self.step % cfg.checkpoint_every == 0 and self.step < cfg.steps:
                self._save("latest", {"step": self.step})
        bar.close()
        log.close()
        after = gap(self.teacher, self.student, eval_cond, cfg.seed + 1)
        record = {**asdict(self.cfg), "data": self.data, "teacher_step": self.teacher_meta.get("step"),
                  "gap_before": before, "gap_after": after, "windows": train.windows,
                  "seconds": round(time.monotonic() - started, 1), "code": code_version()}
        self._save("best", record)
        self._save("latest", record)
        print(f"focuspool-distill: gap {before:.4f} -> {after:.4f}; wrote {self.out / 'best'}", file=sys.stderr)
        return record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = DistillConfig(teacher="", out="")
    ap.add_argument("--teacher", required=True, help="the trained policy's checkpoint (a run's best/ or latest/)")
    ap.add_argument("--out", required=True, help="the student's run directory")
    ap.add_argument("--data", help="demo file (default: the one the teacher trained on)")
    helps = {
        "teacher_steps": "the teacher's DDIM steps, leading spacing (default %(default)s, as the bundles run)",
        "student_steps": "the student's DDIM steps (default %(default)s; 2 held the teacher's success on Lift, "
                         "1 did not: docs/results.md)",
        "start": "the student's first DDIM timestep (default %(default)s)",
        "crops": "views of each training window: the centre crop and crops - 1 random ones (default %(default)s)",
        "steps": "optimiser steps (default %(default)s)",
        "batch_size": "conditions per step, each with fresh noise (default %(default)s)",
        "seed": "noise, crops and batch order (default %(default)s)",
        "checkpoint_every": "steps between rewrites of <out>/latest, which a rerun resumes (default %(default)s)",
        "log_every": "steps between lines of <out>/distill.jsonl (default %(default)s)",
    }
    for name, text in helps.items():
        ap.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(defaults, name), help=text)
    ap.add_argument("--lr", type=float, default=defaults.lr,
                    help="AdamW's rate, cosine-decayed to 0 (default %(default)s)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    cfg = DistillConfig(teacher=args.teacher, out=args.out, data=args.data, teacher_steps=args.teacher_steps,
                        student_steps=args.student_steps, start=args.start, crops=args.crops, steps=args.steps,
                        batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                        checkpoint_every=args.checkpoint_every, log_every=args.log_every,
                        progress=not args.no_progress)
    try:
        Distiller(cfg).fit()
    except (ValueError, CheckpointError, OSError) as exc:
        print(f"focuspool-distill: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
