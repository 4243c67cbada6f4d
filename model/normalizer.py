"""Per-dimension affine normalisation, stored as buffers so checkpoints carry it."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


class Normalizer(nn.Module):
    """Min-max to [-1, 1] per dimension; identity where ``identity`` is set."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))

    @torch.no_grad()
    def fit(self, low: Sequence[float], high: Sequence[float], identity: Sequence[bool] | None = None) -> None:
        low_t = torch.as_tensor(low, dtype=torch.float32)
        high_t = torch.as_tensor(high, dtype=torch.float32)
        if low_t.shape != self.scale.shape or high_t.shape != self.scale.shape:
            raise ValueError(f"normaliser statistics must have {self.scale.numel()} entries")
        span = high_t - low_t
        # A constant dimension maps to 0 instead of dividing by zero.
        scale = torch.where(span > 1e-6, 2.0 / span.clamp_min(1e-6), torch.ones_like(span))
        offset = torch.where(span > 1e-6, -1.0 - low_t * scale, -low_t)
        if identity is not None:
            ident = torch.as_tensor(identity, dtype=torch.bool)
            scale = torch.where(ident, torch.ones_like(scale), scale)
            offset = torch.where(ident, torch.zeros_like(offset), offset)
        self.scale.copy_(scale)
        self.offset.copy_(offset)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.offset) / self.scale
