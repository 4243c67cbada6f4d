"""Checkpoint directories: written whole or not at all, verified on load.

A checkpoint is a directory::

    policy.safetensors   EMA policy weights (what evaluation and export use)
    train_state.pt       optional: raw weights, optimiser, scheduler, step, RNG
                         (tensors and plain containers only, read with weights_only=True)
    meta.json            policy config, training config, step, provenance and the
                         sha256 of each file above; written last

The directory is assembled under a temporary name and renamed into place, so a
crash never leaves a half-written checkpoint under the real name.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from clients.hashing import sha256_file
from model.config import PolicyConfig
from model.policy import FocusPoolPolicy

POLICY_FILE = "policy.safetensors"
STATE_FILE = "train_state.pt"
META_FILE = "meta.json"


class CheckpointError(ValueError):
    """A checkpoint that is missing, incomplete or corrupt (a user error: one line, exit 2)."""


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(
    directory: str | Path,
    policy: FocusPoolPolicy,
    meta: dict[str, Any],
    train_state: dict[str, Any] | None = None,
) -> Path:
    """Only one process writes a given checkpoint (rank 0 of a run)."""
    directory = Path(directory)
    recover_checkpoint(directory)
    # Leftovers of a writer that died mid-save are never the checkpoint.
    for stale in [
        *directory.parent.glob(f".{directory.name}.tmp-*"),
        *directory.parent.glob(f".{directory.name}.old-*"),
    ]:
        shutil.rmtree(stale, ignore_errors=True)
    suffix = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp = directory.with_name(f".{directory.name}.tmp-{suffix}")
    tmp.mkdir(parents=True)
    weights = {k: v.detach().contiguous().cpu() for k, v in policy.state_dict().items()}
    save_file(weights, tmp / POLICY_FILE)
    files = [POLICY_FILE]
    if train_state is not None:
        torch.save(train_state, tmp / STATE_FILE)
        files.append(STATE_FILE)
    full_meta = {
        **meta,
        "policy_config": policy.cfg.model_dump(mode="json"),
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "files": {name: sha256_file(tmp / name) for name in files},
    }
    (tmp / META_FILE).write_text(json.dumps(full_meta, indent=2))
    for name in [*files, META_FILE]:
        _fsync(tmp / name)
    # Swap in: move the old checkpoint aside, then rename the new one into place. A crash
    # between the two renames leaves only the aside copy: readers fall back to it and the
    # next save puts it back first.
    old = directory.with_name(f".{directory.name}.old-{suffix}")
    if directory.exists():
        directory.rename(old)
    tmp.rename(directory)
    _fsync(directory.parent)
    shutil.rmtree(old, ignore_errors=True)
    return directory


def _aside_copy(directory: Path) -> Path | None:
    """The newest whole copy that a save moved aside, when the checkpoint itself is gone."""
    candidates = sorted(
        directory.parent.glob(f".{directory.name}.old-*"), key=lambda p: p.stat().st_mtime, reverse=True
    )
    for aside in candidates:
        if (aside / META_FILE).is_file():
            return aside
    return None


def resolve_checkpoint(directory: str | Path) -> Path:
    """Where to read a checkpoint from: itself, or, if a save died between its two renames,
    the copy it moved aside. Reading never renames anything (several readers may race)."""
    directory = Path(directory)
    if directory.exists():
        return directory
    return _aside_copy(directory) or directory


def recover_checkpoint(directory: str | Path) -> None:
    """For the writer: put an aside copy back under the checkpoint's name."""
    directory = Path(directory)
    if not directory.exists() and (aside := _aside_copy(directory)) is not None:
        aside.rename(directory)


def read_meta(directory: str | Path) -> dict[str, Any]:
    directory = resolve_checkpoint(directory)
    meta_path = directory / META_FILE
    if not meta_path.is_file():
        raise CheckpointError(f"{directory} is not a checkpoint: {META_FILE} is missing")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{meta_path} is corrupt: {exc}") from exc
    for name, digest in meta.get("files", {}).items():
        path = directory / name
        if not path.is_file():
            raise CheckpointError(f"checkpoint {directory} is incomplete: {name} is missing")
        if sha256_file(path) != digest:
            raise CheckpointError(f"checkpoint {directory} is corrupt: {name} does not match its sha256 in {META_FILE}")
    return meta


def load_policy(directory: str | Path) -> tuple[FocusPoolPolicy, dict[str, Any]]:
    """The EMA policy of a checkpoint, in eval mode, and its metadata."""
    directory = resolve_checkpoint(directory)
    meta = read_meta(directory)
    policy = FocusPoolPolicy(PolicyConfig.model_validate(meta["policy_config"]))
    missing, unexpected = policy.load_state_dict(load_policy_weights(directory), strict=False)
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {directory} does not fit its config: missing {missing[:5]}, unexpected "
                              f"{unexpected[:5]}")
    return policy.eval(), meta


def load_policy_weights(directory: str | Path) -> dict[str, torch.Tensor]:
    """The EMA weights of a checkpoint, without building a policy (a resume loads them into
    its own EMA model)."""
    return load_file(str(resolve_checkpoint(directory) / POLICY_FILE))


def load_train_state(directory: str | Path) -> dict[str, Any]:
    directory = resolve_checkpoint(directory)
    read_meta(directory)
    path = directory / STATE_FILE
    if not path.is_file():
        raise CheckpointError(f"checkpoint {directory} has no training state to resume from")
    return torch.load(path, map_location="cpu", weights_only=True)
