"""Network building blocks shared by the toy denoiser and the policies.

So far: the sinusoidal embedding of a scalar noise level (Vaswani et al. 2017 /
Ho et al. 2020), used for the consistency noise input 250 ln(sigma) and the DDPM
timestep alike.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalEmbedding(nn.Module):
    """Embed a ``(B,)`` scalar into ``(B, dim)``: [sin(s w_i), cos(s w_i)], w_i = 10000^(-i/(dim/2)).

    The frequencies span 1 .. 1e-4, so inputs of order 1..1e3 (a DDPM timestep in
    0..99, or 250 ln sigma in about -1550..1100) move every channel.
    """

    def __init__(self, dim: int, max_period: float = 10000.0):
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"embedding dim must be an even number >= 2, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        arg = s.float().reshape(-1, 1) * self.freqs.reshape(1, -1)
        return torch.cat([torch.sin(arg), torch.cos(arg)], dim=1)


# --------------------------------------------------------------------------- 1-D temporal UNet with FiLM

def _groups(channels: int, n_groups: int) -> int:
    """The largest divisor of ``channels`` that is <= n_groups (GroupNorm needs one)."""
    g = min(n_groups, channels)
    while channels % g:
        g -= 1
    return g


class Conv1dBlock(nn.Sequential):
    """Conv1d(k) -> GroupNorm -> Mish, length preserved: ``(B, C_in, H) -> (B, C_out, H)``."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 5, n_groups: int = 8):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                         nn.GroupNorm(_groups(c_out, n_groups), c_out), nn.Mish())


class FiLM(nn.Module):
    """Feature-wise linear modulation: y = scale(c) * x + bias(c) (Perez et al. 2018).

    x: ``(B, C, H)``; c: ``(B, cond_dim)``; scale and bias come from Mish -> Linear(cond_dim, 2C).
    """

    def __init__(self, cond_dim: int, channels: int):
        super().__init__()
        self.channels = channels
        self.proj = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * channels))

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.proj(cond).unsqueeze(-1).chunk(2, dim=1)
        return scale * x + bias


class ConditionalResidualBlock1D(nn.Module):
    """Conv block -> FiLM(cond) -> conv block, plus a (1x1 conv) residual path (Diffusion Policy)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int = 5, n_groups: int = 8):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, n_groups)
        self.film = FiLM(cond_dim, c_out)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, n_groups)
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block2(self.film(self.block1(x), cond))
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Diffusion Policy's 1-D temporal UNet, FiLM-conditioned in every residual block.

    ``F(x, noise, cond)``: x ``(B, H, A)`` action chunk (H divisible by 2^(levels-1)),
    noise ``(B,)`` noise-level input (250 ln sigma for CT, the timestep for DDPM), cond
    ``(B, cond_dim)`` global condition (observation features, and for BiKC the target
    keypose embedding). The condition of every block is [noise embedding, cond].
    Returns ``(B, H, A)``.
    """

    def __init__(self, action_dim: int, cond_dim: int, down_dims=(256, 512, 1024),
                 noise_emb_dim: int = 128, kernel: int = 5, n_groups: int = 8):
        super().__init__()
        self.noise_emb = nn.Sequential(SinusoidalEmbedding(noise_emb_dim),
                                       nn.Linear(noise_emb_dim, 4 * noise_emb_dim), nn.Mish(),
                                       nn.Linear(4 * noise_emb_dim, noise_emb_dim))
        cdim = noise_emb_dim + cond_dim
        dims = [action_dim, *down_dims]
        self.levels = len(down_dims)
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(down_dims) - 1
            self.down.append(nn.ModuleList([
                ConditionalResidualBlock1D(a, b, cdim, kernel, n_groups),
                ConditionalResidualBlock1D(b, b, cdim, kernel, n_groups),
                nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity()]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, cdim, kernel, n_groups),
                                  ConditionalResidualBlock1D(mid, mid, cdim, kernel, n_groups)])
        self.up = nn.ModuleList()
        rev = list(down_dims[::-1])
        for i, (a, b) in enumerate(zip(rev[:-1], rev[1:])):
            self.up.append(nn.ModuleList([
                ConditionalResidualBlock1D(2 * a, b, cdim, kernel, n_groups),
                ConditionalResidualBlock1D(b, b, cdim, kernel, n_groups),
                nn.ConvTranspose1d(b, b, 4, stride=2, padding=1)]))
        # NOTE(bikc): DP's UNet leaves its full-resolution skip unused; here the final block sees it (narrow UNets need it).
        self.final = nn.Sequential(Conv1dBlock(2 * down_dims[0], down_dims[0], kernel, n_groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))

    def forward(self, x: torch.Tensor, noise: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        if x.dim() != 3:
            raise ValueError(f"expected an action chunk (B, H, A), got shape {tuple(x.shape)}")
        if x.shape[1] % (2 ** (self.levels - 1)):
            raise ValueError(f"horizon {x.shape[1]} must be divisible by 2^(levels-1) = {2 ** (self.levels - 1)}")
        c = self.noise_emb(noise.expand(x.shape[0]) if noise.dim() == 0 else noise)
        if cond is not None:
            c = torch.cat([c, cond], dim=1)
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = down(h)
        for res in self.mid:
            h = res(h, c)
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res2(res1(h, c), c))
        return self.final(torch.cat([h, skips.pop()], dim=1)).transpose(1, 2)


# --------------------------------------------------------------------------- observation encoders

class StateEncoder(nn.Module):
    """Low-dimensional observation history ``(B, H_o, D)`` -> features ``(B, H_o * feat_dim)``.

    A per-step MLP (Linear -> Mish -> Linear), outputs of the H_o steps concatenated.
    """

    def __init__(self, state_dim: int, obs_horizon: int = 2, feat_dim: int = 64, hidden: int = 256):
        super().__init__()
        self.state_dim, self.obs_horizon = state_dim, obs_horizon
        self.mlp = nn.Sequential(nn.Linear(state_dim, hidden), nn.Mish(), nn.Linear(hidden, feat_dim))
        self.out_dim = obs_horizon * feat_dim

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        if state.dim() != 3 or state.shape[1:] != (self.obs_horizon, self.state_dim):
            raise ValueError(f"expected state history (B, {self.obs_horizon}, {self.state_dim}), got {tuple(state.shape)}")
        return self.mlp(state).flatten(1)


class BasicBlockGN(nn.Module):
    """ResNet basic block with GroupNorm instead of BatchNorm: ``(B, C_in, h, w) -> (B, C_out, h/s, w/s)``."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, n_groups: int = 8):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.gn1 = nn.GroupNorm(_groups(c_out, n_groups), c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.gn2 = nn.GroupNorm(_groups(c_out, n_groups), c_out)
        self.short = (nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                    nn.GroupNorm(_groups(c_out, n_groups), c_out))
                      if stride != 1 or c_in != c_out else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.gn1(self.conv1(x)))
        return torch.relu(self.gn2(self.conv2(h)) + self.short(x))


class ResNetGN(nn.Module):
    """ResNet18-style image trunk trained from scratch, GroupNorm instead of BatchNorm.

    ``(B, 3, H, W)`` uint8-range-free float images in [0, 1] -> feature map ``(B, C, H/32, W/32)``
    (stem: 7x7 stride-2 conv + 3x3 stride-2 max-pool; 4 stages of 2 basic blocks, strides
    1, 2, 2, 2). ``widths=(64, 128, 256, 512)`` is ResNet18.
    """

    def __init__(self, widths=(64, 128, 256, 512), blocks_per_stage: int = 2, n_groups: int = 8):
        super().__init__()
        w0 = widths[0]
        self.stem = nn.Sequential(nn.Conv2d(3, w0, 7, 2, 3, bias=False),
                                  nn.GroupNorm(_groups(w0, n_groups), w0), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        stages, c = [], w0
        for i, w in enumerate(widths):
            blocks = [BasicBlockGN(c, w, 1 if i == 0 else 2, n_groups)]
            blocks += [BasicBlockGN(w, w, 1, n_groups) for _ in range(blocks_per_stage - 1)]
            stages.append(nn.Sequential(*blocks))
            c = w
        self.stages = nn.Sequential(*stages)
        self.out_channels = c
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem((img - self.mean) / self.std))


class ImageEncoder(nn.Module):
    """Image + joint-position history -> features ``(B, H_o * (feat_dim + 14))``.

    images ``(B, H_o, 3, H, W)`` floats in [0, 1], qpos ``(B, H_o, 14)`` (normalized). Each
    frame goes through :class:`ResNetGN`, global average pooling and Linear(C, feat_dim);
    the joint positions are appended per step (as Diffusion Policy does).
    """

    def __init__(self, obs_horizon: int = 2, feat_dim: int = 64, qpos_dim: int = 14,
                 widths=(64, 128, 256, 512), n_groups: int = 8):
        super().__init__()
        self.obs_horizon = obs_horizon
        self.trunk = ResNetGN(widths, n_groups=n_groups)
        self.proj = nn.Linear(self.trunk.out_channels, feat_dim)
        self.out_dim = obs_horizon * (feat_dim + qpos_dim)

    def forward(self, images: torch.Tensor, qpos: torch.Tensor) -> torch.Tensor:
        if images.dim() != 5 or images.shape[1] != self.obs_horizon or images.shape[2] != 3:
            raise ValueError(f"expected images (B, {self.obs_horizon}, 3, H, W), got {tuple(images.shape)}")
        b, ho = images.shape[:2]
        fmap = self.trunk(images.flatten(0, 1))
        feat = self.proj(fmap.mean(dim=(2, 3))).view(b, ho, -1)
        return torch.cat([feat, qpos], dim=2).flatten(1)


def sine_position_2d(h: int, w: int, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """2-D sine position embedding (DETR style) of an h x w grid, ``(h*w, dim)``; dim % 4 == 0.

    The first dim/2 channels encode the row, the rest the column, each as interleaved
    sin/cos of position * temperature^(-2i/(dim/2)).
    """
    if dim % 4:
        raise ValueError(f"2-D sine embedding needs dim divisible by 4, got {dim}")
    q = dim // 4
    freqs = temperature ** (-torch.arange(q, dtype=torch.float32) / q)
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")

    def enc(p):
        a = p.reshape(-1, 1) * freqs.reshape(1, -1)
        return torch.cat([torch.sin(a), torch.cos(a)], dim=1)

    return torch.cat([enc(ys), enc(xs)], dim=1)
