"""Loading a local torchvision-layout ResNet-18 weight file into the kept layers."""

from __future__ import annotations

from pathlib import Path

import torch

from model.resnet import ResNet18Trunk


def load_resnet18_file(trunk: ResNet18Trunk, path: str | Path) -> list[str]:
    """Loads ``path`` (a torchvision ``resnet18`` state dict saved with torch.save) with
    ``weights_only=True`` so the file cannot run code. Returns the keys copied."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pretrained weight file not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or unsafe files
        raise ValueError(f"cannot read {path} as a weights-only state dict: {exc}") from exc
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds a {type(state).__name__}, not a state dict")
    try:
        return trunk.load_torchvision_state_dict(state)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
