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
