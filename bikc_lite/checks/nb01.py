"""Checkers for notebook 01 (consistency models)."""

from __future__ import annotations

import math
from typing import Callable

import torch

from .core import adapted_check, graded_check, run_check

__all__ = ["check_karras_sigmas", "check_scalings", "check_curriculum_n", "check_ct_loss",
           "reference_ct_loss_from_outputs", "check_consistency_fn", "check_ct_pair_loss",
           "reference_consistency_fn", "reference_ct_pair_loss", "check_consistency_sample",
           "reference_consistency_sample"]

def _sig(*vals):
    return torch.tensor(vals, dtype=torch.float64)


def check_karras_sigmas(fn: Callable, **kw) -> Callable:
    """Exercise: ``karras_sigmas(n, sigma_min, sigma_max, rho) -> (n,) ascending``."""
    from ..consistency import karras_sigmas

    cases = [((11, 0.002, 80.0, 7.0), {}), ((161, 0.002, 80.0, 7.0), {}), ((5, 0.01, 10.0, 3.0), {})]
    # rtol 1e-10: float64 arithmetic in any order agrees to ~1e-15, a float32 result is off by ~1e-7 and fails
    return run_check("karras_sigmas", fn, karras_sigmas, cases, atol=1e-12, rtol=1e-10, **kw)


def check_scalings(fn: Callable, **kw) -> Callable:
    """Exercise: ``scalings(sigma, sigma_data, sigma_min) -> (c_skip, c_out, c_in)``."""
    from ..consistency import scalings

    cases = [((_sig(0.002, 0.01, 0.5, 1.0, 80.0), 0.5, 0.002), {}),
             ((_sig(0.05, 3.0, 20.0), 1.0, 0.05), {})]
    def at_sigma_min(i):
        def test(args, kwargs, expected, got):
            sig, sm = args[0], args[2]
            here = (sig - sm).abs() < 1e-12
            return bool(here.any()) and not torch.allclose(torch.as_tensor(got[i])[here].double(), expected[i][here])
        return test

    hints = [(at_sigma_min(1), "c_out must vanish at sigma = sigma_min (f(x, sigma_min) = x exactly): "
                               "its numerator is sigma_data * (sigma - sigma_min), not sigma_data * sigma"),
             (at_sigma_min(0), "c_skip must be 1 at sigma = sigma_min: (sigma - sigma_min)^2 in its denominator")]
    return run_check("scalings", fn, scalings, cases, atol=1e-9, rtol=1e-7, hints=hints, **kw)


def check_curriculum_n(fn: Callable, **kw) -> Callable:
    """Exercise: ``curriculum_n(k, total_steps, s0, s1) -> int``."""
    from ..consistency import curriculum_n

    cases = [((k, 1000, 10, 160), {}) for k in (0, 199, 200, 399, 400, 799, 800, 999)]
    cases += [((k, 6000, 10, 1280), {}) for k in (0, 749, 750, 5999)]
    cases += [((k, 7, 10, 160), {}) for k in (0, 1, 6)]
    return run_check("curriculum_n", fn, curriculum_n, cases, **kw)


def reference_ct_loss_from_outputs(student: torch.Tensor, target: torch.Tensor,
                                   sigma_n: torch.Tensor, sigma_next: torch.Tensor,
                                   c: float) -> torch.Tensor:
    """Reference: mean over the batch of lambda(sigma_n) * pseudo_huber(student, target).

    student, target: ``(B, ...)``; sigma_n, sigma_next: ``(B,)``; lambda = 1/(sigma_next - sigma_n).
    """
    from ..consistency import pseudo_huber

    return (pseudo_huber(student, target, c) / (sigma_next - sigma_n)).mean()


def check_ct_loss(fn: Callable, **kw) -> Callable:
    """Exercise: the weighted pseudo-Huber CT loss from the two networks' outputs."""
    g = torch.Generator().manual_seed(7)
    cases = []
    for shape in ((4, 2), (3, 16, 14)):
        s = torch.randn(shape, generator=g, dtype=torch.float64)
        t = s + 0.1 * torch.randn(shape, generator=g, dtype=torch.float64)
        lo = torch.rand(shape[0], generator=g, dtype=torch.float64) + 0.01
        hi = lo + torch.rand(shape[0], generator=g, dtype=torch.float64) + 0.01
        c = 0.00054 * math.sqrt(s[0].numel())
        cases.append(((s, t, lo, hi, c), {}))
    def per_element(args, kwargs, expected, got):
        s, t, lo, hi, c = args
        alt = ((torch.sqrt((s - t) ** 2 + c * c) - c).flatten(1).sum(1) / (hi - lo)).mean()
        return not isinstance(got, BaseException) and torch.allclose(torch.as_tensor(got).double(), alt, rtol=1e-6)

    hints = [(per_element, "that is the pseudo-Huber distance per element, summed; the paper's d is on the whole "
                           "per-sample vector: sqrt(||student - target||^2 + c^2) - c, the squares summed over every "
                           "non-batch element first")]
    return run_check("ct_loss_from_outputs", fn, reference_ct_loss_from_outputs, cases,
                     atol=1e-9, rtol=1e-7, hints=hints, **kw)


def _tiny_net(seed: int = 3):
    from ..toys import ToyDenoiser

    torch.manual_seed(seed)
    return ToyDenoiser(2, hidden=16, blocks=1, emb_dim=8).double()


def reference_consistency_fn(net, x: torch.Tensor, sigma: torch.Tensor, cfg) -> torch.Tensor:
    """f_theta(x, sigma) = c_skip(sigma) x + c_out(sigma) F(c_in(sigma) x, 250 ln sigma): x ``(B, ...)``,
    sigma ``(B,)`` (:func:`bikc_lite.consistency.denoise`)."""
    from ..consistency import denoise

    return denoise(net, x, sigma, None, cfg)


def check_consistency_fn(fn: Callable, **kw) -> Callable:
    """Exercise: ``consistency_fn(net, x, sigma, cfg) -> (B, 2)``, the boundary-parameterized network."""
    from ..config import ConsistencyConfig

    cfg = ConsistencyConfig()
    net = _tiny_net()
    g = torch.Generator().manual_seed(11)
    x = torch.randn(5, 2, generator=g, dtype=torch.float64)
    inputs = {
        "sigma = sigma_min for every sample (f must return x itself)": ((net, x, torch.full((5,), cfg.sigma_min, dtype=torch.float64), cfg), {}),
        "five noise levels from 0.01 to 80": ((net, x, torch.tensor([0.01, 0.3, 1.0, 7.0, 80.0], dtype=torch.float64), cfg), {}),
        "a second config (sigma_data 1.0)": ((net, x, torch.tensor([0.05, 0.5, 2.0, 9.0, 40.0], dtype=torch.float64),
                                              ConsistencyConfig(sigma_data=1.0)), {}),
    }
    return adapted_check("consistency_fn", fn, reference_consistency_fn, inputs, atol=1e-9, rtol=1e-7, **kw)


def reference_ct_pair_loss(net, x, z, idx, sigmas, cfg, *, cond=None, target_net=None) -> torch.Tensor:
    """The per-sample CT loss ``(B,)`` for given pairs and noise (:func:`bikc_lite.consistency.ct_pair_loss`)."""
    from ..consistency import ct_pair_loss

    return ct_pair_loss(net, x, z, idx, sigmas, cfg, cond=cond, target_net=target_net)


def check_ct_pair_loss(fn: Callable, **kw) -> Callable:
    """Exercise: ``ct_pair_loss(net, x, z, idx, sigmas, cfg, *, cond=None, target_net=None) -> (B,)``.

    Compared: the per-sample losses and the gradient of their mean with respect to every
    network weight (a target computed with gradients changes the gradient, not the value).
    """
    from ..config import ConsistencyConfig
    from ..consistency import karras_sigmas

    cfg = ConsistencyConfig()
    g = torch.Generator().manual_seed(12)
    cases = {}
    for n_points, b in ((11, 6), (41, 4)):
        sig = karras_sigmas(n_points, cfg.sigma_min, cfg.sigma_max, cfg.rho)
        x = torch.randn(b, 2, generator=g, dtype=torch.float64)
        z = torch.randn(b, 2, generator=g, dtype=torch.float64)
        idx = torch.randint(0, n_points - 1, (b,), generator=g)
        cases[f"N = {n_points}, batch {b}, pairs n = {idx.tolist()}"] = (x, z, idx, sig)

    def run(f):
        def at(label):
            x, z, idx, sig = cases[label]
            net = _tiny_net()
            per = f(net, x, z, idx, sig, cfg)
            grads = torch.autograd.grad(per.mean(), list(net.parameters()), allow_unused=True)
            flat = torch.cat([(gr if gr is not None else torch.zeros_like(p)).flatten()
                              for gr, p in zip(grads, net.parameters())])
            return per.detach(), flat
        return at

    return graded_check("ct_pair_loss", fn, reference_ct_pair_loss, run, list(cases), atol=1e-9, rtol=1e-6, **kw)



def reference_consistency_sample(net, n: int, sigmas, cfg, rng: torch.Generator) -> torch.Tensor:
    """Multistep consistency sampling of ``n`` 2-D points from the descending levels ``sigmas``
    (:func:`bikc_lite.consistency.sample_multistep`, Song et al. 2023, Algorithm 1)."""
    from ..consistency import sample_multistep

    return sample_multistep(net, (n, 2), sigmas, None, cfg, rng=rng)


def check_consistency_sample(fn: Callable, **kw) -> Callable:
    """Exercise: ``consistency_sample(net, n, sigmas, cfg, rng) -> (n, 2)``, one or more network calls.

    Each case gives the learner's function and the reference a fresh generator with the same
    seed, so the same draws must come out in the same order (noise of shape ``(n, 2)``, first
    ``sigma_0 z``, then one ``z`` per later level).
    """
    from ..config import ConsistencyConfig
    from ..consistency import sampling_sigmas

    cfg = ConsistencyConfig()
    net = _tiny_net(4).float()
    cases = {"one step from sigma_max (80)": ([cfg.sigma_max], 64),
             "two steps: 80, then 0.8": ([cfg.sigma_max, 0.8], 64),
             "four steps on a Karras grid, sigma_data 1.0": (sampling_sigmas(4, cfg), 16)}
    cfgs = {label: (ConsistencyConfig(sigma_data=1.0) if "sigma_data" in label else cfg) for label in cases}

    def run(f):
        def at(label):
            sigmas, n = cases[label]
            with torch.no_grad():
                return f(net, n, sigmas, cfgs[label], torch.Generator().manual_seed(5))
        return at

    hints = [(lambda a, k, e, got: not isinstance(got, BaseException) and tuple(getattr(got, "shape", ())) != tuple(e.shape),
              "return the final denoised point x0, shape (n, 2)"),
             (lambda a, k, e, got: isinstance(got, BaseException) and "generator" in str(got).lower(),
              "draw the noise with torch.randn((n, 2), generator=rng)")]
    return graded_check("consistency_sample", fn, reference_consistency_sample, run, list(cases),
                        atol=1e-5, rtol=1e-5, hints=hints, **kw)
