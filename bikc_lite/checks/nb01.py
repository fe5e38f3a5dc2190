"""Checkers for notebook 01 (consistency models)."""

from __future__ import annotations

import math
from typing import Callable

import torch

from .core import run_check

__all__ = ["check_karras_sigmas", "check_scalings", "check_curriculum_n", "check_ct_loss",
           "reference_ct_loss_from_outputs"]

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
    return run_check("scalings", fn, scalings, cases, atol=1e-9, rtol=1e-7, **kw)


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
    return run_check("ct_loss_from_outputs", fn, reference_ct_loss_from_outputs, cases,
                     atol=1e-9, rtol=1e-7, **kw)
