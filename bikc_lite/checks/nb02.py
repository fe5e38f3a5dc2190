"""Checkers for notebook 02 (the ALOHA simulation and scripted demonstrations)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .core import run_check

__all__ = ["check_normalize_gripper_position", "check_interpolate_waypoints"]


def check_normalize_gripper_position(fn: Callable, **kw) -> Callable:
    """Exercise: ``normalize_gripper_position(x) -> (x - 0.01844) / (0.058 - 0.01844)``, any shape."""
    from ..sim.tasks import normalize_gripper_position

    cases = [((np.array([0.01844, 0.058]),), {}), ((np.array([0.021, 0.057, 0.03]),), {}),
             ((np.linspace(0.0, 0.07, 8).reshape(2, 4),), {})]
    return run_check("normalize_gripper_position", fn, normalize_gripper_position, cases,
                     atol=1e-9, rtol=1e-9, **kw)


def check_interpolate_waypoints(fn: Callable, **kw) -> Callable:
    """Exercise: ``interpolate_waypoints(times (K,), values (K, D), t) -> (D,) or (T, D)``.

    Linear between the waypoints around ``t``; the first/last row outside their range.
    """
    from ..sim.scripted import interpolate_waypoints

    times = np.array([0.0, 90.0, 130.0, 170.0, 400.0])
    rng = np.random.default_rng(2)
    values = rng.normal(size=(5, 8))
    cases = [((times, values, 0), {}), ((times, values, 45), {}), ((times, values, 130), {}),
             ((times, values, 399), {}), ((times, values, np.arange(0, 400, 7)), {}),
             ((np.array([10.0, 20.0]), np.array([[0.0], [1.0]]), np.array([0, 15, 25])), {})]
    return run_check("interpolate_waypoints", fn, interpolate_waypoints, cases, atol=1e-9, rtol=1e-9, **kw)
