"""The training loop: data, optimiser, EMA, attention prior, checkpoints, evaluation, logs."""

from __future__ import annotations

import contextlib
import copy
import fcntl
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from datetime import timedelta
from pathlib import Path
from typing import Any

import h5py
import torch
from torch.utils.data import DataLoader

from clients.files import write_json_atomic
from model.config import PolicyConfig
from model.policy import FocusPoolPolicy
from model.resnet import ResNet18Trunk

from .checkpoint import (
    CheckpointError,
    load_policy_weights,
    load_train_state,
    read_meta,
    recover_checkpoint,
    save_checkpoint,
)
from .config import TrainConfig, arithmetic, dotted_differences, normalised_train_config, stored_policy_config
from .data.dataset import DemoDataset, describe_target_report
from .data.reader import embodiment, training_split
from .data.stats import stats_to_lists
from .data.targets import stage_grid
from .determinism import EpochOrder, SeededWindows, rng_state, seed_all, set_rng_state
from .ema import EMA
from .pretrained import load_resnet18_file
from .provenance import bf16_units, code_version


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
# What decides the data order or the targets: a resume that changed one would train on
# other windows than its checkpoint's normaliser and sampler position describe
_RESUME_FIXED = ("seed", "batch_size", "data_split", "action_mode")
#: the policy's modules fitted to the data trained on, not learned: a fine-tuned run keeps its own
_NORMALISERS = ("state_normalizer", "action_normalizer")


def _bf16_units_note(arith: str, device_type: str) -> str:
    """Which bf16 units a CPU bfloat16 run computes on: without AVX512_BF16 or AMX
    autocast is emulated, and slower than float32."""
    if device_type != "cpu" or arith == "float32":
        return ""
    units = bf16_units()
    if units:
        return f"; this CPU's bf16 units: {', '.join(units)}"
    return ("; WARNING: this CPU has no bf16 units (no avx512_bf16, no amx_bf16): bfloat16 is emulated "
            "here and slower than float32")


def _described(arith: str) -> str:
    return {"bfloat16": "bfloat16 autocast",
            "bfloat16_encoder": "bfloat16 autocast in the vision encoder, the head in float32"}.get(arith, arith)


LOCK_FILE = ".train.lock"
PENDING_EVAL_FILE = ".pending_eval.json"
_RUN_ARTIFACTS = ("latest", "best", "metrics.jsonl", "config.json", "plots", "evals", PENDING_EVAL_FILE)


class NonFiniteLoss(ValueError):
    """The loss or a gradient became NaN or infinite: training stops, and no checkpoint
    is written from that state (``latest``/``best`` keep the last finite one)."""


class RunDirectoryBusy(OSError):
    """Another process is training into the same run directory."""


def _run_artifacts(out: Path) -> list[Path]:
    """What a run writes into its directory, half-finished checkpoint saves included."""
    if not out.is_dir():
        return []
    return [p for p in out.iterdir() if p.name in _RUN_ARTIFACTS or p.name.startswith((".latest.", ".best."))]



def policy_config_differences(saved: dict, current: PolicyConfig) -> list[str]:
    """The dotted names of the settings in which a checkpoint's policy config and this
    run's differ. The saved config is read through today's model first, so a setting
    added since it was written counts as its default (a checkpoint of an older version
    resumes), while any setting it does name must match."""
    try:
        filled = PolicyConfig.model_validate(stored_policy_config(saved)).model_dump(mode="json")
    except Exception as exc:  # a config this version cannot read at all
        return [f"(unreadable: {exc})"]
    return dotted_differences(filled, current.model_dump(mode="json"))

class Trainer:
    def __init__(self, cfg: TrainConfig, resume: bool = False, overwrite: bool = False) -> None:
        self.cfg = cfg
        self.out = Path(cfg.out)
        # the sources as they are now, while the modules just imported are the ones on disk
        # (data loading can take minutes, during which a checkout may change)
        self.code = code_version()
        self._setup_processes()
        if not resume:
            with self._run_dir_lock():  # --overwrite must not delete a live run's files
                self._claim_out_dir(overwrite)
        # claimed again under fit's lock: the lock is let go while the data loads, and a
        # second fresh training of this directory may have finished a run there meanwhile
        self._claim_at_fit = not resume
        self._resuming = resume
        seed_all(cfg.seed)

        self._load_data()
        self._build_model()
        self._build_optimizer()
        self.step = 0
        self._saved_step = -1
        self._signal: int | None = None  # set by the handler, this process only
        self._stopped = False  # all ranks agreed to stop at this step
        self._pending_eval = -1  # an evaluation a stop skipped, run first on resume
        self.best_success: float | None = None
        if resume:
            with self._run_dir_lock():  # a refused resume must not write into a live run's log
                self._resume()

    def _setup_processes(self) -> None:
        """This process's rank and device, the arithmetic, and the process group of a
        multi-process run."""
        cfg = self.cfg
        self.rank = int(os.environ.get("RANK", 0))
        self.world = int(os.environ.get("WORLD_SIZE", 1))
        self.device = torch.device(cfg.device)
        if self.world > 1 and self.device.type == "cuda":  # one GPU per process, whatever the index given
            self.device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        self.arithmetic = arithmetic(cfg.precision, self.device.type)
        if self.rank == 0:
            print(f"focuspool-train: arithmetic: {_described(self.arithmetic)} on {self.device.type} "
                  f"(precision={cfg.precision}){_bf16_units_note(self.arithmetic, self.device.type)}",
                  file=sys.stderr)
        if self.world > 1 and not torch.distributed.is_initialized():
            backend = "nccl" if self.device.type == "cuda" else "gloo"
            torch.distributed.init_process_group(backend, timeout=_COLLECTIVE_TIMEOUT)

    def _load_data(self) -> None:
        """The demo file's embodiment and the training windows (with attention targets),
        and the report of how many frames have targets."""
        cfg = self.cfg
        pcfg = cfg.policy
        grid = stage_grid(pcfg.encoder.stage, pcfg.encoder.image_hw[0])
        split, note = cfg.data_split, None
        #: the robot, frame and control rate of the demos (the bundle's ``action`` repeats them)
        self.embodiment: dict[str, Any] = {}
        with contextlib.suppress(OSError), h5py.File(cfg.data, "r") as f:  # unreadable: the dataset says why
            split, note = training_split(f, cfg.data_split)
            self.embodiment = embodiment(f)
        if note and self.rank == 0:
            print(f"focuspool-train: {note}", file=sys.stderr)
        self.dataset = DemoDataset(
            cfg.data,
            split=split,
            own_stats=True,  # the normaliser of the demos trained on, whichever split they are
            n_obs_steps=pcfg.n_obs_steps,
            horizon=pcfg.horizon,
            n_action_steps=pcfg.n_action_steps,
            crop=pcfg.encoder.image_hw[0],
            random_crop=True,
            grid_hw=grid,
            cameras=pcfg.encoder.cameras,
            action_mode=cfg.action_mode,
            delta_frame=cfg.delta_frame,
            seed=cfg.seed,
            cache_dir=cfg.cache_dir,
            sigma=cfg.prior.sigma,
        )
        self._report_targets(cfg)

    def _build_model(self) -> None:
        """The policy with the data's normaliser (and pretrained trunks), its EMA copy and,
        across processes, its DistributedDataParallel wrapper."""
        cfg, pcfg = self.cfg, self.cfg.policy
        self.policy = FocusPoolPolicy(pcfg)
        self.policy.set_normalizer(self.dataset.stats)
        if cfg.pretrained:
            # every ResNet-18 of the policy: the backbones and the crop baseline's second trunk
            # (left random, that baseline alone would train a full ResNet from scratch)
            for trunk in (m for m in self.policy.modules() if isinstance(m, ResNet18Trunk)):
                load_resnet18_file(trunk, cfg.pretrained)
        # a resume takes its weights from its own checkpoint, and where they began from its meta
        fine_tune = cfg.init_from and not self._resuming
        self.init_source = self._load_initial_weights(cfg.init_from) if fine_tune else None
        self.policy.to(self.device)
        if self.world > 1:  # same initial weights everywhere, but each rank its own noise
            seed_all(cfg.seed + self.rank)
        self.ema = EMA(copy.deepcopy(self.policy), cfg.ema.power, cfg.ema.max_decay) if cfg.ema.enabled else None
        self.model: torch.nn.Module = self.policy
        if self.world > 1:
            self.model = torch.nn.parallel.DistributedDataParallel(self.policy)

    def _load_initial_weights(self, source: str) -> dict[str, Any]:
        """Fine-tuning's start: another checkpoint's EMA weights, all but its normaliser,
        which stays the one of this run's data (the one the bundle will serve with).
        Returns what the checkpoints record of where the weights came from."""
        meta = read_meta(source)
        saved = meta["train_config"]
        # (action_dim there tells 7-d deltas from 10-d absolute targets)
        changed = policy_config_differences(saved["policy"], self.cfg.policy)
        if changed:
            raise ValueError(f"init_from {source}: its policy config differs from this run's in {', '.join(changed)}")
        own = {k for k in self.policy.state_dict() if k.split(".")[0] in _NORMALISERS}
        weights = {k: v for k, v in load_policy_weights(source).items() if k not in own}
        missing, unexpected = self.policy.load_state_dict(weights, strict=False)
        if set(missing) - own or unexpected:
            raise ValueError(f"init_from {source}: its weights do not fit this policy (missing "
                             f"{sorted(set(missing) - own)[:5]}, unexpected {unexpected[:5]})")
        if self.rank == 0:
            print(f"focuspool-train: weights from {source} (step {meta['step']}); optimiser, schedule and "
                  "normaliser start fresh", file=sys.stderr)
        return {"checkpoint": str(source), "step": int(meta["step"]), "dataset_sha256": meta["dataset_sha256"],
                "code": meta.get("code")}

    def _build_optimizer(self) -> None:
        """AdamW, the epoch order of the batches, the step budget and the LR schedule."""
        cfg = self.cfg
        self.optimizer = torch.optim.AdamW(
            self.policy.parameters(), lr=cfg.optim.lr, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay
        )
        self.order = EpochOrder(len(self.dataset), cfg.batch_size, cfg.seed, self.rank, self.world)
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
            "embodiment": self.embodiment,
            "evaluation": evaluation,
            "best_success": self.best_success,
            "code": self.code,
            "init_from": self.init_source,
        }

    def save_latest(self) -> None:
        """Every rank must call this: each one's RNG state goes into the checkpoint."""
        if self._saved_step == self.step:
            return
        rng = rng_state(self.device)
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

    def _apply_optim_settings(self) -> None:
        """This run's optimiser settings over the restored state: ``load_state_dict`` puts
        back the saved learning rate, betas and weight decay (and the schedule's base rate),
        which would silently undo a changed ``optim.*`` that the resume reports as changed.
        With unchanged settings this recomputes the very same values."""
        o = self.cfg.optim
        self.scheduler.base_lrs = [o.lr for _ in self.optimizer.param_groups]
        for group, lam in zip(self.optimizer.param_groups, self.scheduler.lr_lambdas):
            group.update(betas=tuple(o.betas), weight_decay=o.weight_decay, initial_lr=o.lr,
                         lr=o.lr * lam(self.scheduler.last_epoch))
        self.scheduler._last_lr = [g["lr"] for g in self.optimizer.param_groups]

    def _resume(self) -> None:
        latest = self.out / "latest"
        meta = read_meta(latest)
        state = load_train_state(latest)
        saved = meta["train_config"]
        changed = policy_config_differences(saved["policy"], self.cfg.policy)
        if changed:
            raise ValueError(f"cannot resume {latest}: its policy config differs from this run's in "
                             f"{', '.join(changed)}")
        filled = normalised_train_config(saved)  # settings added since count as their defaults
        for key in _RESUME_FIXED:
            if filled[key] != getattr(self.cfg, key):
                raise ValueError(f"cannot resume {latest}: it was trained with {key}={filled[key]}, this run has "
                                 f"{getattr(self.cfg, key)}")
        # judged on the device it was trained on; a checkpoint from before the setting
        # existed trained as "auto" did
        saved_precision, saved_device = saved.get("precision", "auto"), torch.device(saved.get("device", "cpu"))
        saved_arithmetic = arithmetic(saved_precision, saved_device.type)
        if saved_arithmetic != self.arithmetic:
            raise ValueError(
                f"cannot resume {latest}: it was trained with precision={saved_precision} on {saved_device.type} "
                f"({_described(saved_arithmetic)}), this run has precision={self.cfg.precision} on "
                f"{self.device.type} ({_described(self.arithmetic)}): a different arithmetic halfway through is "
                "a different recipe")
        if meta["dataset_sha256"] != self.dataset.dataset_sha256:
            raise ValueError(f"cannot resume {latest}: {self.cfg.data} is not the data set it was trained on (sha256 "
                             "differs)")
        if int(meta.get("world_size", 1)) != self.world:
            raise ValueError(f"cannot resume {latest}: it was trained by {meta.get('world_size', 1)} process(es), this "
                             f"run has {self.world}")
        filled.pop("preset", None)
        changed = dotted_differences(filled, {k: v for k, v in self.cfg.model_dump(mode="json").items()
                                               if k != "preset"})
        if changed and self.rank == 0:
            print(f"focuspool-train: resuming with changed settings: {', '.join(changed)}", file=sys.stderr)
        self.policy.load_state_dict(state["model"])
        self.init_source = meta.get("init_from")
        if self.ema is not None:
            self.ema.model.load_state_dict(load_policy_weights(latest))
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self._apply_optim_settings()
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
        marker = self.out / PENDING_EVAL_FILE
        if self._pending_eval < 0 and marker.is_file():  # killed during the evaluation of this very step
            try:
                pending = json.loads(marker.read_text())
                if int(pending["step"]) == self.step:
                    self._pending_eval = int(pending["epoch"])
            except (ValueError, KeyError, TypeError):
                pass  # written atomically, so this is not ours: ignore it
        rng = state["rng"]
        set_rng_state(rng[self.rank] if isinstance(rng, list) else rng, self.device)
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
        with self._run_dir_lock():
            return self._fit(until_step)

    @contextlib.contextmanager
    def _run_dir_lock(self):
        """One writer per run directory: a second training of the same directory (a suite
        run again while an orphaned trainer still writes, say) is refused, naming the
        holder. The lock is the kernel's, so a process that dies releases it."""
        verdict: list[str | None] = [None]
        handle = None
        if self.rank == 0:
            try:
                self.out.mkdir(parents=True, exist_ok=True)
                handle = open(self.out / LOCK_FILE, "a+")
            except OSError as exc:
                verdict[0] = f"cannot use {self.out}: {exc}"
            else:
                try:
                    # POSIX record locks, not flock: forked DataLoader workers do not inherit
                    # them, so a killed trainer's lock goes with it, not with its last worker
                    fcntl.lockf(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except (BlockingIOError, PermissionError):  # EAGAIN or EACCES: another holds it
                    handle.seek(0)
                    holder = handle.read().strip() or "unknown"
                    handle.close()
                    handle = None
                    verdict[0] = (f"{self.out} is being trained by another process (pid {holder}); wait for it "
                                  "to finish or stop it first")
                except OSError as exc:  # a file system without locks (some NFS, Lustre): train unguarded
                    handle.close()
                    handle = None
                    print(f"focuspool-train: warning: {self.out} cannot be locked ({exc}); nothing stops a "
                          "second training of it", file=sys.stderr)
                else:
                    handle.seek(0)
                    handle.truncate()
                    handle.write(f"{os.getpid()}\n")
                    handle.flush()
        if self.world > 1:
            torch.distributed.broadcast_object_list(verdict, src=0)
        if verdict[0] is not None:
            raise RunDirectoryBusy(verdict[0])
        try:
            yield
        finally:
            if handle is not None:
                handle.close()

    def _fit(self, until_step: int | None) -> dict[str, Any]:
        cfg = self.cfg
        stop_at = self.total_steps if until_step is None else min(until_step, self.total_steps)
        self.out.mkdir(parents=True, exist_ok=True)
        if self._claim_at_fit:
            self._claim_at_fit = False
            self._claim_out_dir(overwrite=False)  # nothing of this run is written yet
        if self.rank == 0:
            (self.out / "config.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2))
        self._log({"event": "data", "step": self.step, "attention_targets": self.target_report,
                   "attention_prior": self.prior_state, "code": self.code})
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
            # a `best` that a dead save moved aside is still the best: put back, not replaced
            recover_checkpoint(self.out / "best")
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
        untargeted = [cam for cam, v in report["views"].items() if v["target_frames"] == 0]
        if cfg.policy.encoder.pooling.method == "rvt2_crop" and (not applies or untargeted):
            # Each view's heatmap learns from nothing else: that view's crops would sit wherever
            # its untrained heatmap points, and the comparison would be against a broken baseline.
            why = ("prior.crop_heatmap_weight is 0" if not applies
                   else f"no frame of the training data has an attention target in {', '.join(untargeted)} (" +
                   "; ".join(describe_target_report(report)) + ")")
            raise ValueError(f"pooling rvt2_crop trains its crop heatmap on the attention targets only, and {why}")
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

    def _epoch_loader(self) -> DataLoader:
        """The batches of the epoch ``self.order`` is set to, from where it stands."""
        cfg = self.cfg
        loader_kwargs: dict[str, Any] = {}
        if cfg.num_workers > 0:
            loader_kwargs = {"persistent_workers": False, "prefetch_factor": 4}
        return DataLoader(
            SeededWindows(self.dataset, cfg.seed),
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

    def _train_step(self, batch: Any, autocast: Any) -> tuple[dict[str, torch.Tensor], float, float]:
        """One optimisation step on ``batch``: the losses, the prior's weight and the
        learning rate it trained with. Nothing non-finite reaches the weights."""
        batch = _to_device(batch, self.device)
        weight = prior_weight(self.cfg, self.step) if self.prior_active else 0.0
        with autocast:
            losses = self.model(batch, prior_weight=weight)
        self._require_finite(losses, "loss")
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        self._require_finite(losses, "gradient")
        lr = self.optimizer.param_groups[0]["lr"]  # the rate this step trains with, logged by the loop
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        if self.ema is not None:
            self.ema.update(self.policy, self.step)
        return losses, weight, lr

    def _loop(self, stop_at: int, progress: Any) -> dict[str, float]:
        cfg = self.cfg
        per_epoch = self.order.batches_per_epoch()
        autocast = (
            torch.autocast(self.device.type, dtype=torch.bfloat16) if self.arithmetic == "bfloat16"
            else contextlib.nullcontext()
        )
        self.policy.encoder_autocast = torch.bfloat16 if self.arithmetic == "bfloat16_encoder" else None
        if self._pending_eval >= 0:
            epochs_done, self._pending_eval = self._pending_eval, -1
            # `latest` still says pending: rewritten before the evaluation (as at any epoch's
            # end), or a stop during it would leave the evaluation to be run again on every resume
            self._saved_step = -1
            self._end_of_epoch(epochs_done)
            if self._should_stop():
                self._stopped = True
                return {}
        samples_seen, wait_time, step_time, window_start = 0, 0.0, 0.0, time.perf_counter()
        last = {}
        while self.step < stop_at:
            epoch, in_epoch = divmod(self.step, per_epoch)
            self.order.epoch, self.order.start = epoch, in_epoch
            self.model.train()
            fetch_start = time.perf_counter()
            for batch in self._epoch_loader():
                got = time.perf_counter()
                wait_time += got - fetch_start
                losses, weight, lr = self._train_step(batch, autocast)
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
                        "lr": lr,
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
                    paused = time.perf_counter()
                    self.save_latest()
                    window_start += time.perf_counter() - paused  # samples/s counts training time only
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
                paused = time.perf_counter()
                self._end_of_epoch(epochs_done)
                window_start += time.perf_counter() - paused  # an evaluation is not training time
                if self._should_stop():  # a signal during the evaluation
                    self._stopped = True
                    break
        return last

    def _require_finite(self, losses: dict[str, torch.Tensor], what: str) -> None:
        """Stop (NonFiniteLoss) before a NaN or infinity reaches the weights: checked on
        the loss before the backward pass and on every gradient after it."""
        if what == "loss":
            finite = bool(torch.isfinite(losses["loss"].detach()))
        else:
            grads = [p.grad.detach() for p in self.model.parameters() if p.grad is not None]
            finite = not grads or bool(torch.isfinite(torch.stack([g.abs().max() for g in grads])).all())
        if finite:
            return
        values = ", ".join(f"{k} {float(v.detach()):.4g}" for k, v in losses.items())
        self._log({"event": "non_finite", "what": what, "step": self.step,
                   **{k: float(v.detach()) for k, v in losses.items()}})
        raise NonFiniteLoss(
            f"training stopped at step {self.step}: the {what} is not finite ({values}); nothing was saved from "
            f"this state, and latest/ and best/ in {self.out} are as they were. Check the data and the learning "
            "rate (optim.lr), then --resume from the last checkpoint")

    def _end_of_epoch(self, epochs_done: int) -> None:
        if not self._eval_due(epochs_done):
            return
        # Saved first: a simulator failure during the evaluation must not cost the training.
        self.save_latest()
        if self.rank == 0:
            # A process killed during the evaluation (no graceful stop, so `latest` cannot say
            # so) finds this marker on resume and evaluates then, instead of never.
            write_json_atomic(self.out / PENDING_EVAL_FILE, {"step": self.step, "epoch": epochs_done})
            self._evaluate(epochs_done)
            (self.out / PENDING_EVAL_FILE).unlink(missing_ok=True)
        if self.world > 1:
            torch.distributed.barrier()

    def _evaluate(self, epochs_done: int) -> None:
        from .evaluate import evaluate_policy

        e = self.cfg.eval
        # Sampling noise in the evaluation must not move the training RNG: `latest` was saved
        # before it, and a run resumed from there must continue exactly as this one does.
        rng = rng_state(self.device)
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
            set_rng_state(rng, self.device)
        summary = result.summary()
        self._log({"event": "eval", "step": self.step, "epoch": epochs_done, **summary})
        if self.best_success is None or summary["success_rate"] > self.best_success:
            self.best_success = summary["success_rate"]
            self.save_best(summary)
        self._plot()

    def _plot(self) -> None:
        from .plots import plot_metrics

        plot_metrics(self.out / "metrics.jsonl", self.out / "plots")


if __name__ == "__main__":  # python -m training.train, as older docs and scripts say it
    # The entry point is training.train_cli. Run as __main__, this module is not
    # "training.train" in sys.modules, so importing the CLI would load it a second time
    # (two Trainer classes); registering it under its name first keeps one.
    sys.modules.setdefault("training.train", sys.modules[__name__])
    from training.train_cli import main

    sys.exit(main())
