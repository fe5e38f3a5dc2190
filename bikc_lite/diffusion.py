"""DDPM training and DDPM / DDIM sampling: the Diffusion Policy (DP) baseline.

Same network interface as :mod:`bikc_lite.consistency`: ``F(x_t, t, cond)`` where
``x_t`` is ``(B, ...)`` and ``t`` is the ``(B,)`` float timestep in [0, T-1]; here the
network predicts the noise epsilon (Ho et al. 2020; Chi et al. 2023, paper Appendix B:
100 training steps, squared-cosine betas, 10 DDIM steps at inference).

- :func:`cosine_betas`: betas of the squared-cosine schedule (Nichol & Dhariwal 2021),
  alpha_bar(t) = cos^2(((t/T) + s) / (1 + s) * pi/2), s = 0.008, betas capped at 0.999.
- :class:`DDPM`: the epsilon-prediction loss and a sampler that covers DDPM
  (eta = 1, ancestral) and DDIM (eta = 0, deterministic) on any k-step subsequence of
  the T training steps; predicted clean samples and the output clipped to [-1, 1].
"""

from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn.functional as F

from .config import DiffusionConfig
from .utils import randn

Network = Callable[[torch.Tensor, torch.Tensor, object], torch.Tensor]


def cosine_betas(num_steps: int, max_beta: float = 0.999, s: float = 0.008) -> torch.Tensor:
    """Squared-cosine ('squaredcos_cap_v2') betas, shape ``(num_steps,)``, float64.

    beta_i = min(1 - alpha_bar((i+1)/T) / alpha_bar(i/T), max_beta), i = 0..T-1.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def alpha_bar(u):
        return math.cos((u + s) / (1 + s) * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
             for i in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float64)


def _bcast(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return v.reshape(-1, *([1] * (like.dim() - 1)))


SAMPLERS = ("ddpm", "ddim")


class DDPM:
    """Epsilon-prediction DDPM with DDPM/DDIM sampling.

    ``alphas_cumprod[t]`` is alpha_bar_t for t = 0..T-1 (t = 0 is the least noisy step).
    """

    def __init__(self, cfg: DiffusionConfig = DiffusionConfig()):
        if cfg.beta_schedule != "squaredcos_cap_v2":
            raise ValueError(f"unknown beta_schedule {cfg.beta_schedule!r}; valid: 'squaredcos_cap_v2'")
        if cfg.prediction != "epsilon":
            raise ValueError(f"unknown prediction {cfg.prediction!r}; valid: 'epsilon'")
        self.cfg = cfg
        self.num_steps = cfg.train_steps
        self.betas = cosine_betas(cfg.train_steps)
        self.alphas_cumprod = torch.cumprod(1 - self.betas, dim=0)

    # -- training ---------------------------------------------------------------
    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Forward process q(x_t | x_0): sqrt(ab_t) x0 + sqrt(1 - ab_t) eps; t is ``(B,)`` long."""
        ab = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        return _bcast(ab.sqrt(), x0) * x0 + _bcast((1 - ab).sqrt(), x0) * noise

    def loss(self, net: Network, x0: torch.Tensor, cond=None, *,
             rng: torch.Generator | None = None) -> torch.Tensor:
        """E_{t, eps} ||eps - F(x_t, t, cond)||^2 with t ~ U{0..T-1} (mean over elements)."""
        b = x0.shape[0]
        t = torch.randint(0, self.num_steps, (b,), generator=rng).to(x0.device)
        noise = torch.randn(x0.shape, generator=rng, dtype=x0.dtype).to(x0.device)
        pred = net(self.add_noise(x0, noise, t), t.to(x0.dtype), cond)
        return F.mse_loss(pred, noise)

    # -- the same model as a denoiser of x + sigma z (a consistency-distillation teacher) --------
    def sigmas(self) -> torch.Tensor:
        """The noise level of each timestep in the variance-exploding form, sigma_t = sqrt((1 - ab_t) / ab_t),
        ascending, float64 ``(T,)``: x_t / sqrt(ab_t) = x_0 + sigma_t eps."""
        ab = self.alphas_cumprod
        return ((1 - ab) / ab).sqrt()

    def timestep_of(self, sigma: torch.Tensor) -> torch.Tensor:
        """The (fractional) timestep whose sigma_t is ``sigma``: linear in ln sigma between the two
        neighbouring timesteps, clamped to [0, T-1]; exact integers at the T levels of :meth:`sigmas`."""
        ls = self.sigmas().log()
        q = torch.as_tensor(sigma, dtype=torch.float64).log().clamp(float(ls[0]), float(ls[-1]))
        hi = torch.searchsorted(ls, q).clamp(1, len(ls) - 1)
        lo = hi - 1
        return lo.double() + (q - ls[lo]) / (ls[hi] - ls[lo])

    def denoiser(self, net: Network, cond=None) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """``D(x, sigma)``: the model's clean sample for x = x_0 + sigma eps (``x`` ``(B, ...)``, ``sigma``
        ``(B,)``), clipped to [-1, 1] when ``cfg.clip_sample`` as the sampler does. The network sees
        x_t = sqrt(ab) x with ab = 1 / (1 + sigma^2) at the timestep of :meth:`timestep_of`; one DDIM step
        from sigma to sigma' is then x' = D + (sigma' / sigma)(x - D) in the same form."""

        def denoise(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
            sig = torch.as_tensor(sigma, dtype=torch.float64).reshape(-1)
            t = self.timestep_of(sig).to(x.dtype).to(x.device)
            ab = (1.0 / (1.0 + sig ** 2)).to(x.dtype).to(x.device)
            eps = net(_bcast(ab.sqrt(), x) * x, t, cond)
            x0 = x - _bcast(sig.to(x.dtype).to(x.device), x) * eps
            return x0.clamp(-1.0, 1.0) if self.cfg.clip_sample else x0

        return denoise

    # -- sampling ---------------------------------------------------------------
    def timesteps(self, k: int) -> list[int]:
        """The k timesteps visited, descending ('leading' spacing: T//k * (k-1), ..., 0)."""
        if not 1 <= k <= self.num_steps:
            raise ValueError(f"number of sampling steps must be in 1..{self.num_steps}, got {k}")
        ratio = self.num_steps // k
        return [i * ratio for i in range(k)][::-1]

    def step_coefficients(self, t: int, t_prev: int | None, eta: float):
        """(ab_t, ab_prev, sigma_t) of one generalized DDIM step t -> t_prev (None = final).

        sigma_t = eta * sqrt((1 - ab_prev)/(1 - ab_t)) * sqrt(1 - ab_t/ab_prev); eta = 1 gives
        the DDPM posterior variance, eta = 0 the deterministic DDIM update.
        """
        ab_t = float(self.alphas_cumprod[t])
        ab_prev = float(self.alphas_cumprod[t_prev]) if t_prev is not None and t_prev >= 0 else 1.0
        var = (1 - ab_prev) / (1 - ab_t) * (1 - ab_t / ab_prev)
        return ab_t, ab_prev, eta * math.sqrt(max(var, 0.0))

    @torch.no_grad()
    def sample(self, net: Network, shape: tuple, cond=None, *, steps: int | None = None,
               sampler: str = "ddim", rng: torch.Generator | None = None, device=None,
               return_path: bool = False):
        """Draw ``shape`` samples with ``steps`` network calls.

        ``sampler='ddpm'`` is ancestral sampling (eta = 1; with steps = T it is exactly
        DDPM), ``'ddim'`` is deterministic DDIM (eta = 0). Default steps: T for DDPM,
        ``cfg.eval_steps`` for DDIM. The predicted x0 is clipped to [-1, 1] at every
        step when ``cfg.clip_sample`` (and epsilon re-derived from it), so the output is
        in [-1, 1].
        """
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; valid: {', '.join(SAMPLERS)}")
        eta = 1.0 if sampler == "ddpm" else 0.0
        if steps is None:
            steps = self.num_steps if sampler == "ddpm" else self.cfg.eval_steps
        ts = self.timesteps(steps)
        x = randn(shape, rng)  # rng: a generator, or one per row (batched rollouts)
        if device is not None:
            x = x.to(device)
        path = [x]
        for i, t in enumerate(ts):
            t_prev = ts[i + 1] if i + 1 < len(ts) else None
            ab_t, ab_prev, sig = self.step_coefficients(t, t_prev, eta)
            eps = net(x, torch.full((shape[0],), float(t), device=x.device), cond)
            x0 = (x - math.sqrt(1 - ab_t) * eps) / math.sqrt(ab_t)
            if self.cfg.clip_sample:
                x0 = x0.clamp(-1.0, 1.0)
                eps = (x - math.sqrt(ab_t) * x0) / math.sqrt(1 - ab_t)
            if t_prev is None:
                x = x0
            else:
                x = math.sqrt(ab_prev) * x0 + math.sqrt(max(1 - ab_prev - sig ** 2, 0.0)) * eps
                if sig > 0:
                    x = x + sig * randn(shape, rng).to(x.device)
            path.append(x)
        if self.cfg.clip_sample:
            x = x.clamp(-1.0, 1.0)
        return (x, path) if return_path else x
