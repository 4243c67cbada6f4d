"""Reference implementations, kept as the oracle for the optimised ones.

``focuspool_forward`` is FocusPool's forward as the method describes it: every token
gets a key and a value, and each refinement step attends over them. ``FocusPool.forward``
computes the same sums in another order (tests/test_model_reference.py checks outputs and
gradients equal to float tolerance); ``benchmarks/train_throughput.py`` times the two
in one run through :func:`reference_pooling`.
"""

from __future__ import annotations

import contextlib
import math
import types
from collections.abc import Iterator

import torch
from torch import nn

from .pooling import FocusPool, PoolOutput, _tokens


def focuspool_forward(pool: FocusPool, features: torch.Tensor, cond: torch.Tensor) -> PoolOutput:
    """FocusPool on (B, C, H, W) features, computed token by token."""
    b, _, h, w = features.shape
    tokens = _tokens(features, pool.fourier)
    keys = pool.key(tokens).view(b, h * w, pool.heads, pool.head_dim).transpose(1, 2)
    values = pool.value(tokens).view(b, h * w, pool.heads, pool.head_dim).transpose(1, 2)

    query = pool.query_tokens.expand(b, -1, -1)  # (B, heads, head_dim)
    if pool.state_film is not None:
        if pool.training and pool.cond_noise_std > 0:
            cond = cond + torch.randn_like(cond) * pool.cond_noise_std
        gamma, beta = pool.state_film(cond).chunk(2, dim=-1)
        query = (1 + gamma[:, None]) * query + beta[:, None]
    query = query.reshape(b, -1)

    scale = 1.0 / math.sqrt(pool.head_dim)
    for step in range(pool.refine_steps):
        q = pool.query_proj(pool.query_norm(query)).view(b, pool.heads, 1, pool.head_dim)
        attn = torch.softmax((q @ keys.transpose(-1, -2)) * scale, dim=-1)  # (B, heads, 1, N)
        context = (attn @ values).mean(dim=(1, 2))  # (B, head_dim)
        if step + 1 < pool.refine_steps:
            gamma, beta = pool.refine_film(pool.refine_norm(context)).chunk(2, dim=-1)
            query = (1 + gamma) * query + beta
    attention = attn.mean(dim=(1, 2)).view(b, h, w)
    return PoolOutput(pool.out(context), attention, None)


@contextlib.contextmanager
def reference_pooling(model: nn.Module) -> Iterator[int]:
    """Run every FocusPool inside ``model`` on the reference forward until the block
    ends; yields how many were switched."""
    pools = [m for m in model.modules() if isinstance(m, FocusPool)]
    for pool in pools:
        pool.forward = types.MethodType(focuspool_forward, pool)
    try:
        yield len(pools)
    finally:
        for pool in pools:
            del pool.forward
