"""Exponential moving average of weights, with Diffusion Policy's warm-up schedule."""

from __future__ import annotations

import torch
from torch import nn


class EMA:
    """decay(step) = 1 - (1 + step) ** -power, capped at ``max_decay``: early steps follow
    the raw weights closely, later ones average over ever longer windows."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.model = model
        self.power = power
        self.max_decay = max_decay
        self.model.requires_grad_(False)

    def decay(self, step: int) -> float:
        return 0.0 if step <= 0 else min(self.max_decay, 1.0 - (1.0 + step) ** -self.power)

    @torch.no_grad()
    def update(self, source: nn.Module, step: int) -> None:
        d = self.decay(step)
        for ema_p, p in zip(self.model.parameters(), source.parameters()):
            ema_p.mul_(d).add_(p.detach(), alpha=1 - d)
        for ema_b, b in zip(self.model.buffers(), source.buffers()):
            ema_b.copy_(b)
