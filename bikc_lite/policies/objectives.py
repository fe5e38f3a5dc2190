"""How a trajectory generator is trained and sampled: the objective object it holds.

Both objectives work on any denoiser ``net(x, noise, cond) -> (B, ...)`` and expose

- ``loss(net, x, cond, step, total_steps, rng=None) -> (loss, info)``: a scalar training
  loss on clean data ``x`` ``(B, H, D)`` with a global condition ``cond`` ``(B, C)``, and a dict
  of what it used;
- ``sample(net, shape, cond, steps=None, rng=None, device=None) -> (B, H, D)``: samples in
  [-1, 1] with ``steps`` network calls (``default_steps`` when None).

:class:`ConsistencyObjective` is BiKC's and CP's (consistency training, eq. traj_loss,
sampled in one step); :class:`DiffusionObjective` is the DP baseline's (epsilon-prediction
DDPM, sampled with DDIM). A new generator family adds a class here.
"""

from __future__ import annotations

import torch

from .. import consistency as cm
from ..config import ConsistencyConfig, DiffusionConfig
from ..diffusion import DDPM


class ConsistencyObjective:
    """Consistency training (:func:`bikc_lite.consistency.ct_loss`) and k-step consistency sampling."""

    name = "consistency"
    default_steps = 1
    """One network call per chunk (the paper's one-step inference)."""

    def __init__(self, cfg: ConsistencyConfig):
        self.cfg = cfg

    def loss(self, net, x, cond, step: int, total_steps: int, rng: torch.Generator | None = None):
        """lambda d(f(x + sigma_hi z), stopgrad f(x + sigma_lo z)), batch mean, and an info dict.

        ``consistency.training`` 'ct' (the paper's): pairs of neighbouring levels of the N(k)
        grid, info {'n_points': N(k)}; 'ect': continuous t with a gap that shrinks from
        denoising (:func:`~bikc_lite.consistency.ect_loss`), info {'stage', 'mean_gap_ratio'}.
        """
        if self.cfg.training == "ect":
            # NOTE(bikc): training='ect' replaces the paper's discrete CT curriculum by ECT's continuous, shrinking-gap consistency training that starts as denoising.
            return cm.ect_loss(net, x, cond, step, total_steps, self.cfg, rng=rng)
        loss, info = cm.ct_loss(net, x, cond, step, total_steps, self.cfg, rng=rng)
        return loss, {"n_points": info.n_points}

    def sample(self, net, shape, cond, steps: int | None = None, rng: torch.Generator | None = None, device=None):
        """x = f(sigma_max z, sigma_max) (or ``steps`` levels of :func:`~bikc_lite.consistency.sampling_sigmas`), clipped to [-1, 1]."""
        sigmas = cm.sampling_sigmas(steps or self.default_steps, self.cfg)
        return cm.sample_multistep(net, shape, sigmas, cond, self.cfg, rng=rng, device=device, clip=True)


class DiffusionObjective:
    """Epsilon-prediction DDPM training and DDIM sampling (:class:`bikc_lite.diffusion.DDPM`)."""

    name = "diffusion"

    def __init__(self, cfg: DiffusionConfig, default_steps: int = 10):
        self.cfg = cfg
        self.ddpm = DDPM(cfg)
        self.default_steps = int(default_steps)
        """DDIM calls per chunk at inference (paper: 10 in simulation)."""

    def loss(self, net, x, cond, step: int, total_steps: int, rng: torch.Generator | None = None):
        """E ||eps - F(x_t, t, cond)||^2 with t ~ U{0..T-1}; info {} (step and total_steps are unused)."""
        return self.ddpm.loss(net, x, cond, rng=rng), {}

    def sample(self, net, shape, cond, steps: int | None = None, rng: torch.Generator | None = None, device=None):
        """``steps`` deterministic DDIM calls; output in [-1, 1]."""
        return self.ddpm.sample(net, shape, cond, steps=steps or self.default_steps, sampler="ddim",
                                rng=rng, device=device)
