"""Training objectives and samplers for the action head.

A denoiser is any callable ``net(x, t, cond) -> tensor shaped like x`` where ``t``
is a float tensor of shape (1,) or (B,). Sampling loops run a fixed number of
Python-level steps with the timestep passed as a tensor, so they unroll cleanly
into one exported graph.
"""

from __future__ import annotations

import math
from typing import Callable, Literal

import torch
from torch.nn import functional as F

Denoiser = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

#: prefix-conditioned sampling: (target (B, T, A) in the sampler's normalized space,
#: weight (B, T, 1) in [0, 1]); weight 0 leaves a row to the model, 1 imposes it
Guide = tuple[torch.Tensor, torch.Tensor]

#: RTC's cap on the flow guidance weight (Black et al. 2025 use beta = 5)
FLOW_GUIDANCE_MAX = 5.0


def squaredcos_cap_v2_betas(num_timesteps: int, max_beta: float = 0.999) -> torch.Tensor:
    """The cosine schedule: betas from alpha_bar(t) = cos^2(((t / T) + 0.008) / 1.008 * pi / 2)."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1 - alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps), max_beta)
        for i in range(num_timesteps)
    ]
    return torch.tensor(betas, dtype=torch.float64)


class DiffusionSampler:
    """DDPM training (epsilon prediction) with DDPM or deterministic DDIM sampling."""

    def __init__(self, num_train_timesteps: int = 100, clip_sample: bool = True) -> None:
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        betas = squaredcos_cap_v2_betas(num_train_timesteps)
        self.betas = betas
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        abar = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype).view(-1, *([1] * (x0.dim() - 1)))
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    def training_loss(self, net: Denoiser, x0: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        noise = torch.randn_like(x0)
        t = torch.randint(0, self.num_train_timesteps, (x0.shape[0],), device=x0.device)
        pred = net(self.add_noise(x0, noise, t), t.float(), cond)
        return F.mse_loss(pred, noise)

    def ddim_timesteps(self, steps: int, start: int | None = None) -> list[int]:
        """DDIM's timesteps, first to last. ``start`` None: the leading spacing of
        Diffusion Policy's scheduler, ``i * T // steps`` (5 of 100: 80 ... 0). Given, the
        steps are spaced evenly below it down to ``start / steps`` (2 from 80: 80, 40).

        Why a start: with 2 steps the leading spacing begins at t = 50, where the net
        expects an input that is still half signal, and gets pure noise; starting where
        the 5-step default starts keeps the first step's input as it was trained (Lin et
        al. 2024 make the same point for image models). The last training step is no
        start here: the cosine schedule's signal there is 5e-4 of the input, and an
        epsilon-predicting net's estimate of x0 is divided by it."""
        if not 1 <= steps <= self.num_train_timesteps:
            raise ValueError(f"DDIM steps must be in [1, {self.num_train_timesteps}], got {steps}")
        if start is None:
            ratio = self.num_train_timesteps // steps
            return [i * ratio for i in reversed(range(steps))]
        if not steps <= start < self.num_train_timesteps:
            raise ValueError(f"ddim_start must be in [{steps}, {self.num_train_timesteps - 1}] for {steps} steps, "
                             f"got {start}")
        return [round(start * (steps - i) / steps) for i in range(steps)]

    def net_timesteps(self, method: str, steps: int, start: int | None = None) -> list[float]:
        """The timestep values ``sample`` feeds the net, in call order."""
        if method == "ddim":
            return [float(t) for t in self.ddim_timesteps(steps, start)]
        return [float(t) for t in reversed(range(self.num_train_timesteps))]

    def _predict_x0(self, x: torch.Tensor, eps: torch.Tensor, abar: float, clip: bool = True) -> torch.Tensor:
        x0 = (x - math.sqrt(1 - abar) * eps) / math.sqrt(abar)
        return x0.clamp(-1, 1) if self.clip_sample and clip else x0

    def sample(
        self,
        net: Denoiser,
        cond: torch.Tensor,
        noise: torch.Tensor,
        method: Literal["ddim", "ddpm"] = "ddim",
        steps: int = 10,
        step_noise: torch.Tensor | None = None,
        guide: Guide | None = None,
        start: int | None = None,
        clip_last: bool = True,
    ) -> torch.Tensor:
        """Denoise ``noise`` (B, T, A) (``start``: DDIM's first timestep, ``ddim_timesteps``;
        ``clip_last`` False leaves DDIM's final clean estimate unclipped, the earlier ones
        clipped as always: distillation regresses on it, training.distill).
        DDPM always runs every training timestep and
        draws fresh noise per step unless ``step_noise`` (num_train_timesteps, B, T, A)
        is given; DDIM (eta = 0) is deterministic given ``noise``.

        ``guide`` (DDIM only) inpaints: at every step the clean estimate x0 is pulled
        towards the target by each row's weight, ``x0 + w (target - x0)``, before the
        step to the next noise level is taken from it, so the rows the model fills in
        are denoised knowing the imposed ones. Weight 1 is hard inpainting (the row
        comes out as the target), fractions are soft; weight 0 computes exactly the
        unguided step."""
        abars = self.alphas_cumprod.tolist()
        x = noise
        if method == "ddim":
            ts = self.ddim_timesteps(steps, start)
            for i, t in enumerate(ts):
                eps = net(x, torch.full((1,), float(t), device=x.device), cond)
                x0 = self._predict_x0(x, eps, abars[t], clip=clip_last or i + 1 < len(ts))
                if guide is not None:
                    x0 = x0 + guide[1] * (guide[0] - x0)
                if i + 1 == len(ts):
                    return x0
                abar_prev = abars[ts[i + 1]]
                # Re-derive epsilon from the (possibly clipped) x0 so the step stays on its trajectory.
                eps = (x - math.sqrt(abars[t]) * x0) / math.sqrt(1 - abars[t])
                x = math.sqrt(abar_prev) * x0 + math.sqrt(1 - abar_prev) * eps
            return x
        if method != "ddpm":
            raise ValueError(f"unknown diffusion sampler {method!r}")
        if guide is not None:
            raise ValueError("prefix guidance is implemented for DDIM, not DDPM")
        betas = self.betas.tolist()
        for t in reversed(range(self.num_train_timesteps)):
            eps = net(x, torch.full((1,), float(t), device=x.device), cond)
            x0 = self._predict_x0(x, eps, abars[t])
            abar_prev = abars[t - 1] if t > 0 else 1.0
            coef_x0 = math.sqrt(abar_prev) * betas[t] / (1 - abars[t])
            coef_xt = math.sqrt(1 - betas[t]) * (1 - abar_prev) / (1 - abars[t])
            x = coef_x0 * x0 + coef_xt * x
            if t > 0:
                variance = (1 - abar_prev) / (1 - abars[t]) * betas[t]
                z = torch.randn_like(x) if step_noise is None else step_noise[t]
                x = x + math.sqrt(variance) * z
        return x


class FlowMatchingSampler:
    """Rectified flow: x_s = (1 - s) * noise + s * data, the net predicts data - noise.
    Time s in [0, 1] is fed to the net scaled by ``time_scale`` (the UNet's step embedding
    was built for integer diffusion steps)."""

    def __init__(self, time_scale: float = 100.0) -> None:
        self.time_scale = time_scale

    def training_loss(self, net: Denoiser, x0: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        noise = torch.randn_like(x0)
        s = torch.rand(x0.shape[0], device=x0.device)
        sv = s.view(-1, *([1] * (x0.dim() - 1)))
        xs = (1 - sv) * noise + sv * x0
        return F.mse_loss(net(xs, s * self.time_scale, cond), x0 - noise)

    def net_timesteps(self, steps: int) -> list[float]:
        return [i / steps * self.time_scale for i in range(steps)]

    def sample(self, net: Denoiser, cond: torch.Tensor, noise: torch.Tensor, steps: int = 10,
               guide: Guide | None = None) -> torch.Tensor:
        """Euler integration from noise (s = 0) to data (s = 1).

        ``guide`` is Real-Time Chunking's soft-masked guidance (Black et al. 2025, eq.
        2-4) with one difference: RTC multiplies the error ``target - x1_hat`` by the
        Jacobian of the data estimate ``x1_hat = x + (1 - s) v`` with respect to x,
        which needs autograd; the exported graph has none, so the Jacobian is taken
        as the identity (the velocity's own dependence on x is dropped). The velocity
        becomes ``v + min(beta, (1 - s) / (s r^2)) w (target - x1_hat)`` with
        ``r^2 = (1 - s)^2 / (s^2 + (1 - s)^2)`` and beta = ``FLOW_GUIDANCE_MAX``;
        weight 0 computes exactly the unguided step."""
        x = noise
        dt = 1.0 / steps
        for i in range(steps):
            tau = i / steps
            s = torch.full((1,), tau * self.time_scale, device=x.device)
            v = net(x, s, cond)
            if guide is not None:
                r2 = (1 - tau) ** 2 / (tau ** 2 + (1 - tau) ** 2)
                k = FLOW_GUIDANCE_MAX if tau == 0 else min(FLOW_GUIDANCE_MAX, (1 - tau) / (tau * r2))
                v = v + k * guide[1] * (guide[0] - (x + (1 - tau) * v))
            x = x + dt * v
        return x
