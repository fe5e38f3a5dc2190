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
        self.teacher = None
        """training='cd' only: the frozen :class:`~bikc_lite.policies.teacher.DiffusionTeacher` (``train``
        attaches it from ``consistency.teacher``)."""

    def loss(self, net, x, cond, step: int, total_steps: int, rng: torch.Generator | None = None,
             teacher_cond=None):
        """lambda d(f(x + sigma_hi z), stopgrad f(x_lo, sigma_lo)), batch mean, and an info dict.

        ``consistency.training`` 'ct' (the paper's): pairs of neighbouring levels of the N(k)
        grid, x_lo = x + sigma_lo z, info {'n_points': N(k)}; 'ect': continuous t with a gap that
        shrinks from denoising (:func:`~bikc_lite.consistency.ect_loss`), info {'stage',
        'mean_gap_ratio'}; 'cd': neighbouring levels of the N(k) grid, x_lo the teacher's DDIM
        step from x + sigma_hi z (:func:`~bikc_lite.consistency.cd_loss`), with the teacher's own
        condition ``teacher_cond`` of the batch.
        """
        if self.cfg.training == "cd":
            if self.teacher is None or teacher_cond is None:
                raise ValueError("consistency.training='cd' needs its teacher attached (train loads it from "
                                 "consistency.teacher) and the teacher's condition of the batch")
            # NOTE(bikc): training='cd' distills the consistency generator from a trained diffusion policy (Consistency Policy's recipe); the paper trains it from scratch.
            return cm.cd_loss(net, x, cond, self.cd_grid(step, total_steps), self.teacher.denoiser(teacher_cond),
                              self.cfg, rng=rng)
        if self.cfg.training == "ect":
            # NOTE(bikc): training='ect' replaces the paper's discrete CT curriculum by ECT's continuous, shrinking-gap consistency training that starts as denoising.
            return cm.ect_loss(net, x, cond, step, total_steps, self.cfg, rng=rng)
        loss, info = cm.ct_loss(net, x, cond, step, total_steps, self.cfg, rng=rng)
        return loss, {"n_points": info.n_points}

    def cd_grid(self, step: int, total_steps: int) -> torch.Tensor:
        """training='cd': consistency training's own grid at this step (the N(k)-point Karras levels of the
        curriculum) without its levels below the teacher's lowest one, sigma_min kept: only the target
        point of each pair differs from 'ct'.

        Below its lowest level (sigma 0.025 for 100 cosine steps) a diffusion teacher was never trained,
        and its DDIM chain on the full grid ends 0.0064 rad from the demonstrations on Insertion against
        0.0032 without those levels (DP-10's own sampler: 0.0027). Grids of the teacher's own levels
        (all ~100, or DP-10's 12) fitted far slower than CT's grid, and so did CT's own target on them
        (docs/generator.md).
        """
        if self.teacher is None:
            raise ValueError("the distillation grid needs the teacher (train attaches it from consistency.teacher)")
        cfg = self.cfg
        grid = cm.karras_sigmas(cm.curriculum_n(step, total_steps, cfg.s0, cfg.s1), cfg.sigma_min, cfg.sigma_max,
                                cfg.rho)
        lowest = float(self.teacher.ddpm.sigmas()[0])
        return torch.cat([grid[:1], grid[1:][grid[1:] >= lowest]])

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
