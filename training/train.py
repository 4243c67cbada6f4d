"""The training loop: data, optimiser, EMA, attention prior, checkpoints, evaluation, logs."""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from model.policy import FocusPoolPolicy

from .checkpoint import load_train_state, read_meta, save_checkpoint
from .config import TrainConfig, build_config, parse_override
from .data.dataset import DemoDataset
from .data.stats import stats_to_lists
from .data.targets import stage_grid
from .ema import EMA
from .pretrained import load_resnet18_file


def prior_weight(cfg: TrainConfig, step: int) -> float:
    """Linear decay from the initial weight to 0 over ``decay_steps``; only methods that
    the prior applies to get a non-zero weight."""
    method = cfg.policy.encoder.pooling.method
    if method != "focuspool" and not (method == "afa" and cfg.prior.apply_to_afa):
        return 0.0
    return cfg.prior.weight * max(0.0, 1.0 - step / cfg.prior.decay_steps)


def lr_lambda(warmup: int, total: int):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return f


class _SeededWindows(Dataset):
    """Crop offsets derived from (seed, epoch, position) instead of a stateful RNG, so a
    resumed run sees exactly the samples and augmentations an uninterrupted one would,
    whatever the number of loader workers."""

    def __init__(self, base: DemoDataset, seed: int) -> None:
        self.base, self.seed = base, seed

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: tuple[int, int, int]) -> dict:
        epoch, position, index = key
        rng = np.random.default_rng([self.seed, epoch, position])
        offsets = {}
        for cam in self.base.cameras:
            h, w = self.base.image_hw[cam]
            offsets[cam] = (int(rng.integers(0, h - self.base.crop + 1)), int(rng.integers(0, w - self.base.crop + 1)))
        return self.base.get_item(index, offsets)


class _EpochOrder(Sampler):
    """A permutation per epoch from (seed, epoch); this rank's share of it, starting at
    ``start`` batches in (to resume mid-epoch)."""

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1) -> None:
        self.n, self.batch_size, self.seed, self.rank, self.world = n, batch_size, seed, rank, world
        self.epoch, self.start = 0, 0

    def batches_per_epoch(self) -> int:
        return self.n // (self.batch_size * self.world)

    def __len__(self) -> int:
        return (self.batches_per_epoch() - self.start) * self.batch_size

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.n)
        per_rank = self.batches_per_epoch() * self.batch_size
        mine = order[self.rank * per_rank : (self.rank + 1) * per_rank]
        for pos in range(self.start * self.batch_size, per_rank):
            yield (self.epoch, self.rank * per_rank + pos, int(mine[pos]))


def _rng_state() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(np.frombuffer(json.dumps(_np_state()).encode(), dtype=np.uint8).copy()),
        "python": torch.from_numpy(np.frombuffer(json.dumps(random.getstate()).encode(), dtype=np.uint8).copy()),
    }


def _np_state() -> list:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return [name, keys.tolist(), int(pos), int(has_gauss), float(cached)]


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = json.loads(bytes(state["numpy"].numpy()).decode())
    np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    py = json.loads(bytes(state["python"].numpy()).decode())
    random.setstate((py[0], tuple(py[1]), py[2]))


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch.to(device, non_blocking=True)


class Trainer:
    def __init__(self, cfg: TrainConfig, resume: bool = False) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.rank = int(os.environ.get("RANK", 0))
        self.world = int(os.environ.get("WORLD_SIZE", 1))
        self.device = torch.device(cfg.device if self.world == 1 or cfg.device != "cuda" else f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
        if self.world > 1 and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)

        pcfg = cfg.policy
        grid = stage_grid(pcfg.encoder.stage, pcfg.encoder.image_hw[0])
        self.dataset = DemoDataset(
            cfg.data,
            split="train",
            n_obs_steps=pcfg.n_obs_steps,
            horizon=pcfg.horizon,
            n_action_steps=pcfg.n_action_steps,
            crop=pcfg.encoder.image_hw[0],
            random_crop=True,
            grid_hw=grid,
            cameras=pcfg.encoder.cameras,
            action_mode=cfg.action_mode,
            seed=cfg.seed,
            cache_dir=cfg.cache_dir,
            sigma=cfg.prior.sigma,
        )
        self.policy = FocusPoolPolicy(pcfg)
        self.policy.set_normalizer(self.dataset.stats)
        if cfg.pretrained:
            for trunk in self.policy.encoder.backbones.values():
                load_resnet18_file(trunk, cfg.pretrained)
        self.policy.to(self.device)
        self.ema = EMA(copy.deepcopy(self.policy), cfg.ema.power, cfg.ema.max_decay) if cfg.ema.enabled else None
        self.model: torch.nn.Module = self.policy
        if self.world > 1:
            self.model = torch.nn.parallel.DistributedDataParallel(self.policy)
        self.optimizer = torch.optim.AdamW(
            self.policy.parameters(), lr=cfg.optim.lr, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay
        )
        self.order = _EpochOrder(len(self.dataset), cfg.batch_size, cfg.seed, self.rank, self.world)
        if self.order.batches_per_epoch() == 0:
            raise ValueError(
                f"batch_size {cfg.batch_size} x {self.world} process(es) exceeds the {len(self.dataset)} training windows"
            )
        self.total_steps = cfg.epochs * self.order.batches_per_epoch()
        if cfg.max_steps is not None:
            self.total_steps = min(self.total_steps, cfg.max_steps)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lr_lambda(cfg.optim.warmup_steps, self.total_steps))
        self.step = 0
        self.best_success: float | None = None
        if resume:
            self._resume()

    # -- checkpoints ---------------------------------------------------------------
    def _eval_policy(self) -> FocusPoolPolicy:
        return self.ema.model if self.ema is not None else self.policy

    def _meta(self, evaluation: dict | None = None) -> dict[str, Any]:
        return {
            "step": self.step,
            "epoch": self.step // self.order.batches_per_epoch(),
            "train_config": self.cfg.model_dump(mode="json"),
            "dataset_sha256": self.dataset.dataset_sha256,
            "image_hw": list(next(iter(self.dataset.image_hw.values()))),
            "normalizer_stats": stats_to_lists(self.dataset.stats),
            "evaluation": evaluation,
            "best_success": self.best_success,
        }

    def save(self, name: str, evaluation: dict | None = None, with_state: bool = True) -> None:
        if self.rank != 0:
            return
        state = None
        if with_state:
            state = {
                "model": self.policy.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "step": self.step,
                "best_success": -1.0 if self.best_success is None else self.best_success,
                "rng": _rng_state(),
            }
        save_checkpoint(self.out / name, self._eval_policy(), self._meta(evaluation), state)

    def _resume(self) -> None:
        latest = self.out / "latest"
        meta = read_meta(latest)
        state = load_train_state(latest)
        if meta["train_config"]["policy"] != self.cfg.policy.model_dump(mode="json"):
            raise ValueError(f"cannot resume {latest}: its policy config differs from this run's")
        self.policy.load_state_dict(state["model"])
        if self.ema is not None:
            from safetensors.torch import load_file

            self.ema.model.load_state_dict(load_file(str(latest / "policy.safetensors")))
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        best = float(state["best_success"])
        self.best_success = None if best < 0 else best
        _set_rng_state(state["rng"])
        self._log({"event": "resumed", "step": self.step})

    # -- logging -------------------------------------------------------------------
    def _log(self, record: dict[str, Any]) -> None:
        if self.rank != 0:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(json.dumps({"time": time.time(), **record}) + "\n")

    # -- the loop --------------------------------------------------------------------
    def fit(self, until_step: int | None = None) -> dict[str, Any]:
        """Train to the end of the schedule, or only up to ``until_step`` (the schedule
        stays that of the whole run, so a later ``--resume`` continues the same curve)."""
        cfg = self.cfg
        stop_at = self.total_steps if until_step is None else min(until_step, self.total_steps)
        self.out.mkdir(parents=True, exist_ok=True)
        if self.rank == 0:
            (self.out / "config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2))
        per_epoch = self.order.batches_per_epoch()
        loader_kwargs: dict[str, Any] = {}
        if cfg.num_workers > 0:
            loader_kwargs = {"persistent_workers": False, "prefetch_factor": 4}
        autocast = (
            torch.autocast("cuda", dtype=torch.bfloat16) if self.device.type == "cuda" else contextlib.nullcontext()
        )
        progress = None
        if cfg.progress and self.rank == 0:
            from tqdm import tqdm

            progress = tqdm(total=self.total_steps, initial=self.step, unit="step", dynamic_ncols=True)
        samples_seen, wait_time, step_time, window_start = 0, 0.0, 0.0, time.perf_counter()
        last = {}
        while self.step < stop_at:
            epoch, in_epoch = divmod(self.step, per_epoch)
            self.order.epoch, self.order.start = epoch, in_epoch
            loader = DataLoader(
                _SeededWindows(self.dataset, cfg.seed),
                batch_size=cfg.batch_size,
                sampler=self.order,
                num_workers=cfg.num_workers,
                drop_last=True,
                # Its own generator: the loader must not draw from the global RNG, or a
                # run resumed mid-epoch would drift from an uninterrupted one.
                generator=torch.Generator().manual_seed(cfg.seed),
                **loader_kwargs,
            )
            self.model.train()
            fetch_start = time.perf_counter()
            for batch in loader:
                got = time.perf_counter()
                wait_time += got - fetch_start
                batch = _to_device(batch, self.device)
                weight = prior_weight(cfg, self.step)
                with autocast:
                    losses = self.model(batch, prior_weight=weight)
                self.optimizer.zero_grad(set_to_none=True)
                losses["loss"].backward()
                self.optimizer.step()
                self.scheduler.step()
                self.step += 1
                if self.ema is not None:
                    self.ema.update(self.policy, self.step)
                samples_seen += cfg.batch_size * self.world
                step_time += time.perf_counter() - got
                if self.step % cfg.log_every_steps == 0 or self.step == self.total_steps:
                    elapsed = time.perf_counter() - window_start
                    last = {k: float(v.detach()) for k, v in losses.items()}
                    record = {
                        "step": self.step,
                        "epoch": epoch,
                        **last,
                        "prior_weight": weight,
                        "lr": self.scheduler.get_last_lr()[0],
                        "samples_per_s": samples_seen / max(elapsed, 1e-9),
                        "data_wait_frac": wait_time / max(wait_time + step_time, 1e-9),
                    }
                    self._log(record)
                    if progress is not None:
                        progress.set_postfix(loss=f"{last['loss']:.4f}", sps=f"{record['samples_per_s']:.0f}")
                    samples_seen, wait_time, step_time, window_start = 0, 0.0, 0.0, time.perf_counter()
                if progress is not None:
                    progress.update(1)
                if self.step % cfg.checkpoint_every_steps == 0:
                    self.save("latest")
                if self.step >= stop_at:
                    break
                fetch_start = time.perf_counter()
            if self.step % per_epoch == 0 or self.step >= self.total_steps:
                self._end_of_epoch(-(-self.step // per_epoch))
        if progress is not None:
            progress.close()
        self.save("latest")
        if self.rank == 0 and self.step >= self.total_steps:
            if not (self.out / "best").exists():
                self.save("best", with_state=False)
            self._plot()
        return {"step": self.step, **last, "best_success": self.best_success}

    def _end_of_epoch(self, epochs_done: int) -> None:
        every = self.cfg.eval.every_epochs
        finished = self.step >= self.total_steps
        if self.rank != 0 or every == 0 or not (epochs_done % every == 0 or finished):
            return
        from .evaluate import evaluate_policy

        e = self.cfg.eval
        result = evaluate_policy(
            self._eval_policy(), e.task, e.robot, e.episodes, seed_start=e.seed_start, workers=e.workers, max_steps=e.max_steps
        )
        summary = result.summary()
        self._log({"event": "eval", "step": self.step, "epoch": epochs_done, **summary})
        if self.best_success is None or summary["success_rate"] > self.best_success:
            self.best_success = summary["success_rate"]
            self.save("best", evaluation=summary, with_state=False)
        self.save("latest", evaluation=summary)

    def _plot(self) -> None:
        from .plots import plot_metrics

        plot_metrics(self.out / "metrics.jsonl", self.out / "plots")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="focuspool-train",
        description="Train a FocusPool (or baseline) diffusion policy on a demonstration HDF5 file.",
    )
    parser.add_argument("--data", help="demonstration file (robomimic layout), e.g. data/lift_panda.hdf5")
    parser.add_argument("--out", help="run directory; checkpoints go to OUT/latest and OUT/best")
    parser.add_argument("--preset", default="cpu", choices=["paper", "cpu", "smoke", "custom"],
                        help="recipe to start from: the paper's, one sized for 2 CPU cores, or seconds-long for tests")
    parser.add_argument("--config", help="YAML or JSON file of TrainConfig fields, applied over the preset")
    parser.add_argument("--pooling", choices=["focuspool", "afa", "avgpool", "spatial_softmax", "rcp"],
                        help="pooling method (policy.encoder.pooling.method)")
    parser.add_argument("--stage", choices=["l1", "l2", "l3", "l4"], help="ResNet-18 stage read by the pooling")
    parser.add_argument("--head", choices=["diffusion", "flow"], help="action head: DDPM/DDIM diffusion or flow matching")
    parser.add_argument("--epochs", type=int, help="training epochs")
    parser.add_argument("--batch-size", type=int, help="batch size per process")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (cuda trains in bfloat16 autocast)")
    parser.add_argument("--workers", type=int, help="DataLoader worker processes")
    parser.add_argument("--seed", type=int, help="random seed (data order, crops, noise)")
    parser.add_argument("--pretrained", help="local torchvision resnet18 state-dict file for the backbones")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/latest (model, EMA, optimiser, RNG)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override any config field, e.g. --set optim.lr=3e-4 --set eval.episodes=10")
    args = parser.parse_args(argv)
    overrides = [parse_override(s) for s in args.set]
    direct = {
        "data": args.data, "out": args.out, "epochs": args.epochs, "batch_size": args.batch_size,
        "device": args.device, "num_workers": args.workers, "seed": args.seed, "pretrained": args.pretrained,
    }
    overrides.insert(0, {k: v for k, v in direct.items() if v is not None})
    if args.pooling:
        overrides.insert(0, {"policy": {"encoder": {"pooling": {"method": args.pooling}}}})
    if args.stage:
        overrides.insert(0, {"policy": {"encoder": {"stage": args.stage}}})
    if args.head:
        overrides.insert(0, {"policy": {"head": {"kind": args.head, "sampler": "flow" if args.head == "flow" else "ddim"}}})
    try:
        cfg = build_config(args.preset, args.config, overrides)
        if not Path(cfg.data).is_file():
            raise FileNotFoundError(f"data file not found: {cfg.data} (collect one with focuspool-collect)")
        trainer = Trainer(cfg, resume=args.resume)
    except Exception as exc:
        print(f"focuspool-train: error: {exc}", file=sys.stderr)
        return 2
    result = trainer.fit()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
