"""The policy: observation encoder + action head (diffusion or flow matching)."""

from __future__ import annotations

import contextlib
from typing import Any, Literal, Mapping

import torch
from torch import nn

from .config import PolicyConfig
from .encoder import Focus, ObservationEncoder
from .normalizer import Normalizer
from .samplers import DiffusionSampler, FlowMatchingSampler, Guide
from .unet import ConditionalUnet1D

PRIOR_EPS = 1e-8


class FocusPoolPolicy(nn.Module):
    """Observations are dicts: ``{"images": {cam: (B, To, 3, H, W) in [0, 1]},
    "state": (B, To, state_dim)}`` with raw (unnormalised) state; actions are raw
    absolute actions (B, horizon, action_dim). Normalisation happens inside, with the
    statistics set by :meth:`set_normalizer` and saved in the state dict."""

    def __init__(self, cfg: PolicyConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else PolicyConfig()
        self.state_normalizer = Normalizer(cfg.state_dim)
        self.action_normalizer = Normalizer(cfg.action_dim)
        self.encoder = ObservationEncoder(cfg.encoder, cfg.state_dim)
        h = cfg.head
        self.denoiser = ConditionalUnet1D(
            cfg.action_dim,
            cfg.n_obs_steps * self.encoder.feature_dim,
            h.down_dims,
            h.kernel_size,
            h.n_groups,
            h.step_embed_dim,
            h.cond_predict_scale,
        )
        if cfg.horizon % self.denoiser.downsample_factor:
            raise ValueError(f"horizon {cfg.horizon} must be divisible by {self.denoiser.downsample_factor}")
        self.sampler = (
            FlowMatchingSampler() if h.kind == "flow" else DiffusionSampler(h.num_train_timesteps, h.clip_sample)
        )
        #: set by the trainer for ``precision: bfloat16_encoder``: the training loss runs the
        #: vision encoder under autocast to this dtype and the head in float32. Inference
        #: (predict_action, the exported graphs) always runs in the weights' float32.
        self.encoder_autocast: torch.dtype | None = None

    def set_normalizer(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """``stats = {"state": {"min", "max", "identity"}, "action": {...}}``."""
        for key, norm in (("state", self.state_normalizer), ("action", self.action_normalizer)):
            s = stats[key]
            norm.fit(s["min"], s["max"], s.get("identity"))

    def use_sampler(self, sampler: str | None = None, steps: int | None = None,
                    ddim_start: int | None | Literal["keep"] = "keep") -> None:
        """Switch the inference sampler, its step count and/or DDIM's first timestep
        (``HeadConfig.ddim_start``: "keep" the head's, None for the leading spacing);
        the weights do not change (a diffusion head samples with DDPM or DDIM, a flow
        head only with flow)."""
        head = self.cfg.head
        sampler = sampler or head.sampler
        if (sampler == "flow") != (head.kind == "flow"):
            raise ValueError(f"sampler {sampler!r} does not fit a {head.kind} head")
        if ddim_start == "keep":
            ddim_start = head.ddim_start if sampler == "ddim" else None
        new_head = head.model_copy(update={"sampler": sampler, "inference_steps": steps or head.inference_steps,
                                           "ddim_start": ddim_start})
        self.cfg = PolicyConfig.model_validate({**self.cfg.model_dump(), "head": new_head.model_dump()})

    def global_condition(
        self, obs: Mapping[str, Any], focus: Focus | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor | None]:
        state = self.state_normalizer.normalize(obs["state"])
        enc = self.encoder.encode_sequence(obs["images"], state, focus)
        return enc.features.flatten(1), enc.attention, enc.aux_loss

    def condition_from_features(self, features: torch.Tensor) -> torch.Tensor:
        """(B, To, F) per-frame features -> the denoiser's global condition."""
        return features.flatten(1)

    def net_timesteps(self) -> list[float]:
        h = self.cfg.head
        if isinstance(self.sampler, FlowMatchingSampler):
            return self.sampler.net_timesteps(h.inference_steps)
        return self.sampler.net_timesteps(h.sampler, h.inference_steps, h.ddim_start)

    def step_terms(self) -> list[list[torch.Tensor]]:
        """The denoiser's FiLM terms of every inference timestep: they depend on the
        schedule only, so an exported sampler stores them as constants."""
        device = self.action_normalizer.scale.device
        return [self.denoiser.step_terms(torch.full((1,), t, device=device)) for t in self.net_timesteps()]

    def sample_normalized(
        self,
        cond: torch.Tensor,
        noise: torch.Tensor,
        step_noise: torch.Tensor | None = None,
        step_terms: list[list[torch.Tensor]] | None = None,
        guide: Guide | None = None,
        clip_last: bool = True,
    ) -> torch.Tensor:
        """Runs the inference sampler. The observation's FiLM terms are computed once per
        chunk and each timestep's once per schedule, not at every denoising step.
        ``guide`` (normalized target, weight): prefix-conditioned sampling
        (``model.samplers``); ``clip_last`` (DDIM): see ``DiffusionSampler.sample``."""
        glob = self.denoiser.global_terms(cond)
        terms = iter(step_terms if step_terms is not None else self.step_terms())

        def net(x: torch.Tensor, t: torch.Tensor, _cond: torch.Tensor) -> torch.Tensor:
            return self.denoiser.forward_terms(x, [g + s for g, s in zip(glob, next(terms))])

        h = self.cfg.head
        if isinstance(self.sampler, FlowMatchingSampler):
            return self.sampler.sample(net, cond, noise, h.inference_steps, guide=guide)
        return self.sampler.sample(net, cond, noise, h.sampler, h.inference_steps, step_noise, guide=guide,
                                   start=h.ddim_start, clip_last=clip_last)

    @property
    def prefix_kind(self) -> str | None:
        """How the inference sampler takes a prefix (the bundle manifest's
        ``sampler.prefix``); None for DDPM, which has no guided form here."""
        return {"ddim": "ddim_inpaint", "flow": "flow_guidance"}.get(self.cfg.head.sampler)

    def prefix_guide(self, prefix: torch.Tensor, weight: torch.Tensor) -> Guide:
        """Raw committed actions (B, horizon, A) placed at their chunk rows and their
        per-row weights (B, horizon) -> the sampler's guide, in its normalized space."""
        return self.action_normalizer.normalize(prefix), weight.unsqueeze(-1)

    def forward(self, batch: Mapping[str, Any], prior_weight: float = 0.0) -> dict[str, torch.Tensor]:
        """Same as :meth:`compute_loss`; DistributedDataParallel needs the loss behind forward."""
        return self.compute_loss(batch, prior_weight)

    def compute_loss(self, batch: Mapping[str, Any], prior_weight: float = 0.0) -> dict[str, torch.Tensor]:
        """Returns ``loss`` (what to minimise) and its parts. The attention prior needs
        ``batch["attn_target"]`` {cam: (B, To, h, w)} and ``batch["attn_valid"]``
        {cam: (B, To)}; it is computed whenever targets are present so it can be logged."""
        focus = ({cam: (batch["attn_point"][cam], batch["attn_valid"][cam]) for cam in batch["attn_point"]}
                 if "attn_point" in batch else None)
        with self._encoder_arithmetic():
            cond, attention, aux = self.global_condition(batch["obs"], focus)
        if self.encoder_autocast is not None:
            # the head, its loss and the auxiliary loss in float32: the trunk's convolutions
            # are where the time is, the denoiser's regression is where precision matters
            cond, aux = cond.float(), (None if aux is None else aux.float())
        action = self.action_normalizer.normalize(batch["action"])
        action_loss = self.sampler.training_loss(self.denoiser, action, cond)
        losses = {"action_loss": action_loss}
        loss = action_loss
        if "attn_target" in batch and attention:
            prior = self.prior_loss(attention, batch["attn_target"], batch["attn_valid"])
            losses["prior_loss"] = prior
            loss = loss + prior_weight * prior
        if aux is not None:
            losses["aux_loss"] = aux
            loss = loss + self.cfg.rcp_aux_weight * aux
        losses["loss"] = loss
        return losses

    def _encoder_arithmetic(self) -> contextlib.AbstractContextManager[Any]:
        if self.encoder_autocast is None:
            return contextlib.nullcontext()
        return torch.autocast(self.action_normalizer.scale.device.type, dtype=self.encoder_autocast)

    def prior_loss(
        self,
        attention: Mapping[str, torch.Tensor],
        target: Mapping[str, torch.Tensor],
        valid: Mapping[str, torch.Tensor],
    ) -> torch.Tensor:
        """Soft cross-entropy -sum G log(A + eps), averaged over valid (sample, step, view)
        entries; each sample's term is kept with probability ``prior_keep_prob``."""
        total, count = 0.0, 0.0
        for cam, attn in attention.items():
            # in float32 whatever the autocast: on the CPU, bfloat16 autocast would run the log
            # and the sums in bfloat16 (about 0.02 of resolution on a loss near 5)
            attn, tgt = attn.float(), target[cam].float()
            ce = -(tgt * torch.log(attn + PRIOR_EPS)).sum(dim=(-1, -2))  # (B, To)
            mask = valid[cam].to(ce.dtype)
            if self.training and self.cfg.prior_keep_prob < 1.0:
                keep = torch.rand(mask.shape[0], 1, device=mask.device) < self.cfg.prior_keep_prob
                mask = mask * keep.to(mask.dtype)
            total = total + (ce * mask).sum()
            count = count + mask.sum()
        if not isinstance(count, torch.Tensor):
            return torch.zeros(())
        return total / count.clamp_min(1.0)

    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Any], noise: torch.Tensor | None = None, step_noise: torch.Tensor | None = None,
        prefix: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Returns the raw action sequence (B, horizon, action_dim) and attention maps
        {cam: (B, To, h, w)}. The steps to execute are ``[To - 1, To - 1 + n_action_steps)``."""
        cond, attention, _ = self.global_condition(obs)
        if noise is None:
            shape = (cond.shape[0], self.cfg.horizon, self.cfg.action_dim)
            noise = torch.randn(shape, device=cond.device, dtype=cond.dtype)
        guide = None if prefix is None else self.prefix_guide(*prefix)
        action = self.action_normalizer.unnormalize(self.sample_normalized(cond, noise, step_noise, guide=guide))
        return action, attention
