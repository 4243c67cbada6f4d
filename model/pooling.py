"""Pooling methods that turn a (B, C, H, W) feature map into one feature vector.

Every method has the same call: ``pool(features, cond) -> PoolOutput`` where
``cond`` is the normalised conditioning state (eef position and gripper opening).
Methods without a spatial attention return ``attention=None``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

from .resnet import ResNet18Trunk


class PoolOutput(NamedTuple):
    feature: torch.Tensor  # (B, out_dim)
    attention: torch.Tensor | None  # (B, H, W), non-negative, sums to 1 over space
    aux_loss: torch.Tensor | None  # scalar, a method's own auxiliary objective


def grid_coordinates(h: int, w: int, device: torch.device | None = None) -> torch.Tensor:
    """(H*W, 2) coordinates (x, y) of cell centres, normalised to [-1, 1]."""
    ys = torch.linspace(-1.0, 1.0, h, device=device) if h > 1 else torch.zeros(1, device=device)
    xs = torch.linspace(-1.0, 1.0, w, device=device) if w > 1 else torch.zeros(1, device=device)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack((xx.reshape(-1), yy.reshape(-1)), dim=-1)


class FourierFeatures(nn.Module):
    """[sin x, sin y, cos x, cos y] at log-spaced frequencies (no pi factor)."""

    def __init__(self, bands: int = 32, min_freq: float = 1.0, max_freq: float = 16.0) -> None:
        super().__init__()
        freqs = torch.logspace(math.log10(min_freq), math.log10(max_freq), bands)
        self.register_buffer("freqs", freqs, persistent=False)
        self.out_dim = 4 * bands

    def forward(self, coords: torch.Tensor) -> torch.Tensor:
        scaled = coords[..., None] * self.freqs  # (N, 2, bands)
        x, y = scaled[..., 0, :], scaled[..., 1, :]
        per_band = torch.stack((x.sin(), y.sin(), x.cos(), y.cos()), dim=-1)  # (N, bands, 4)
        return per_band.reshape(coords.shape[0], self.out_dim)


def _tokens(features: torch.Tensor, fourier: FourierFeatures) -> torch.Tensor:
    """Flatten to (B, N, C + fourier) tokens with position features concatenated."""
    b, c, h, w = features.shape
    flat = features.flatten(2).transpose(1, 2)
    pos = fourier(grid_coordinates(h, w, features.device)).to(features.dtype)
    return torch.cat((flat, pos.expand(b, -1, -1)), dim=-1)


def _film_mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim), nn.Tanh())


def init_weights(module: nn.Module) -> None:
    """Linear N(0, 0.02) with zero bias; LayerNorm weight 1 and bias 0."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class FocusPool(nn.Module):
    """State-conditioned, iteratively refined cross-attention pooling.

    With ``state_conditioning=False`` and ``refine_steps=1`` it is AFA: learned
    query tokens attending once to the feature map.
    """

    def __init__(
        self,
        in_channels: int,
        heads: int = 4,
        head_dim: int = 128,
        fourier_bands: int = 32,
        fourier_max_freq: float = 16.0,
        cond_dim: int = 4,
        state_hidden: int = 256,
        refine_steps: int = 3,
        refine_hidden: int = 1024,
        state_conditioning: bool = True,
        out_dim: int = 128,
        cond_noise_std: float = 0.01,
    ) -> None:
        super().__init__()
        if refine_steps < 1:
            raise ValueError("refine_steps must be at least 1")
        self.heads, self.head_dim = heads, head_dim
        self.refine_steps = refine_steps
        self.state_conditioning = state_conditioning
        self.cond_noise_std = cond_noise_std
        model_dim = heads * head_dim
        self.fourier = FourierFeatures(fourier_bands, 1.0, fourier_max_freq)
        token_dim = in_channels + self.fourier.out_dim
        self.key = nn.Sequential(nn.Linear(token_dim, model_dim), nn.LayerNorm(model_dim))
        self.value = nn.Linear(token_dim, model_dim)
        self.query_tokens = nn.Parameter(torch.empty(heads, head_dim))
        self.state_film = _film_mlp(cond_dim, state_hidden, 2 * head_dim) if state_conditioning else None
        self.query_norm = nn.LayerNorm(model_dim)
        self.query_proj = nn.Linear(model_dim, model_dim)
        self.refine_norm = nn.LayerNorm(head_dim) if refine_steps > 1 else None
        self.refine_film = _film_mlp(head_dim, refine_hidden, 2 * model_dim) if refine_steps > 1 else None
        self.out = nn.Linear(head_dim, out_dim)
        init_weights(self)
        nn.init.normal_(self.query_tokens, std=0.02)

    def forward(self, features: torch.Tensor, cond: torch.Tensor) -> PoolOutput:
        """The same sums as ``model.reference.focuspool_forward`` (the test oracle),
        ordered for speed: see the comments."""
        b, c, h, w = features.shape
        flat = features.flatten(2).transpose(1, 2)  # (B, N, C), a view
        pos = self.fourier(grid_coordinates(h, w, features.device)).to(features.dtype)  # (N, P)
        # Keys are never materialised. A token's key is LayerNorm(W [f, p] + b), and a
        # head's logit is that key dotted with the head's query. Written out, the logit is
        # rstd * (f . U_h + r . (g q)_h) + beta_h . q_h, where r = W_p p + b centred (the same
        # for every image), U_h projects the head's query back to feature space, and rstd
        # is the token's inverse LayerNorm deviation, a quadratic form in f. Every
        # refinement step then reads the (B, N, C) features instead of (B, N, heads *
        # head_dim) keys, 8x less memory at L1, which is what the logits' matmuls wait on.
        key_linear, key_norm = self.key[0], self.key[1]
        model_dim = self.heads * self.head_dim
        centred = key_linear.weight - key_linear.weight.mean(dim=0)  # (D, C+P): LayerNorm's centring
        w_feat = centred[:, :c]  # (D, C)
        r = F.linear(pos, centred[:, c:], key_linear.bias - key_linear.bias.mean())  # (N, D)
        gram = w_feat.T @ w_feat / model_dim  # (C, C)
        cross = 2.0 * (r @ w_feat) / model_dim  # (N, C)
        variance = (((flat @ gram) + cross) * flat).sum(-1) + r.square().mean(-1)  # (B, N), biased
        rstd = torch.rsqrt(variance + key_norm.eps)[..., None]  # (B, N, 1)
        w_heads = w_feat.view(self.heads, self.head_dim, c)
        r_heads = r.view(-1, self.heads, self.head_dim).permute(1, 2, 0)  # (heads, head_dim, N)
        gain = key_norm.weight.view(self.heads, self.head_dim)
        shift = key_norm.bias.view(self.heads, self.head_dim)
        # Values are never computed per token: they are linear in the token and each
        # head's attention sums to one, so projecting the attention-weighted token gives
        # the same context for a fraction of the work.
        value_weight = self.value.weight.view(self.heads, self.head_dim, -1).transpose(1, 2)  # (heads, C+P, hd)
        value_bias = self.value.bias.view(self.heads, self.head_dim).mean(dim=0)

        query = self.query_tokens.expand(b, -1, -1)  # (B, heads, head_dim)
        if self.state_film is not None:
            if self.training and self.cond_noise_std > 0:
                cond = cond + torch.randn_like(cond) * self.cond_noise_std
            gamma, beta = self.state_film(cond).chunk(2, dim=-1)
            query = (1 + gamma[:, None]) * query + beta[:, None]
        query = query.reshape(b, -1)

        scale = 1.0 / math.sqrt(self.head_dim)
        for step in range(self.refine_steps):
            q = self.query_proj(self.query_norm(query)).view(b, self.heads, self.head_dim)
            gq = (gain * q).transpose(0, 1)  # (heads, B, head_dim), the LayerNorm gain folded in
            # per head, the batch as the rows (a broadcast matmul would copy the weights per image)
            feat_query = torch.bmm(gq, w_heads).permute(1, 2, 0)  # (B, C, heads)
            pos_logits = torch.bmm(gq, r_heads).permute(1, 2, 0)  # (B, N, heads)
            shift_logits = (shift * q).sum(-1)[:, None, :]  # (B, 1, heads)
            logits = rstd * (torch.bmm(flat, feat_query) + pos_logits) + shift_logits
            weights = torch.softmax(logits * scale, dim=1)  # (B, N, heads)
            weights = weights.transpose(1, 2)  # (B, heads, N)
            pooled = torch.cat((weights @ flat, weights @ pos), dim=-1)  # (B, heads, C+P)
            # one matrix per head, the batch as its rows (a broadcast matmul would copy the
            # weights once per image)
            context = torch.bmm(pooled.transpose(0, 1), value_weight).mean(dim=0) + value_bias  # (B, head_dim)
            if step + 1 < self.refine_steps:
                gamma, beta = self.refine_film(self.refine_norm(context)).chunk(2, dim=-1)
                query = (1 + gamma) * query + beta
        attention = weights.mean(dim=1).view(b, h, w)
        return PoolOutput(self.out(context), attention, None)


class AvgPool(nn.Module):
    def __init__(self, in_channels: int, out_dim: int = 128) -> None:
        super().__init__()
        self.out = nn.Linear(in_channels, out_dim)

    def forward(self, features: torch.Tensor, cond: torch.Tensor) -> PoolOutput:
        return PoolOutput(self.out(features.mean(dim=(2, 3))), None, None)


class SpatialSoftmax(nn.Module):
    """robomimic-style keypoints: 1x1 conv to K maps, softmax over space, expected (x, y)."""

    def __init__(self, in_channels: int, keypoints: int = 32, out_dim: int = 128) -> None:
        super().__init__()
        self.keypoint_conv = nn.Conv2d(in_channels, keypoints, 1)
        self.out = nn.Linear(2 * keypoints, out_dim)

    def forward(self, features: torch.Tensor, cond: torch.Tensor) -> PoolOutput:
        b, _, h, w = features.shape
        # the softmax in float32 (CPU bfloat16 autocast would run it in bfloat16; the matmul
        # below is autocast's either way); a no-op in float32
        maps = torch.softmax(self.keypoint_conv(features).float().flatten(2), dim=-1)  # (B, K, N)
        expected = maps @ grid_coordinates(h, w, features.device).to(maps.dtype)  # (B, K, 2)
        return PoolOutput(self.out(expected.flatten(1)), maps.mean(1).view(b, h, w), None)


class RobotCentricPool(nn.Module):
    """RcP: a state-derived query picks one location (one-hot readout).

    The forward pass reads the single best token; gradients flow through the soft
    attention (straight-through). The query is aligned with the location it picked,
    MoCo style: the positive is that location's key from a momentum copy of the key
    encoder, the negatives are a queue of earlier batches' positives (``queue_size``),
    and the loss is InfoNCE at ``temperature``. The momentum encoder and the queue are
    buffers of training only; inference reads the online keys.
    """

    def __init__(
        self,
        in_channels: int,
        embed_dim: int = 128,
        fourier_bands: int = 32,
        cond_dim: int = 4,
        out_dim: int = 128,
        temperature: float = 0.1,
        queue_size: int = 1024,
        momentum: float = 0.99,
    ) -> None:
        super().__init__()
        self.fourier = FourierFeatures(fourier_bands)
        token_dim = in_channels + self.fourier.out_dim
        self.key = nn.Linear(token_dim, embed_dim)
        self.query = nn.Sequential(nn.Linear(cond_dim, 256), nn.GELU(), nn.Linear(256, embed_dim))
        self.out = nn.Linear(token_dim, out_dim)
        self.temperature = temperature
        self.momentum = momentum
        init_weights(self)
        # the momentum key encoder starts as a copy of the online one and only follows it
        self.key_momentum = nn.Linear(token_dim, embed_dim)
        self.key_momentum.load_state_dict(self.key.state_dict())
        self.key_momentum.requires_grad_(False)
        self.register_buffer("queue", F.normalize(torch.randn(queue_size, embed_dim), dim=-1))
        self.register_buffer("queue_ptr", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def _momentum_update(self) -> None:
        for online, slow in zip(self.key.parameters(), self.key_momentum.parameters()):
            slow.mul_(self.momentum).add_(online.detach(), alpha=1.0 - self.momentum)

    @torch.no_grad()
    def _enqueue(self, keys: torch.Tensor) -> None:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # Every rank enqueues every rank's positives (MoCo gathers its keys alike): the
            # queues stay equal, so DDP's broadcast of rank 0's buffers before each forward
            # loses no rank's keys.
            gathered = [torch.empty_like(keys) for _ in range(torch.distributed.get_world_size())]
            torch.distributed.all_gather(gathered, keys.contiguous())
            keys = torch.cat(gathered)
        n, size = keys.shape[0], self.queue.shape[0]
        idx = (self.queue_ptr + torch.arange(n, device=keys.device)) % size
        self.queue[idx] = keys.to(self.queue.dtype)
        self.queue_ptr.copy_((self.queue_ptr + n) % size)

    def forward(self, features: torch.Tensor, cond: torch.Tensor) -> PoolOutput:
        b, _, h, w = features.shape
        tokens = _tokens(features, self.fourier)
        keys = F.normalize(self.key(tokens), dim=-1)  # (B, N, E)
        query = F.normalize(self.query(cond), dim=-1)  # (B, E)
        logits = (keys @ query[:, :, None]).squeeze(-1) / self.temperature  # (B, N)
        # the softmax in float32 under CPU bfloat16 autocast too (a no-op in float32)
        soft = torch.softmax(logits.float(), dim=-1)
        hard = F.one_hot(soft.argmax(-1), h * w).to(soft.dtype)
        select = hard - soft.detach() + soft
        picked = (select[:, None] @ tokens).squeeze(1)
        aux = None
        if self.training:
            with torch.no_grad():
                self._momentum_update()
                slow_keys = F.normalize(self.key_momentum(tokens.detach()), dim=-1)
                positive = (hard[:, None] @ slow_keys).squeeze(1)  # (B, E): the picked location, slow encoder
            pos = (query * positive).sum(-1, keepdim=True)
            neg = query @ self.queue.detach().clone().to(query.dtype).t()
            sim = torch.cat([pos, neg], dim=1) / self.temperature
            aux = F.cross_entropy(sim, torch.zeros(b, dtype=torch.long, device=sim.device))
            self._enqueue(positive)
        return PoolOutput(self.out(picked), soft.view(b, h, w), aux)


def zoom_crop(image: torch.Tensor, centre: torch.Tensor, zoom: float) -> torch.Tensor:
    """A ``zoom`` x crop of ``image`` (B, C, H, W) around ``centre`` (B, 2: x, y in the [-1, 1]
    coordinates of ``grid_sample(align_corners=False)``), resampled bilinearly to (H, W);
    outside the image reads zeros."""
    b = image.shape[0]
    scale = torch.full((b,), 1.0 / zoom, device=image.device, dtype=image.dtype)
    zero = torch.zeros_like(scale)
    centre = centre.to(image.dtype)
    theta = torch.stack((torch.stack((scale, zero, centre[:, 0]), -1),
                         torch.stack((zero, scale, centre[:, 1]), -1)), 1)  # (B, 2, 3)
    grid = F.affine_grid(theta, list(image.shape), align_corners=False)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class CropPool(nn.Module):
    """The RVT-2-style crop baseline: look where a heatmap says, closer.

    A heatmap over the stage's grid (a 1x1 convolution of the trunk's features, trained
    towards the next keyframe's pixel by the attention-prior targets at a constant weight)
    picks a location: its expected cell centre. A ``zoom`` x crop of the input image around
    it, resampled to the input's size, goes through a second, full ResNet-18 (to layer4),
    average-pooled, then Linear -> ``out_dim``. The pick is detached: the heatmap is
    trained by its own target only, as RVT-2 trains its first stage, and the crop branch by
    the policy's loss; in training (``target_jitter`` set) the crop is cut at the target
    itself, moved by noise, as RVT-2 trains its second stage (see :meth:`forward`). The
    heatmap is returned as the attention map.
    """

    def __init__(self, in_channels: int, out_dim: int = 128, zoom: float = 4.0, norm: str = "group",
                 target_jitter: float | None = None) -> None:
        super().__init__()
        self.target_jitter = target_jitter
        self.heat = nn.Conv2d(in_channels, 1, 1)
        self.trunk = ResNet18Trunk("l4", norm)
        self.out = nn.Linear(self.trunk.out_channels, out_dim)
        self.zoom = float(zoom)
        init_weights(self)

    def forward(self, features: torch.Tensor, cond: torch.Tensor, image: torch.Tensor,
                focus: tuple[torch.Tensor, torch.Tensor] | None = None) -> PoolOutput:
        """``focus`` (point (B, 2) in the image's [-1, 1] coordinates, valid (B,)): where the
        attention target lies; in training, with ``target_jitter`` set, the crop is taken
        there, moved by uniform noise, wherever it is valid (RVT-2 trains its second stage on
        the ground-truth location, so that stage learns from well-placed crops while the
        heatmap is still untrained). At inference the crop is always the heatmap's."""
        b, _, h, w = features.shape
        heat = torch.softmax(self.heat(features).float().flatten(1), dim=-1)  # (B, h*w), softmax in float32
        # cell centres in the [-1, 1] coordinates of grid_sample(align_corners=False), where
        # -1 and 1 are the image's outer edges: cell i of n is centred at (2i + 1) / n - 1
        ys = (2 * torch.arange(h, device=heat.device, dtype=heat.dtype) + 1) / h - 1
        xs = (2 * torch.arange(w, device=heat.device, dtype=heat.dtype) + 1) / w - 1
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        centre = (heat @ torch.stack((xx.reshape(-1), yy.reshape(-1)), dim=-1)).detach()  # (B, 2): x, y
        if self.training and focus is not None and self.target_jitter is not None:
            point, valid = focus
            noisy = point.to(centre.dtype) + (2 * torch.rand_like(centre) - 1) * self.target_jitter
            centre = torch.where(valid[:, None] > 0, noisy, centre)
        feat = self.trunk(zoom_crop(image, centre, self.zoom)).mean(dim=(2, 3))
        return PoolOutput(self.out(feat), heat.view(b, h, w), None)
