"""Typed training configuration and how one is resolved.

``resolve_config`` is the one way a run's :class:`TrainConfig` is built, through
pydantic-settings sources as the server's settings are (``service.config``): from highest
to lowest, the command line's overrides (direct flags, then ``--set``), environment
variables ``FOCUSPOOL_TRAIN_<FIELD>`` (nested fields joined by ``__``, e.g.
``FOCUSPOOL_TRAIN_OPTIM__LR=3e-4``), a ``--config`` YAML/JSON file, a named preset (or,
on ``--resume``, the checkpoint's own config), and the reference defaults.
"""

from __future__ import annotations

import contextvars
import copy
import json
import os
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from model.config import PolicyConfig
from service.config import DictSource, FileSource, SettingsError, settings_error

ENV_PREFIX = "FOCUSPOOL_TRAIN_"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OptimConfig(_Strict):
    lr: float = Field(1e-4, gt=0)
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = Field(1e-6, ge=0)
    warmup_steps: int = Field(500, ge=0)


class EMAConfig(_Strict):
    enabled: bool = True
    power: float = 0.75
    max_decay: float = 0.9999


class PriorConfig(_Strict):
    weight: float = Field(2e-4, ge=0, description="initial weight of the attention-prior loss")
    decay_steps: int = Field(5000, ge=1, description="steps over which the weight falls linearly to 0")
    sigma: float = Field(1.3, gt=0, description="Gaussian target width in pooling-grid cells")
    apply_to_afa: bool = Field(False, description="also regularise AFA's attention (the paper's ablation)")
    crop_heatmap_weight: float = Field(1.0, ge=0, description="rvt2_crop: constant weight of its heatmap's loss on "
                                       "the same targets (its first stage's own objective; no decay)")


class EvalConfig(_Strict):
    task: str = "lift"
    robot: str = "Panda"
    every_epochs: int = Field(10, ge=0, description="0 disables evaluation during training")
    episodes: int = Field(50, ge=1)
    workers: int = Field(1, ge=1)
    seed_start: int = 100_000
    max_steps: int | None = Field(None, description="per episode; default is the task's")


class TrainConfig(_Strict):
    data: str = Field("data/lift_panda.hdf5", description="demonstration HDF5 file")
    out: str = Field("runs/default", description="run directory")
    preset: Literal["paper", "cpu", "smoke", "custom"] = "custom"
    policy: PolicyConfig = PolicyConfig()
    optim: OptimConfig = OptimConfig()
    ema: EMAConfig = EMAConfig()
    prior: PriorConfig = PriorConfig()
    eval: EvalConfig = EvalConfig()
    batch_size: int = Field(128, ge=1)
    epochs: int = Field(500, ge=1)
    max_steps: int | None = Field(None, ge=1, description="stop after this many optimiser steps")
    num_workers: int = Field(2, ge=0, description="DataLoader worker processes")
    seed: int = 0
    device: str = "cpu"
    precision: Literal["auto", "float32", "bfloat16", "bfloat16_encoder"] = Field(
        "auto", description="training arithmetic: auto is bfloat16 autocast on CUDA and float32 on the CPU; "
                            "bfloat16 runs the whole loss under bfloat16 autocast, bfloat16_encoder only the "
                            "vision encoder (the diffusion head and its loss in float32); on a CPU with bf16 "
                            "units (AVX512_BF16, AMX) either is about twice as fast as float32 "
                            "(benchmarks/train_precision.py); weights, EMA and checkpoints stay float32")
    checkpoint_every_steps: int = Field(500, ge=1, description="how often 'latest' is rewritten")
    log_every_steps: int = Field(10, ge=1)
    pretrained: str | None = Field(None, description="local torchvision resnet18 state-dict file")
    init_from: str | None = Field(
        None, description="fine-tuning: a checkpoint directory (another run's best/ or latest/) whose EMA weights "
                          "start this run, model and EMA alike; its policy config must be this "
                          "run's, while the optimiser, LR schedule, step and normaliser start fresh from this "
                          "run's data")
    action_mode: Literal["absolute", "delta"] = "absolute"
    delta_frame: Literal["auto", "world", "base"] = Field(
        "auto", description="the frame 7-d delta actions were commanded in: auto reads it from the file's env_args "
                            "(robosuite <= 1.4 world, 1.5 the arm's base frame); set it for a file re-processed "
                            "under another robosuite than the one that ran its actions")
    data_split: str = Field("train", min_length=1, description="the demo file's mask/<name> to train on, or 'all'; "
                                                              "a file without any mask/ group trains on all its demos")
    cache_dir: str | None = Field(None, description="where to keep a memory-mapped image cache and the camera "
                                                     "matrices derived from MuJoCo states")
    progress: bool = True

    @field_validator("delta_frame")
    @classmethod
    def _frame_needs_deltas(cls, value: str, info: ValidationInfo) -> str:
        # absolute targets have no commanded frame: a set one would be silently ignored
        if value != "auto" and info.data.get("action_mode") == "absolute":
            raise ValueError(f"delta_frame={value!r} applies to action_mode='delta' only (absolute 10-d "
                             "targets are already in the world frame); leave it 'auto'")
        return value


Arithmetic = Literal["float32", "bfloat16", "bfloat16_encoder"]


def arithmetic(precision: str, device_type: str) -> Arithmetic:
    """What a run computes in: "bfloat16" (the loss under autocast), "bfloat16_encoder"
    (the vision encoder under autocast) or "float32", from ``TrainConfig.precision`` and
    the device type ("cpu" or "cuda")."""
    if precision in ("bfloat16", "bfloat16_encoder"):
        return precision  # type: ignore[return-value]
    return "bfloat16" if precision == "auto" and device_type == "cuda" else "float32"


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """``update`` merged into ``base``, as a new tree sharing no dict or list with either
    (a caller that changes the result must not change a preset)."""
    out = copy.deepcopy(base)
    for k, v in update.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


# Each preset is a set of overrides on the reference defaults above.
PRESETS: dict[str, dict[str, Any]] = {
    # The reference recipe exactly: the release samples with all 100 DDPM steps.
    "paper": {"policy": {"head": {"sampler": "ddpm", "inference_steps": 100}}},
    # Sized for 2 CPU cores and 100 scripted Lift demos (~4,300 frames, ~3,200 training
    # windows, 50 steps of batch 64 per epoch). The encoders dominate a step, so the UNet
    # shrinks to (32, 64, 128), which also keeps a served 10-step DDIM chunk under 25 ms.
    # At 40-48 samples/s, 50 epochs (2,500 steps) take about 65 minutes plus evaluation.
    # The run sees 10x fewer samples than the paper's (5x fewer steps), so the learning
    # rate is 10x higher: on this data 1e-3 reached a diffusion loss of 0.13 by step 410
    # where 3e-4 was at 0.34 (docs/results.md). Warm-up and the prior's decay keep about
    # the paper's share of the run.
    "cpu": {
        "policy": {"head": {"down_dims": [32, 64, 128], "inference_steps": 10}},
        "optim": {"lr": 1e-3, "warmup_steps": 100},
        "prior": {"decay_steps": 500},
        "batch_size": 64,
        "epochs": 50,
        # Loader workers compete with torch's OpenMP threads for the 2 cores: measured
        # 27 samples/s with none against 7 with two; in-process loading waits ~2%.
        "num_workers": 0,
        "checkpoint_every_steps": 100,
        # Two simulator processes: training waits during the evaluation anyway, and ten Lift
        # episodes took 22 s with two against 33 s with one (docs/results.md).
        "eval": {"every_epochs": 10, "episodes": 10, "workers": 2},
    },
    # Seconds, for tests: tiny UNet, a few steps, no evaluation.
    "smoke": {
        "policy": {"head": {"down_dims": [16, 32, 64], "inference_steps": 2}},
        "optim": {"warmup_steps": 2, "lr": 1e-3},
        "prior": {"decay_steps": 10},
        "batch_size": 8,
        "epochs": 1,
        "max_steps": 6,
        "num_workers": 0,
        "checkpoint_every_steps": 3,
        "log_every_steps": 1,
        "eval": {"every_epochs": 0},
        "progress": False,
    },
}


def stored_policy_config(saved: dict[str, Any]) -> dict[str, Any]:
    """A stored policy config with the settings added since whose default changed what the
    method computes filled as the code that wrote it behaved: an ``rvt2_crop`` run from
    before ``crop_target_jitter`` cropped at its heatmap's pick in training (None), not at
    the target. Any other missing setting is left for the model to fill with its default."""
    pooling = saved.get("encoder", {}).get("pooling", {}) if isinstance(saved.get("encoder"), dict) else {}
    if not isinstance(pooling, dict) or pooling.get("method") != "rvt2_crop" or "crop_target_jitter" in pooling:
        return saved
    return _merge(saved, {"encoder": {"pooling": {"crop_target_jitter": None}}})


def normalised_train_config(saved: dict[str, Any]) -> dict[str, Any]:
    """A stored training config read through today's model: a setting added since (at any
    depth) counts as its default, or as the writing code behaved where that differs
    (:func:`stored_policy_config`), so configs of different versions compare by what they
    mean. One this version cannot read is filled at the top level only."""
    if isinstance(saved.get("policy"), dict):
        saved = {**saved, "policy": stored_policy_config(saved["policy"])}
    try:
        return TrainConfig.model_validate(saved).model_dump(mode="json")
    except Exception:  # noqa: BLE001 - pydantic's errors, or a config that is not a mapping of fields
        return {**TrainConfig().model_dump(mode="json"), **saved}


def dotted_differences(a: Any, b: Any, path: str = "") -> list[str]:
    """``name (a vs b)`` for every leaf in which two nested dicts (two configs) differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b))
                for d in dotted_differences(a.get(k), b.get(k), f"{path}.{k}" if path else k)]
    return [] if a == b else [f"{path} ({a!r} vs {b!r})"]


def parse_override(text: str) -> dict[str, Any]:
    """``a.b.c=value`` -> {"a": {"b": {"c": value}}}; the value is parsed as YAML."""
    if "=" not in text:
        raise ValueError(f"override {text!r} must look like key.path=value")
    key, raw = text.split("=", 1)
    value: Any = yaml.safe_load(raw)
    for part in reversed(key.strip().split(".")):
        value = {part: value}
    return value


def load_config_file(path: str | Path) -> dict[str, Any]:
    text = Path(path).read_text()
    loaded = json.loads(text) if str(path).endswith(".json") else yaml.safe_load(text)
    if loaded is not None and not isinstance(loaded, dict):
        raise ValueError(f"{path} must hold a mapping of TrainConfig fields")
    return loaded or {}


def merge_overrides(base: dict[str, Any], overrides: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    data = copy.deepcopy(base)
    for o in overrides or []:
        data = _merge(data, o)
    return data


def config_from_dict(base: dict[str, Any], overrides: list[dict[str, Any]] | None = None) -> TrainConfig:
    return TrainConfig.model_validate(merge_overrides(base, overrides))


def preset_dict(preset: str = "custom") -> dict[str, Any]:
    """A named preset's fields (what it changes from the reference defaults), with its name."""
    if preset != "custom" and preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)} or 'custom'")
    data = _merge({}, PRESETS.get(preset, {}))  # the caller's to change, never the preset itself
    data["preset"] = preset
    return data


_SOURCES: contextvars.ContextVar[tuple[dict[str, Any], Path | None]] = contextvars.ContextVar(
    "focuspool_train_sources", default=({}, None))


class _TrainSettings(TrainConfig, BaseSettings):
    """TrainConfig read through pydantic-settings' sources (see the module doc). Used only
    inside :func:`resolve_config`: a config rebuilt from a checkpoint never reads the
    environment."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, env_nested_delimiter="__", extra="forbid",
                                      case_sensitive=False)

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        base, file = _SOURCES.get()
        return (init_settings, env_settings, FileSource(settings_cls, file), DictSource(settings_cls, base))


def _check_environment() -> None:
    """A ``FOCUSPOOL_TRAIN_*`` variable that names no field is an error, not silently
    ignored (a typo would otherwise change nothing without a word)."""
    for name in sorted(os.environ):
        if not name.upper().startswith(ENV_PREFIX):
            continue
        model: Any = TrainConfig
        for part in name[len(ENV_PREFIX):].lower().split("__"):
            fields = getattr(model, "model_fields", None)
            if fields is None or part not in fields:
                raise SettingsError(f"environment variable {name} names no training setting "
                                    f"(FOCUSPOOL_TRAIN_<FIELD>, nested fields joined by __)")
            model = fields[part].annotation


def resolve_config(base: dict[str, Any], file: str | Path | None = None,
                   overrides: list[dict[str, Any]] | None = None) -> TrainConfig:
    """``overrides`` (merged in order) over ``FOCUSPOOL_TRAIN_*`` variables over ``file`` over
    ``base`` (a preset's dict, or a saved config) over the defaults. Errors name the field."""
    _check_environment()
    token = _SOURCES.set((base, Path(file) if file else None))
    try:
        resolved = _TrainSettings(**merge_overrides({}, overrides))
    except ValidationError as exc:
        raise settings_error(exc) from None
    finally:
        _SOURCES.reset(token)
    return TrainConfig.model_validate(resolved.model_dump())


def build_config(
    preset: str = "custom",
    file: str | Path | None = None,
    overrides: list[dict[str, Any]] | None = None,
) -> TrainConfig:
    """A named preset, a config file and overrides resolved (:func:`resolve_config`)."""
    return resolve_config(preset_dict(preset), file, overrides)
