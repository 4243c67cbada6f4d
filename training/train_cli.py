"""focuspool-train: the command line of :mod:`training.train` (flags, presets, --config and
--set overrides into a :class:`training.config.TrainConfig`, then the trainer)."""

from __future__ import annotations

import argparse
import json
import sys
import typing
from pathlib import Path

from clients.cli_support import add_debug_flag, run_cli
from model.config import PoolingMethod

from .checkpoint import read_meta
from .config import TrainConfig, load_config_file, parse_override, preset_dict, resolve_config
from .train import Trainer


def _build_cli_config(args: argparse.Namespace) -> TrainConfig:
    """Preset -> --config file -> direct flags -> --set. With --resume and neither --preset
    nor --config, the starting point is the checkpoint's own config instead of a preset."""
    overrides = [parse_override(text) for text in args.set]
    direct = {
        "data": args.data, "out": args.out, "epochs": args.epochs, "batch_size": args.batch_size,
        "device": args.device, "precision": args.precision, "num_workers": args.workers, "seed": args.seed,
        "pretrained": args.pretrained, "init_from": args.init_from,
    }
    overrides.insert(0, {k: v for k, v in direct.items() if v is not None})
    if args.pooling:
        overrides.insert(0, {"policy": {"encoder": {"pooling": {"method": args.pooling}}}})
    if args.stage:
        overrides.insert(0, {"policy": {"encoder": {"stage": args.stage}}})
    if args.resume and args.preset is None and args.config is None:
        if not args.out:
            raise ValueError("--resume needs --out, the run directory to continue")
        base, file = read_meta(Path(args.out) / "latest")["train_config"], None
    else:
        file_preset = load_config_file(args.config).get("preset") if args.config else None
        if args.preset and file_preset and args.preset != file_preset:
            raise ValueError(f"--preset {args.preset} conflicts with 'preset: {file_preset}' in {args.config}")
        base, file = preset_dict(args.preset or file_preset or "cpu"), args.config
    cfg = resolve_config(base, file, overrides)
    if args.head and args.head != cfg.policy.head.kind:
        # Switching the head kind needs a sampler of that kind; keeping the kind keeps the sampler.
        sampler = "flow" if args.head == "flow" else "ddim"
        cfg = resolve_config(base, file, [{"policy": {"head": {"kind": args.head, "sampler": sampler}}}, *overrides])
    return cfg


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="focuspool-train",
        description="Train a FocusPool (or baseline) diffusion policy on a demonstration HDF5 file. "
        "Settings come from a preset, then --config, then FOCUSPOOL_TRAIN_<FIELD> environment variables "
        "(nested fields joined by __, e.g. FOCUSPOOL_TRAIN_OPTIM__LR=3e-4), then the flags below, then --set.",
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
    parser.add_argument("--device", help="cpu, cuda or cuda:N")
    parser.add_argument("--precision", choices=["auto", "float32", "bfloat16", "bfloat16_encoder"],
                        help="training arithmetic (default auto: bfloat16 autocast on CUDA, float32 on the CPU)")
    parser.add_argument("--workers", type=int, help="DataLoader worker processes")
    parser.add_argument("--seed", type=int, help="random seed (data order, crops, noise)")
    parser.add_argument("--pretrained", help="local torchvision resnet18 state-dict file for the backbones")
    parser.add_argument("--init-from", metavar="CHECKPOINT",
                        help="fine-tune: start from this checkpoint's weights (e.g. runs/A/best; same policy "
                             "config), with a fresh optimiser, schedule and normaliser for this run's --data")
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/latest (model, EMA, optimiser, scheduler, step, RNG); without "
                             "--preset/--config the run's saved config is used, and the flags given override it")
    parser.add_argument("--overwrite", action="store_true", help="delete the run already in OUT and start over")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override any config field, e.g. --set optim.lr=3e-4 --set eval.episodes=10")
    parser.add_argument("--print-config", action="store_true",
                        help="print the complete resolved configuration as JSON and exit (nothing is trained)")
    add_debug_flag(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    return run_cli("focuspool-train", lambda: _train(args), args.debug)


def _train(args: argparse.Namespace) -> int:
    if args.resume and args.overwrite:
        raise ValueError("--resume and --overwrite contradict each other")
    cfg = _build_cli_config(args)
    if args.print_config:
        print(json.dumps(cfg.model_dump(mode="json"), indent=2))
        return 0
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


if __name__ == "__main__":  # python -m training.train_cli / torchrun -m training.train_cli
    sys.exit(main())
