"""Diffusion Policy's 1D temporal UNet with FiLM conditioning (CNN variant)."""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        args = t.float()[:, None] * self.freqs[None]
        return torch.cat((args.sin(), args.cos()), dim=-1)


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_ch: int, out_ch: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(in_ch, out_ch, kernel, padding=kernel // 2), nn.GroupNorm(groups, out_ch), nn.Mish()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class ConditionalResBlock(nn.Module):
    """Two conv blocks; the condition scales and shifts the first block's output.

    The condition is ``[step embedding | global observation feature]`` through Mish and
    one Linear. Mish is elementwise, so that Linear splits exactly into a step part and
    a global part: samplers compute the global part once per chunk and the step part
    once per timestep, instead of both at every denoising step (see ``film_terms``)."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel: int, groups: int, predict_scale: bool) -> None:
        super().__init__()
        self.block1 = ConvBlock(in_ch, out_ch, kernel, groups)
        self.block2 = ConvBlock(out_ch, out_ch, kernel, groups)
        self.predict_scale = predict_scale
        self.cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_ch * (2 if predict_scale else 1)))
        self.residual = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def film_terms(self, cond_part: torch.Tensor, start: int, with_bias: bool) -> torch.Tensor:
        """The Linear applied to the condition entries ``[start, start + width)`` only."""
        linear: nn.Linear = self.cond[1]
        weight = linear.weight[:, start : start + cond_part.shape[-1]]
        out = nn.functional.mish(cond_part) @ weight.t()
        return out + linear.bias if with_bias else out

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        film = film[:, :, None]
        if self.predict_scale:
            scale, bias = film.chunk(2, dim=1)
            h = scale * h + bias
        else:
            h = h + film
        return self.block2(h) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Denoiser over an action sequence (B, T, A), conditioned on the diffusion step and
    a global observation feature. ``T`` must be divisible by 2 ** (len(down_dims) - 1)."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...] = (512, 1024, 2048),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 128,
        cond_predict_scale: bool = True,
    ) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, step_embed_dim * 4),
            nn.Mish(),
            nn.Linear(step_embed_dim * 4, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim

        def res(i: int, o: int) -> ConditionalResBlock:
            return ConditionalResBlock(i, o, cond_dim, kernel_size, n_groups, cond_predict_scale)

        dims = (input_dim, *down_dims)
        levels = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(levels):
            last = i == len(levels) - 1
            down = nn.Conv1d(d_out, d_out, 3, 2, 1) if not last else nn.Identity()
            self.down.append(nn.ModuleList([res(d_in, d_out), res(d_out, d_out), down]))
        self.mid = nn.ModuleList([res(down_dims[-1], down_dims[-1]), res(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        # Every level but the deepest was downsampled once, so each way up upsamples.
        for d_in, d_out in reversed(levels[1:]):
            up = nn.ConvTranspose1d(d_in, d_in, 4, 2, 1)
            self.up.append(nn.ModuleList([res(d_out * 2, d_in), res(d_in, d_in), up]))
        self.final = nn.Sequential(
            ConvBlock(down_dims[0], down_dims[0], kernel_size, n_groups), nn.Conv1d(down_dims[0], input_dim, 1)
        )
        self.downsample_factor = 2 ** (len(down_dims) - 1)

    def res_blocks(self) -> list[ConditionalResBlock]:
        """Every conditioned block, in the order ``forward_terms`` consumes FiLM terms."""
        blocks = [b for res1, res2, _ in self.down for b in (res1, res2)]
        blocks += list(self.mid)
        return blocks + [b for res1, res2, _ in self.up for b in (res1, res2)]

    def step_terms(self, timestep: torch.Tensor) -> list[torch.Tensor]:
        """Per-block FiLM contribution of the diffusion step, shape (1 or B, film_dim)."""
        emb = self.step_encoder(timestep.reshape(-1))
        return [b.film_terms(emb, 0, with_bias=False) for b in self.res_blocks()]

    def global_terms(self, global_cond: torch.Tensor) -> list[torch.Tensor]:
        """Per-block FiLM contribution of the observation feature (bias included)."""
        start = self.step_encoder[-1].out_features
        return [b.film_terms(global_cond, start, with_bias=True) for b in self.res_blocks()]

    def forward_terms(self, sample: torch.Tensor, films: list[torch.Tensor]) -> torch.Tensor:
        x = sample.transpose(1, 2)
        film = iter(films)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, next(film)), next(film))
            skips.append(x)
            x = down(x)
        for block in self.mid:
            x = block(x, next(film))
        for res1, res2, up in self.up:
            x = torch.cat((x, skips.pop()), dim=1)
            x = up(res2(res1(x, next(film)), next(film)))
        return self.final(x).transpose(1, 2)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        steps, glob = self.step_terms(timestep), self.global_terms(global_cond)
        return self.forward_terms(sample, [g + s for g, s in zip(glob, steps)])
