"""The training loop: data, optimiser, EMA, attention prior, checkpoints, evaluation, logs."""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import random
import shutil
import signal
import sys
import threading
import time
import typing
from datetime import timedelta
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from clients.cli_support import add_debug_flag, run_cli
from model.config import PoolingMethod
from model.policy import FocusPoolPolicy

from .checkpoint import CheckpointError, load_policy_weights, load_train_state, read_meta, save_checkpoint
from .config import TrainConfig, config_from_dict, load_config_file, merge_overrides, parse_override, preset_dict
from .data.dataset import DemoDataset, describe_target_report
from .data.stats import stats_to_lists
from .data.targets import stage_grid
from .ema import EMA
from .pretrained import load_resnet18_file


def prior_weight(cfg: TrainConfig, step: int) -> float:
    """Linear decay from the initial weight to 0 over ``decay_steps``; only methods that
    the prior applies to get a non-zero weight."""
    method = cfg.policy.encoder.pooling.method
    if method == "rvt2_crop":  # the crop baseline's heatmap learns the targets throughout
        return cfg.prior.crop_heatmap_weight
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


def _rng_state(device: torch.device) -> dict[str, Any]:
    state = {
        "torch": torch.get_rng_state(),
        "numpy": torch.from_numpy(np.frombuffer(json.dumps(_np_state()).encode(), dtype=np.uint8).copy()),
        "python": torch.from_numpy(np.frombuffer(json.dumps(random.getstate()).encode(), dtype=np.uint8).copy()),
    }
    if device.type == "cuda":  # noise, timesteps and the prior's keep-mask are drawn there
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _np_state() -> list:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return [name, keys.tolist(), int(pos), int(has_gauss), float(cached)]


def _set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)
    name, keys, pos, has_gauss, cached = json.loads(bytes(state["numpy"].numpy()).decode())
    np.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))
    py = json.loads(bytes(state["python"].numpy()).decode())
    random.setstate((py[0], tuple(py[1]), py[2]))


def _own_process_group(_worker_id: int) -> None:
    """DataLoader workers leave the process group: Ctrl-C, and a SIGTERM sent to the group
    (timeout, a batch scheduler), must reach only the main process, which stops the run."""
    os.setpgid(0, 0)


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch.to(device, non_blocking=True)


# Rank 0 evaluates in the simulator while the other ranks wait at a barrier; the default
# collective timeout (10 min for NCCL) is shorter than a 50-episode evaluation.
_COLLECTIVE_TIMEOUT = timedelta(hours=4)

# What a resumed run must share with the run that wrote the checkpoint: these fix the data
# order, the crops and the step <-> epoch mapping.
_RESUME_FIXED = ("seed", "batch_size")


_RUN_ARTIFACTS = ("latest", "best", "metrics.jsonl", "config.json", "plots", "evals")


def _run_artifacts(out: Path) -> list[Path]:
    """What a run writes into its directory, half-finished checkpoint saves included."""
    if not out.is_dir():
        return []
    return [p for p in out.iterdir() if p.name in _RUN_ARTIFACTS or p.name.startswith((".latest.", ".best."))]


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


class Trainer:
    def __init__(self, cfg: TrainConfig, resume: bool = False, overwrite: bool = False) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.rank = int(os.environ.get("RANK", 0))
        self.world = int(os.environ.get("WORLD_SIZE", 1))
        self.device = torch.device(cfg.device)
        if self.world > 1 and self.device.type == "cuda":  # one GPU per process, whatever the index given
            self.device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        if self.world > 1 and not torch.distributed.is_initialized():
            backend = "nccl" if self.device.type == "cuda" else "gloo"
            torch.distributed.init_process_group(backend, timeout=_COLLECTIVE_TIMEOUT)
        if not resume:
            self._claim_out_dir(overwrite)
        _seed_all(cfg.seed)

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
        self._report_targets(cfg)
        self.policy = FocusPoolPolicy(pcfg)
        self.policy.set_normalizer(self.dataset.stats)
        if cfg.pretrained:
            for trunk in self.policy.encoder.backbones.values():
                load_resnet18_file(trunk, cfg.pretrained)
        self.policy.to(self.device)
        if self.world > 1:  # same initial weights everywhere, but each rank its own noise
            _seed_all(cfg.seed + self.rank)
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
                f"batch_size {cfg.batch_size} x {self.world} process(es) exceeds the {len(self.dataset)} training "
                "windows"
            )
        self.total_steps = cfg.epochs * self.order.batches_per_epoch()
        if cfg.max_steps is not None:
            self.total_steps = min(self.total_steps, cfg.max_steps)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lr_lambda(cfg.optim.warmup_steps, self.total_steps)
        )
        self.step = 0
        self._saved_step = -1
        self._signal: int | None = None  # set by the handler, this process only
        self._stopped = False  # all ranks agreed to stop at this step
        self._pending_eval = -1  # an evaluation a stop skipped, run first on resume
        self.best_success: float | None = None
        if resume:
            self._resume()

    def _claim_out_dir(self, overwrite: bool) -> None:
        """A fresh run must not mix its log, checkpoints or evaluations with an earlier run's.
        Only what a run writes is considered (and deleted with --overwrite); other files stay.
        Rank 0 decides and tells the others, so that no rank waits on one that failed."""
        verdict: list[str | None] = [None]
        if self.rank == 0:
            held = _run_artifacts(self.out)
            if held and not overwrite:
                verdict[0] = (
                    f"{self.out} already holds a run ({', '.join(sorted(p.name for p in held))}); "
                    "pass --resume to continue it or --overwrite to delete it and start over"
                )
            for path in held if overwrite else []:
                try:
                    shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
                except OSError as exc:
                    verdict[0] = f"--overwrite could not delete {path}: {exc}"
                    break
        if self.world > 1:
            torch.distributed.broadcast_object_list(verdict, src=0)
        if verdict[0] is not None:
            raise FileExistsError(verdict[0])

    # -- checkpoints ---------------------------------------------------------------
    def _eval_policy(self) -> FocusPoolPolicy:
        return self.ema.model if self.ema is not None else self.policy

    def _meta(self, evaluation: dict | None = None) -> dict[str, Any]:
        return {
            "step": self.step,
            "epoch": self.step // self.order.batches_per_epoch(),
            "world_size": self.world,
            "train_config": self.cfg.model_dump(mode="json"),
            "dataset_sha256": self.dataset.dataset_sha256,
            "image_hw": list(next(iter(self.dataset.image_hw.values()))),
            "normalizer_stats": stats_to_lists(self.dataset.stats),
            "evaluation": evaluation,
            "best_success": self.best_success,
        }

    def save_latest(self) -> None:
        """Every rank must call this: each one's RNG state goes into the checkpoint."""
        if self._saved_step == self.step:
            return
        rng = _rng_state(self.device)
        if self.world > 1:
            ranks: list[Any] = [None] * self.world
            torch.distributed.all_gather_object(ranks, {k: v.cpu() for k, v in rng.items()})
        else:
            ranks = [rng]
        self._saved_step = self.step
        if self.rank != 0:
            return
        state = {
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "best_success": -1.0 if self.best_success is None else self.best_success,
            "rng": ranks,
            "pending_eval": self._pending_eval,
        }
        save_checkpoint(self.out / "latest", self._eval_policy(), self._meta(), state)

    def save_best(self, evaluation: dict | None) -> None:
        """Rank 0 only (it alone evaluates)."""
        save_checkpoint(self.out / "best", self._eval_policy(), self._meta(evaluation))

    def _resume(self) -> None:
        latest = self.out / "latest"
        meta = read_meta(latest)
        state = load_train_state(latest)
        saved = meta["train_config"]
        if saved["policy"] != self.cfg.policy.model_dump(mode="json"):
            raise ValueError(f"cannot resume {latest}: its policy config differs from this run's")
        for key in _RESUME_FIXED:
            if saved[key] != getattr(self.cfg, key):
                raise ValueError(f"cannot resume {latest}: it was trained with {key}={saved[key]}, this run has "
                                 f"{getattr(self.cfg, key)}")
        if meta["dataset_sha256"] != self.dataset.dataset_sha256:
            raise ValueError(f"cannot resume {latest}: {self.cfg.data} is not the data set it was trained on (sha256 "
                             "differs)")
        if int(meta.get("world_size", 1)) != self.world:
            raise ValueError(f"cannot resume {latest}: it was trained by {meta.get('world_size', 1)} process(es), this "
                             f"run has {self.world}")
        changed = sorted(k for k, v in self.cfg.model_dump(mode="json").items() if saved.get(k) != v and k != "preset")
        if changed and self.rank == 0:
            print(f"focuspool-train: resuming with changed settings: {', '.join(changed)}", file=sys.stderr)
        self.policy.load_state_dict(state["model"])
        if self.ema is not None:
            self.ema.model.load_state_dict(load_policy_weights(latest))
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self._saved_step = self.step
        best = float(state["best_success"])
        # `best` may have been written after `latest` (an evaluation right before a crash).
        try:
            saved_best = read_meta(self.out / "best").get("best_success")
            if saved_best is not None:
                best = max(best, float(saved_best))
        except CheckpointError:
            pass
        self.best_success = None if best < 0 else best
        self._pending_eval = int(state.get("pending_eval", -1))
        rng = state["rng"]
        _set_rng_state(rng[self.rank] if isinstance(rng, list) else rng, self.device)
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
        self._log({"event": "data", "step": self.step, "attention_targets": self.target_report,
                   "attention_prior": self.prior_state})
        progress = None
        if cfg.progress and self.rank == 0:
            from tqdm import tqdm

            progress = tqdm(total=self.total_steps, initial=self.step, unit="step", dynamic_ncols=True)
        previous_handlers = self._catch_stop_signals()
        try:
            last = self._loop(stop_at, progress)
        finally:
            for sig, handler in previous_handlers.items():
                signal.signal(sig, handler)
            if progress is not None:
                progress.close()
        self.save_latest()
        if self._stopped:
            # signal -1: another rank was signalled
            self._log(
                {"event": "interrupted", "step": self.step, "signal": -1 if self._signal is None else self._signal}
            )
            return {"step": self.step, **last, "best_success": self.best_success, "interrupted": True}
        if self.rank == 0 and self.step >= self.total_steps:
            if not (self.out / "best").exists():
                self.save_best(None)
            self._plot()
        return {"step": self.step, **last, "best_success": self.best_success}

    def _catch_stop_signals(self) -> dict[int, Any]:
        """SIGINT/SIGTERM stop the run at the next step boundary (after an evaluation in
        progress) with `latest` saved; a second one aborts at once."""
        if threading.current_thread() is not threading.main_thread():
            return {}

        def on_signal(signum: int, _frame: Any) -> None:
            if self._signal is not None:
                raise KeyboardInterrupt
            self._signal = signum
            if self.rank == 0:  # os.write: print() may be interrupted mid-write by this very signal
                os.write(2, f"\nfocuspool-train: signal {signum}: saving {self.out / 'latest'} after this step "
                            "(send it again to abort without saving)\n".encode())

        return {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _should_stop(self) -> bool:
        stop = self._signal is not None
        if self.world > 1:  # every rank must stop at the same step, whichever was signalled
            flag = torch.tensor([float(stop)], device=self.device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            stop = bool(flag.item())
        return stop

    def _report_targets(self, cfg: TrainConfig) -> None:
        """Say which attention targets the data has and whether the prior is applied; the
        logs never show a prior weight for a prior that is not applied."""
        report = self.target_report = self.dataset.target_report()
        applies = prior_weight(cfg, 0) > 0
        self.prior_active = applies and self.dataset.has_attention_targets
        if not applies:
            state = f"off (not used by {cfg.policy.encoder.pooling.method}" + \
                    (")" if cfg.prior.weight > 0 else "; prior.weight is 0)")
        elif not self.prior_active:
            state = (
                "OFF: no frame of the training data has an attention target (see above); prior_weight is logged as 0"
            )
        elif cfg.policy.encoder.pooling.method == "rvt2_crop":
            state = f"on: the crop baseline's heatmap trains on the targets at weight {cfg.prior.crop_heatmap_weight:g}"
        else:
            state = f"on, weight {cfg.prior.weight:g} decaying to 0 over {cfg.prior.decay_steps} steps"
        self.prior_state = state
        if self.rank == 0:
            for line in [*describe_target_report(report), f"attention prior: {state}"]:
                print(f"focuspool-train: {line}", file=sys.stderr)

    def _eval_due(self, epochs_done: int) -> bool:
        every = self.cfg.eval.every_epochs
        return every > 0 and (epochs_done % every == 0 or self.step >= self.total_steps)

    def _loop(self, stop_at: int, progress: Any) -> dict[str, float]:
        cfg = self.cfg
        per_epoch = self.order.batches_per_epoch()
        loader_kwargs: dict[str, Any] = {}
        if cfg.num_workers > 0:
            loader_kwargs = {"persistent_workers": False, "prefetch_factor": 4}
        autocast = (
            torch.autocast("cuda", dtype=torch.bfloat16) if self.device.type == "cuda" else contextlib.nullcontext()
        )
        if self._pending_eval >= 0:
            epochs_done, self._pending_eval = self._pending_eval, -1
            self._end_of_epoch(epochs_done)
            if self._should_stop():
                self._stopped = True
                return {}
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
                worker_init_fn=_own_process_group if cfg.num_workers > 0 else None,
                **loader_kwargs,
            )
            self.model.train()
            fetch_start = time.perf_counter()
            for batch in loader:
                got = time.perf_counter()
                wait_time += got - fetch_start
                batch = _to_device(batch, self.device)
                weight = prior_weight(cfg, self.step) if self.prior_active else 0.0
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
                    self.save_latest()
                if self.step >= stop_at:
                    break
                if self._should_stop():
                    self._stopped = True
                    break
                fetch_start = time.perf_counter()
            epochs_done = -(-self.step // per_epoch)
            closes_epoch = self.step % per_epoch == 0 or self.step >= self.total_steps
            if self._stopped:
                if closes_epoch and self._eval_due(epochs_done):
                    self._pending_eval = epochs_done
                    self._saved_step = -1  # `latest` may hold this step already, without the pending evaluation
                break
            if closes_epoch:
                self._end_of_epoch(epochs_done)
                if self._should_stop():  # a signal during the evaluation
                    self._stopped = True
                    break
        return last

    def _end_of_epoch(self, epochs_done: int) -> None:
        if not self._eval_due(epochs_done):
            return
        # Saved first: a simulator failure during the evaluation must not cost the training.
        self.save_latest()
        if self.rank == 0:
            self._evaluate(epochs_done)
        if self.world > 1:
            torch.distributed.barrier()

    def _evaluate(self, epochs_done: int) -> None:
        from .evaluate import evaluate_policy

        e = self.cfg.eval
        # Sampling noise in the evaluation must not move the training RNG: `latest` was saved
        # before it, and a run resumed from there must continue exactly as this one does.
        rng = _rng_state(self.device)
        try:
            result = evaluate_policy(
                self._eval_policy(), e.task, e.robot, e.episodes, seed_start=e.seed_start, workers=e.workers,
                max_steps=e.max_steps,
            )
        except Exception as exc:  # logged and survived: the next evaluation may work
            print(f"focuspool-train: evaluation at epoch {epochs_done} failed: {exc!r}", file=sys.stderr)
            self._log({"event": "eval_failed", "step": self.step, "epoch": epochs_done, "error": repr(exc)})
            return
        finally:
            _set_rng_state(rng, self.device)
        summary = result.summary()
        self._log({"event": "eval", "step": self.step, "epoch": epochs_done, **summary})
        if self.best_success is None or summary["success_rate"] > self.best_success:
            self.best_success = summary["success_rate"]
            self.save_best(summary)
        self._plot()

    def _plot(self) -> None:
        from .plots import plot_metrics

        plot_metrics(self.out / "metrics.jsonl", self.out / "plots")


def _build_cli_config(args: argparse.Namespace) -> TrainConfig:
    """Preset -> --config file -> direct flags -> --set. With --resume and neither --preset
    nor --config, the starting point is the checkpoint's own config instead of a preset."""
    overrides = [parse_override(text) for text in args.set]
    direct = {
        "data": args.data, "out": args.out, "epochs": args.epochs, "batch_size": args.batch_size,
        "device": args.device, "num_workers": args.workers, "seed": args.seed, "pretrained": args.pretrained,
    }
    overrides.insert(0, {k: v for k, v in direct.items() if v is not None})
    if args.pooling:
        overrides.insert(0, {"policy": {"encoder": {"pooling": {"method": args.pooling}}}})
    if args.stage:
        overrides.insert(0, {"policy": {"encoder": {"stage": args.stage}}})
    if args.resume and args.preset is None and args.config is None:
        if not args.out:
            raise ValueError("--resume needs --out, the run directory to continue")
        base = read_meta(Path(args.out) / "latest")["train_config"]
    else:
        file_preset = load_config_file(args.config).get("preset") if args.config else None
        if args.preset and file_preset and args.preset != file_preset:
            raise ValueError(f"--preset {args.preset} conflicts with 'preset: {file_preset}' in {args.config}")
        base = preset_dict(args.preset or file_preset or "cpu", args.config)
    kind = merge_overrides(base, overrides).get("policy", {}).get("head", {}).get("kind", "diffusion")
    if args.head and args.head != kind:
        # Switching the head kind needs a sampler of that kind; keeping the kind keeps the sampler.
        sampler = "flow" if args.head == "flow" else "ddim"
        overrides.insert(0, {"policy": {"head": {"kind": args.head, "sampler": sampler}}})
    return config_from_dict(base, overrides)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="focuspool-train",
        description="Train a FocusPool (or baseline) diffusion policy on a demonstration HDF5 file. "
        "Settings come from a preset, then --config, then the flags below, then --set.",
    )
    parser.add_argument("--data", help="demonstration file (robomimic layout), e.g. data/lift_panda.hdf5")
    parser.add_argument("--out", help="run directory; checkpoints go to OUT/latest and OUT/best")
    parser.add_argument("--preset", choices=["paper", "cpu", "smoke", "custom"],
                        help="recipe to start from: the paper's, one sized for 2 CPU cores (the default), "
                             "or seconds-long for tests; 'custom' is the bare reference defaults")
    parser.add_argument("--config", help="YAML or JSON file of TrainConfig fields, applied over the preset "
                                         "(its own 'preset:' key picks the preset when --preset is not given)")
    parser.add_argument("--pooling", choices=typing.get_args(PoolingMethod),
                        help="pooling method (policy.encoder.pooling.method)")
    parser.add_argument("--stage", choices=["l1", "l2", "l3", "l4"], help="ResNet-18 stage read by the pooling")
    parser.add_argument("--head", choices=["diffusion", "flow"],
                        help="action head: diffusion (DDPM training, DDPM/DDIM sampling) or flow matching")
    parser.add_argument("--epochs", type=int, help="training epochs")
    parser.add_argument("--batch-size", type=int, help="batch size per process")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (cuda trains in bfloat16 autocast)")
    parser.add_argument("--workers", type=int, help="DataLoader worker processes")
    parser.add_argument("--seed", type=int, help="random seed (data order, crops, noise)")
    parser.add_argument("--pretrained", help="local torchvision resnet18 state-dict file for the backbones")
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/latest (model, EMA, optimiser, scheduler, step, RNG); without "
                             "--preset/--config the run's saved config is used, and the flags given override it")
    parser.add_argument("--overwrite", action="store_true", help="delete the run already in OUT and start over")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override any config field, e.g. --set optim.lr=3e-4 --set eval.episodes=10")
    add_debug_flag(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return run_cli("focuspool-train", lambda: _train(args), args.debug)


def _train(args: argparse.Namespace) -> int:
    if args.resume and args.overwrite:
        raise ValueError("--resume and --overwrite contradict each other")
    cfg = _build_cli_config(args)
    if not Path(cfg.data).is_file():
        raise FileNotFoundError(f"data file not found: {cfg.data} (collect one with focuspool-collect)")
    trainer = Trainer(cfg, resume=args.resume, overwrite=args.overwrite)
    result = trainer.fit()
    print(json.dumps(result))
    if result.get("interrupted"):
        print(
            f"focuspool-train: stopped at step {result['step']}; continue with --resume --out {cfg.out}",
            file=sys.stderr,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
