"""ResNet-18 truncated after a chosen stage, with torchvision's parameter names.

Stages that come after the chosen one are never built, so they cost neither
parameters nor compute. The names match torchvision's ``resnet18`` so that a
state dict saved from torchvision loads into the kept layers.
"""

from __future__ import annotations

from typing import Literal, Mapping

import torch
from torch import nn

Stage = Literal["l1", "l2", "l3", "l4"]
NormKind = Literal["group", "batch"]

STAGES: tuple[Stage, ...] = ("l1", "l2", "l3", "l4")
STAGE_CHANNELS: dict[Stage, int] = {"l1": 64, "l2": 128, "l3": 256, "l4": 512}
# Spatial reduction of the stem (stride-2 conv + stride-2 max-pool) and each stage.
_STAGE_STRIDES: dict[Stage, int] = {"l1": 1, "l2": 2, "l3": 2, "l4": 2}


def _norm(kind: NormKind, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    return nn.GroupNorm(channels // 16, channels)


class BasicBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, stride: int, norm: NormKind) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False)
        self.bn1 = _norm(norm, out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1, bias=False)
        self.bn2 = _norm(norm, out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), _norm(norm, out_ch)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Trunk(nn.Module):
    """Stem plus stages ``layer1`` .. the chosen stage of ResNet-18."""

    def __init__(self, stage: Stage = "l2", norm: NormKind = "group") -> None:
        super().__init__()
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        self.stage = stage
        self.norm = norm
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = _norm(norm, 64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = 64
        for name in STAGES[: STAGES.index(stage) + 1]:
            out_ch = STAGE_CHANNELS[name]
            blocks = nn.Sequential(
                BasicBlock(in_ch, out_ch, _STAGE_STRIDES[name], norm),
                BasicBlock(out_ch, out_ch, 1, norm),
            )
            self.add_module(f"layer{name[1]}", blocks)
            in_ch = out_ch
        self.out_channels = in_ch
        # oneDNN's CPU convolutions are several times faster on NHWC tensors (7x for a
        # training step measured on 2 cores); the layout is invisible to callers.
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.contiguous(memory_format=torch.channels_last)
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for name in STAGES[: STAGES.index(self.stage) + 1]:
            x = getattr(self, f"layer{name[1]}")(x)
        return x

    def load_torchvision_state_dict(self, state_dict: Mapping[str, torch.Tensor]) -> list[str]:
        """Copy the kept layers' weights from a torchvision resnet18 state dict.

        With GroupNorm only convolution weights are taken (BatchNorm statistics and
        affine terms do not carry over to GroupNorm); with BatchNorm everything of
        the kept layers is taken. Keys of later stages and ``fc`` are ignored.
        Returns the loaded keys; raises ValueError naming missing or misshapen keys.
        """
        own = self.state_dict()
        wanted = [k for k in own if self.norm == "batch" or _is_conv_weight(k)]
        missing = [k for k in wanted if k not in state_dict]
        misshapen = [
            f"{k}: file {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}"
            for k in wanted
            if k in state_dict and tuple(state_dict[k].shape) != tuple(own[k].shape)
        ]
        if missing or misshapen:
            problems = []
            if missing:
                problems.append(f"missing keys {missing[:5]}{' ...' if len(missing) > 5 else ''}")
            if misshapen:
                problems.append(f"wrong shapes {misshapen[:5]}")
            raise ValueError(
                "state dict does not fit a torchvision resnet18 truncated at "
                f"{self.stage}: " + "; ".join(problems)
            )
        with torch.no_grad():
            for k in wanted:
                own[k].copy_(state_dict[k])
        return wanted


def _is_conv_weight(key: str) -> bool:
    # Conv weights: conv1.weight, layerX.Y.convZ.weight, layerX.Y.downsample.0.weight.
    return key.endswith(".weight") and ("conv" in key or "downsample.0" in key)


def full_resnet18_param_count() -> int:
    """Parameters of the whole torchvision ResNet-18 (all stages plus the 1000-way fc)."""
    trunk = ResNet18Trunk("l4", norm="batch")
    return sum(p.numel() for p in trunk.parameters()) + 512 * 1000 + 1000
