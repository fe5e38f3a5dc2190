"""Consistency models trained from scratch (consistency training, CT).

Implements the pieces BiKC's trajectory generator uses (paper Sec. 3 eq. cm_loss,
Sec. 4.2 eq. traj_loss, Sec. 4.3, Appendix A), following improved consistency
training (iCT, Song & Dhariwal 2023) where the paper defers to it:

- :func:`karras_sigmas`: the Karras discretization sigma_1 < ... < sigma_N.
- :func:`curriculum_n`: the step-shaped curriculum N(k) (Appendix A).
- :func:`scalings`: c_skip, c_out, c_in so that f(x, sigma_min) = x exactly.
- :func:`pseudo_huber`: d(x, y) = sqrt(||x - y||^2 + c^2) - c on the per-sample vector.
- :func:`ct_loss`: E[lambda(sigma_n) d(f_theta(x + sigma_{n+1} z, sigma_{n+1}),
  f_theta-(x + sigma_n z, sigma_n))], lambda = 1 / (sigma_{n+1} - sigma_n), mu = 0.
- :func:`sample_onestep`, :func:`sample_multistep`.

Everything is generic over a network ``F(x_in, noise, cond) -> tensor like x_in``:
``x_in`` is ``c_in(sigma) * x`` with the shape of a batch of samples ``(B, ...)``,
``noise`` is the ``(B,)`` noise-level input ``noise_input_scale * ln(sigma)`` and
``cond`` is whatever conditioning the network takes (or None).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import torch

from .config import ConsistencyConfig
from .utils import randn

Network = Callable[[torch.Tensor, torch.Tensor, object], torch.Tensor]


def karras_sigmas(n: int, sigma_min: float = 0.002, sigma_max: float = 80.0,
                  rho: float = 7.0, *, dtype=torch.float64) -> torch.Tensor:
    """Karras et al. (2022) noise levels, ascending, shape ``(n,)``.

    sigma_i = (sigma_min^(1/rho) + (i-1)/(n-1) (sigma_max^(1/rho) - sigma_min^(1/rho)))^rho,
    i = 1..n, so sigma_1 = sigma_min and sigma_n = sigma_max (Appendix A).
    """
    if n < 2:
        raise ValueError(f"karras_sigmas needs n >= 2 points, got n={n}")
    if not 0 < sigma_min < sigma_max:
        raise ValueError(f"expected 0 < sigma_min < sigma_max, got {sigma_min}, {sigma_max}")
    ramp = torch.arange(n, dtype=dtype) / (n - 1)
    lo, hi = sigma_min ** (1 / rho), sigma_max ** (1 / rho)
    return (lo + ramp * (hi - lo)) ** rho


def curriculum_interval(total_steps: int, s0: int = 10, s1: int = 160) -> int:
    """K' = floor(K / (log2(floor(s1/s0)) + 1)): training steps between doublings (Appendix A).

    Never less than 1, so very short runs still walk through the stages.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps (K) must be >= 1, got {total_steps}")
    if s0 < 1 or s1 < s0:
        raise ValueError(f"expected 1 <= s0 <= s1, got s0={s0}, s1={s1}")
    stages = math.log2(s1 // s0) + 1
    return max(1, math.floor(total_steps / stages))


def curriculum_n(k: int, total_steps: int, s0: int = 10, s1: int = 160) -> int:
    """Number of discretization points N(k) = min(s0 * 2^floor(k / K'), s1) + 1 (Appendix A).

    ``k`` is the 0-based training step and ``total_steps`` is K, the actual number of
    training steps of the run.
    """
    kp = curriculum_interval(total_steps, s0, s1)
    return min(s0 * 2 ** (k // kp), s1) + 1


def scalings(sigma: torch.Tensor, sigma_data: float = 0.5, sigma_min: float = 0.002):
    """Boundary-condition scalings (Appendix A, "Parameterization").

    c_skip = sd^2 / ((sigma - sigma_min)^2 + sd^2)
    c_out  = sd (sigma - sigma_min) / sqrt(sd^2 + sigma^2)
    c_in   = 1 / sqrt(sigma^2 + sd^2)
    so c_skip(sigma_min) = 1 and c_out(sigma_min) = 0 exactly. Shapes follow ``sigma``.
    """
    sigma = torch.as_tensor(sigma)
    sd2 = sigma_data ** 2
    c_skip = sd2 / ((sigma - sigma_min) ** 2 + sd2)
    c_out = sigma_data * (sigma - sigma_min) / torch.sqrt(sd2 + sigma ** 2)
    c_in = 1.0 / torch.sqrt(sigma ** 2 + sd2)
    return c_skip, c_out, c_in


def skip_scalings(sigma: torch.Tensor, sigma_data: float, sigma_skip: float, sigma_min: float = 0.002):
    """Boundary scalings whose skip term fades on its own scale ``sigma_skip``, (c_skip, c_out, c_in).

    c_skip = ss^2 / ((sigma - sigma_min)^2 + ss^2) and c_out the standard deviation of the
    target it leaves, sqrt((1 - c_skip)^2 sd^2 + c_skip^2 (sigma - sigma_min)^2), so that
    F = (x - c_skip x_sigma) / c_out has unit scale for data of std sd (EDM's rule for c_out
    at any c_skip); c_in as in :func:`scalings`. c_skip(sigma_min) = 1 and c_out(sigma_min) = 0
    exactly. With ss = sd it is :func:`scalings` up to sigma - sigma_min in c_out's denominator.
    With ss << sd the network predicts the clean chunk itself at all but the smallest levels,
    instead of cancelling a skip term c_skip x_sigma that carries c_skip sigma z of noise.
    """
    sigma = torch.as_tensor(sigma)
    s = sigma - sigma_min
    c_skip = sigma_skip ** 2 / (s ** 2 + sigma_skip ** 2)
    c_out = torch.sqrt((1 - c_skip) ** 2 * sigma_data ** 2 + c_skip ** 2 * s ** 2)
    c_in = 1.0 / torch.sqrt(sigma ** 2 + sigma_data ** 2)
    return c_skip, c_out, c_in


def huber_c(dim: int, scale: float = 0.00054) -> float:
    """iCT's pseudo-Huber constant c = scale * sqrt(dim) for samples of ``dim`` elements."""
    return scale * math.sqrt(dim)


def pseudo_huber(x: torch.Tensor, y: torch.Tensor, c: float) -> torch.Tensor:
    """Pseudo-Huber distance per sample: sqrt(||x - y||_2^2 + c^2) - c, shape ``(B,)``.

    ``x`` and ``y`` are ``(B, ...)``; the norm runs over all non-batch elements.
    NOTE(bikc): c = 0.00054*sqrt(dim) (iCT; 0.0081 for 16x14 chunks, as the official code) instead of the paper's 0.0064.

    The distance is applied to the per-sample vector, as the paper's formula and iCT state,
    not per element as much public code does; the two differ (per element it is a sum of
    scalar Huber terms).
    """
    diff = (x - y).flatten(1)
    return torch.sqrt(diff.pow(2).sum(dim=1) + c * c) - c


def _bcast(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return v.reshape(-1, *([1] * (like.dim() - 1)))


def boundary_scalings(sigma: torch.Tensor, cfg: ConsistencyConfig = ConsistencyConfig()):
    """(c_skip, c_out, c_in) at ``sigma`` of the scalings ``cfg`` selects: :func:`scalings`, or
    :func:`skip_scalings` when ``cfg.sigma_skip`` is set."""
    if cfg.sigma_skip is None:
        return scalings(sigma, cfg.sigma_data, cfg.sigma_min)
    # NOTE(bikc): consistency.sigma_skip (off in the paper's recipe) lets the skip term fade faster than sigma_data's scalings.
    return skip_scalings(sigma, cfg.sigma_data, cfg.sigma_skip, cfg.sigma_min)


def denoise(net: Network, x: torch.Tensor, sigma: torch.Tensor, cond=None,
            cfg: ConsistencyConfig = ConsistencyConfig()) -> torch.Tensor:
    """The consistency function f_theta(x, sigma) = c_skip x + c_out F(c_in x, c_noise, cond).

    x: ``(B, ...)``; sigma: ``(B,)`` (or a float, broadcast). Returns ``(B, ...)``.
    """
    sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device)
    if sigma.dim() == 0:
        sigma = sigma.expand(x.shape[0])
    c_skip, c_out, c_in = boundary_scalings(sigma, cfg)
    # NOTE(bikc): the paper does not say how sigma enters the network; 250 ln(sigma) as in iCT and the official code.
    noise = cfg.noise_input_scale * torch.log(sigma)
    out = net(_bcast(c_in, x) * x, noise, cond)
    return _bcast(c_skip, x) * x + _bcast(c_out, x) * out


def index_probabilities(sigmas: torch.Tensor, cfg: ConsistencyConfig) -> torch.Tensor:
    """Probabilities of the pair indices n = 0..N-2 (pairs sigma_n < sigma_{n+1}), shape ``(N-1,)``.

    'uniform': n ~ U{0, ..., N-2} (paper, Appendix A). 'lognormal': iCT's
    p(n) proportional to erf((ln sigma_{n+1} - P_mean)/(sqrt2 P_std)) - erf((ln sigma_n - P_mean)/(sqrt2 P_std)).
    """
    if cfg.index_sampling == "uniform":
        return torch.full((len(sigmas) - 1,), 1.0 / (len(sigmas) - 1), dtype=torch.float64)
    if cfg.index_sampling == "lognormal":
        z = (torch.log(sigmas.double()) - cfg.lognormal_mean) / (math.sqrt(2) * cfg.lognormal_std)
        e = torch.erf(z)
        p = e[1:] - e[:-1]
        return p / p.sum()
    raise ValueError(f"unknown index_sampling {cfg.index_sampling!r}; valid: 'uniform', 'lognormal'")


@dataclass
class CTLossInfo:
    """What one consistency-training loss evaluation used (for plots and logs)."""

    n_points: int
    """N(k), the number of discretization points at this step."""
    mean_weight: float
    """Mean of lambda(sigma_n) over the batch."""
    per_sample: torch.Tensor
    """(B,) weighted distances (detached)."""


def ct_loss(net: Network, x: torch.Tensor, cond, k: int, total_steps: int,
            cfg: ConsistencyConfig = ConsistencyConfig(), *,
            rng: torch.Generator | None = None,
            target_net: Network | None = None, pair_loss=None) -> tuple[torch.Tensor, CTLossInfo]:
    """Consistency-training loss at training step ``k`` of ``total_steps`` (eq. cm_loss / traj_loss).

    x: ``(B, ...)`` clean data (normalized to about [-1, 1]). One z ~ N(0, I) is shared by
    the two points x + sigma_{n+1} z (student, with gradients) and x + sigma_n z (target,
    no gradients). The target network theta^- = stopgrad(theta) (mu = 0): by default the
    same ``net`` evaluated under ``torch.no_grad``; pass ``target_net`` for an EMA copy.
    With ``cfg.denoise_decay`` the pair loss sees the step's weight (:func:`denoise_weight_at`; a ``pair_loss``
    of one's own that ignores ``cfg.denoise_weight``, as notebook 01's exercise does, ignores the fade too).
    This function draws the pair indices n and z; :func:`ct_pair_loss` (or ``pair_loss``, a
    function with its signature, e.g. a notebook's own) computes the loss from them.
    Returns the batch mean of lambda(sigma_n) d(., .) and a :class:`CTLossInfo`.
    """
    n_points = curriculum_n(k, total_steps, cfg.s0, cfg.s1)
    sigmas = karras_sigmas(n_points, cfg.sigma_min, cfg.sigma_max, cfg.rho)
    probs = index_probabilities(sigmas, cfg)
    cfg = denoise_weight_at(cfg, k, total_steps)
    b = x.shape[0]
    idx = torch.multinomial(probs, b, replacement=True, generator=rng)
    z = torch.randn(x.shape, generator=rng, dtype=x.dtype).to(x.device)
    fn = pair_loss or ct_pair_loss
    per = fn(net, x, z, idx, sigmas, cfg, cond=cond, target_net=target_net)
    weight = 1.0 / (sigmas[idx + 1] - sigmas[idx])
    info = CTLossInfo(n_points, float(weight.mean()), per.detach())
    return per.mean(), info


def denoise_weight_at(cfg: ConsistencyConfig, k: int, total_steps: int) -> ConsistencyConfig:
    """``cfg`` with the denoising term's weight of step ``k`` of ``total_steps`` (``cfg.denoise_decay``:
    linear to 0 at that fraction of the run; unchanged without it). At weight 0 the term is off."""
    if not cfg.denoise_weight or cfg.denoise_decay is None:
        return cfg
    # NOTE(bikc): consistency.denoise_decay fades the denoising term linearly to 0 at a fraction of the run (the run ends on the paper's loss alone).
    left = max(0.0, 1.0 - k / (cfg.denoise_decay * total_steps))
    if left == 0.0:
        return replace(cfg, denoise_weight=0.0, denoise_max_sigma=None, denoise_decay=None)
    return replace(cfg, denoise_weight=cfg.denoise_weight * left)


def ct_pair_loss(net: Network, x: torch.Tensor, z: torch.Tensor, idx: torch.Tensor, sigmas: torch.Tensor,
                 cfg: ConsistencyConfig = ConsistencyConfig(), *, cond=None,
                 target_net: Network | None = None) -> torch.Tensor:
    """The per-sample consistency-training loss for given pairs and noise, ``(B,)``.

    x, z: ``(B, ...)`` data and one shared standard normal draw; idx: ``(B,)`` pair indices n;
    sigmas: the ``(N,)`` ascending grid. Student f_theta(x + sigma_{n+1} z, sigma_{n+1}) with
    gradients; target f_theta-(x + sigma_n z, sigma_n) without (theta- = stopgrad(theta), or
    ``target_net``); returns lambda(sigma_n) d(student, target) with lambda = 1/(sigma_{n+1} -
    sigma_n) and d the pseudo-Huber distance with c = :func:`huber_c` of the sample size; with
    ``cfg.denoise_weight`` > 0 plus that weight times d(student, x) / c_out(sigma_{n+1}) (on the pairs with
    sigma_{n+1} <= ``cfg.denoise_max_sigma`` when that is set).
    """
    sig_lo = sigmas[idx].to(x.dtype).to(x.device)
    sig_hi = sigmas[idx + 1].to(x.dtype).to(x.device)
    student = denoise(net, x + _bcast(sig_hi, x) * z, sig_hi, cond, cfg)
    with torch.no_grad():
        target = denoise(target_net if target_net is not None else net, x + _bcast(sig_lo, x) * z, sig_lo, cond, cfg)
    weight = 1.0 / (sig_hi - sig_lo)
    c = huber_c(x[0].numel(), cfg.huber_c_scale)
    per = weight * pseudo_huber(student, target, c)
    if cfg.denoise_weight:
        # NOTE(bikc): consistency.denoise_weight > 0 adds a denoising term (the student point against the clean chunk, after Consistency Trajectory Models' auxiliary loss) to the paper's consistency-training loss.
        w = cfg.denoise_weight / output_scale(sig_hi, cfg)
        if cfg.denoise_max_sigma is not None:
            w = w * (sig_hi <= cfg.denoise_max_sigma)
        per = per + w * pseudo_huber(student, x, c)
    return per


def output_scale(sigma: torch.Tensor, cfg: ConsistencyConfig = ConsistencyConfig()) -> torch.Tensor:
    """c_out(sigma) of the boundary scalings ``cfg`` selects (:func:`boundary_scalings`)."""
    return boundary_scalings(sigma, cfg)[1]


def ect_stage(k: int, total_steps: int, stages: int, warmup_fraction: float | None = None) -> int:
    """The gap stage of continuous consistency training at step ``k``, 0 .. stages - 1.

    Stage 0 trains the denoiser (r = 0); each later stage halves the gap t - r. By default the
    run splits into ``stages`` equal parts, a = floor(k * stages / K). With ``warmup_fraction``
    f, stage 0 is the first f K steps (a denoising warm start of the same network) and the
    remaining (1 - f) K steps split equally into stages 1 .. stages - 1 (consistency tuning).
    """
    if total_steps < 1:
        raise ValueError(f"total_steps (K) must be >= 1, got {total_steps}")
    if stages < 1:
        raise ValueError(f"consistency.ect_stages must be >= 1, got {stages}")
    if warmup_fraction is None:
        return min(stages - 1, (k * stages) // total_steps)
    if not 0 <= warmup_fraction < 1:
        raise ValueError(f"consistency.ect_warmup_fraction must be in [0, 1), got {warmup_fraction!r}")
    warm = int(round(warmup_fraction * total_steps))
    if k < warm or stages == 1:
        return 0
    return min(stages - 1, 1 + ((k - warm) * (stages - 1)) // max(1, total_steps - warm))


def ect_r(t: torch.Tensor, stage: int, sigma_min: float = 0.002) -> torch.Tensor:
    """The lower level r(t) of ECT's pairs at gap stage ``stage`` (q = 2), clipped below at sigma_min.

    r / t = 1 - n(t) / 2^stage with n(t) = 1 + 8 sigmoid(-t) (Geng et al. 2024): at stage 0
    r = sigma_min for every t (denoising: the target is the clean sample); the gap t - r then
    halves stage by stage, smallest where t is large. Shapes follow ``t``.
    """
    n = 1.0 + 8.0 * torch.sigmoid(-t)
    r = t * (1.0 - n / 2.0 ** stage)
    return r.clamp(min=sigma_min)


def ect_loss(net: Network, x: torch.Tensor, cond, k: int, total_steps: int,
             cfg: ConsistencyConfig = ConsistencyConfig(), *,
             rng: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
    """Continuous-sigma consistency training with a shrinking gap (ECT), batch mean and info.

    ln t ~ N(ect_mean, ect_std^2) clipped to [2 sigma_min, sigma_max] (a fraction ect_top_fraction
    at exactly sigma_max), r = :func:`ect_r` (t, stage), one z shared by both points:
    lambda d(f_theta(x + t z, t), stopgrad f_theta(x + r z, r)) with lambda = 1 / (t - r) and d
    the pseudo-Huber distance of :func:`pseudo_huber`. Where r = sigma_min the target is
    f(x + sigma_min z, sigma_min) = x + sigma_min z, the boundary condition, without a network call.
    """
    b = x.shape[0]
    u = torch.randn(b, generator=rng, dtype=torch.float64)
    t = torch.exp(cfg.ect_mean + cfg.ect_std * u).clamp(2 * cfg.sigma_min, cfg.sigma_max)
    if cfg.ect_top_fraction > 0:
        top = torch.rand(b, generator=rng, dtype=torch.float64) < cfg.ect_top_fraction
        t = torch.where(top, torch.full_like(t, cfg.sigma_max), t)
    z = torch.randn(x.shape, generator=rng, dtype=x.dtype).to(x.device)
    stage = ect_stage(k, total_steps, cfg.ect_stages, cfg.ect_warmup_fraction)
    r = ect_r(t, stage, cfg.sigma_min)
    t_, r_ = t.to(x.dtype).to(x.device), r.to(x.dtype).to(x.device)
    student = denoise(net, x + _bcast(t_, x) * z, t_, cond, cfg)
    target = x + _bcast(r_, x) * z  # f(., sigma_min) is the identity
    inner = r_ > cfg.sigma_min
    if bool(inner.any()):
        with torch.no_grad():
            ci = cond[inner] if isinstance(cond, torch.Tensor) else cond
            target = target.clone()
            target[inner] = denoise(net, target[inner], r_[inner], ci, cfg)
    weight = 1.0 / (t_ - r_)
    per = weight * pseudo_huber(student, target, huber_c(x[0].numel(), cfg.huber_c_scale))
    return per.mean(), {"stage": stage, "mean_gap_ratio": float((r / t).mean())}


def cd_loss(net: Network, x: torch.Tensor, cond, levels: torch.Tensor, teacher: Callable,
            cfg: ConsistencyConfig = ConsistencyConfig(), *,
            rng: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
    """Consistency distillation (Song et al. 2023, Algorithm 2) from a teacher denoiser, batch mean and info.

    A pair sigma_n < sigma_{n+1} of the ascending grid ``levels`` (n drawn as in
    :func:`index_probabilities`) and one z per sample: the student sees x_hi = x + sigma_{n+1} z;
    the teacher's deterministic step (DDIM, the Euler step of the probability-flow ODE)
    x_lo = D + (sigma_n / sigma_{n+1})(x_hi - D), D = ``teacher(x_hi, sigma_{n+1})``, gives the point the
    target network theta^- = stopgrad(theta) sees. Loss lambda d(f_theta(x_hi, sigma_{n+1}),
    f_theta-(x_lo, sigma_n)) with lambda = 1 / (sigma_{n+1} - sigma_n) and d the pseudo-Huber distance,
    as :func:`ct_pair_loss`: only the target point differs from consistency training's x + sigma_n z.
    """
    probs = index_probabilities(levels, cfg)
    idx = torch.multinomial(probs, x.shape[0], replacement=True, generator=rng)
    z = torch.randn(x.shape, generator=rng, dtype=x.dtype).to(x.device)
    sig_lo = levels[idx].to(x.dtype).to(x.device)
    sig_hi = levels[idx + 1].to(x.dtype).to(x.device)
    x_hi = x + _bcast(sig_hi, x) * z
    student = denoise(net, x_hi, sig_hi, cond, cfg)
    with torch.no_grad():
        d = teacher(x_hi, levels[idx + 1])
        x_lo = d + _bcast(sig_lo / sig_hi, x) * (x_hi - d)
        target = denoise(net, x_lo, sig_lo, cond, cfg)
    weight = 1.0 / (sig_hi - sig_lo)
    per = weight * pseudo_huber(student, target, huber_c(x[0].numel(), cfg.huber_c_scale))
    return per.mean(), {"n_points": len(levels)}


@torch.no_grad()
def sample_onestep(net: Network, shape: tuple, cond=None,
                   cfg: ConsistencyConfig = ConsistencyConfig(), *,
                   rng: torch.Generator | None = None, device=None,
                   clip: bool = False) -> torch.Tensor:
    """One network call: x = f_theta(sigma_max z, sigma_max), z ~ N(0, I); shape ``shape``."""
    return sample_multistep(net, shape, [cfg.sigma_max], cond, cfg, rng=rng,
                            device=device, clip=clip)


@torch.no_grad()
def sample_multistep(net: Network, shape: tuple, sigmas, cond=None,
                     cfg: ConsistencyConfig = ConsistencyConfig(), *,
                     rng: torch.Generator | None = None, device=None,
                     clip: bool = False, return_path: bool = False):
    """Multistep consistency sampling (Song et al. 2023, Algorithm 1).

    ``sigmas`` is descending and starts at sigma_max: x0 = f(sigma_0 z, sigma_0), then for
    each later sigma_i: x = x0 + sqrt(sigma_i^2 - sigma_min^2) z, x0 = f(x, sigma_i).
    ``len(sigmas)`` network calls. Returns ``(B, ...)``, or with ``return_path`` also the
    list of (noisy input, denoised output) pairs per step.
    """
    sigmas = [float(s) for s in sigmas]
    if not sigmas or any(a <= b for a, b in zip(sigmas, sigmas[1:])):
        raise ValueError(f"sigmas must be a non-empty strictly descending list, got {sigmas}")
    if any(s <= cfg.sigma_min or s > cfg.sigma_max for s in sigmas):
        raise ValueError(f"every sigma must lie in ({cfg.sigma_min}, {cfg.sigma_max}], got {sigmas}")
    x = randn(shape, rng) * sigmas[0]  # rng: a generator, or one per row (batched rollouts)
    if device is not None:
        x = x.to(device)
    path = []
    x0 = denoise(net, x, torch.full((shape[0],), sigmas[0], device=x.device), cond, cfg)
    path.append((x, x0))
    for s in sigmas[1:]:
        z = randn(shape, rng).to(x0.device)
        x = x0 + math.sqrt(s * s - cfg.sigma_min ** 2) * z
        x0 = denoise(net, x, torch.full((shape[0],), s, device=x.device), cond, cfg)
        path.append((x, x0))
    if clip:
        x0 = x0.clamp(-1.0, 1.0)
    return (x0, path) if return_path else x0


def sampling_sigmas(k: int, cfg: ConsistencyConfig = ConsistencyConfig()) -> list[float]:
    """Descending noise levels of k-step consistency sampling, starting at sigma_max.

    k = 1: [sigma_max] (one network call); k = 2: [sigma_max, cfg.two_step_sigma];
    k > 2: the first k levels of a (k+1)-point Karras grid, from the top.
    """
    if not isinstance(k, int) or k < 1:
        raise ValueError(f"consistency sampling needs k >= 1 steps, got {k!r}")
    if k == 1:
        return [cfg.sigma_max]
    if k == 2:
        # NOTE(bikc): the paper samples in one step only; two-step sampling re-noises to two_step_sigma (iCT: 0.821), snapped to a training level under 'ct'.
        return [cfg.sigma_max, two_step_level(cfg)]
    return karras_sigmas(k + 1, cfg.sigma_min, cfg.sigma_max, cfg.rho).tolist()[::-1][:k]


def training_levels(cfg: ConsistencyConfig = ConsistencyConfig()) -> torch.Tensor | None:
    """The noise levels the network is trained at by the end of a 'ct' run (the final curriculum
    grid, N = s1 + 1 Karras points; 'cd' distills on the same grid), or None for 'ect', which trains on
    continuous sigma."""
    if cfg.training == "ect":
        return None
    return karras_sigmas(cfg.s1 + 1, cfg.sigma_min, cfg.sigma_max, cfg.rho)


def two_step_level(cfg: ConsistencyConfig = ConsistencyConfig()) -> float:
    """The re-noise level of two-step sampling: ``two_step_sigma``, snapped (in ln sigma) to the nearest
    interior level of the final 'ct' training grid; unchanged for 'ect' (continuous sigma)."""
    levels = training_levels(cfg)
    if levels is None:
        return float(cfg.two_step_sigma)
    inner = levels[1:-1] if len(levels) > 2 else levels
    i = int(torch.argmin((torch.log(inner) - math.log(cfg.two_step_sigma)).abs()))
    return float(inner[i])

