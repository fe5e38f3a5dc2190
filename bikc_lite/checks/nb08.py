"""Checkers for notebook 08 (two demonstrated orders, mode coverage).

- :func:`check_grasp_order`: which arm took its object first, from the two objects' height
  traces (reference: :func:`bikc_lite.modes.order_from_heights`).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .core import run_check

__all__ = ["check_grasp_order", "reference_grasp_order"]


def reference_grasp_order(left_z, right_z, lift: float = 0.02, within: int = 30) -> tuple[str, int | None]:
    """``(mode, lag)``: the mode of :func:`bikc_lite.modes.order_from_heights` and ``t_R - t_L``
    (None unless both objects were taken)."""
    from ..modes import order_from_heights

    mode, t_l, t_r = order_from_heights(left_z, right_z, lift, within)
    return mode, (None if t_l is None or t_r is None else t_r - t_l)


def _rise(T: int, at: int | None, height: float = 0.08, base: float = 0.02, ramp: int = 30) -> np.ndarray:
    """A height trace resting at ``base`` that rises by ``height`` over ``ramp`` steps from step ``at``."""
    z = np.full(T, base)
    if at is not None:
        z[at:] += height * np.clip((np.arange(T - at) + 1) / ramp, 0, 1)
    return z


def check_grasp_order(fn: Callable, **kw) -> Callable:
    """Exercise: ``grasp_order(left_z (T,), right_z (T,), lift=0.02, within=30) -> (mode, lag)``.

    mode is 'A' (left object taken first), 'B', 'mixed' (both within ``within`` steps) or
    'neither'; lag = t_R - t_L, or None unless both objects were taken.
    """
    rng = np.random.default_rng(8)
    T = 300
    noisy = _rise(T, 120) + rng.normal(0, 0.002, T), _rise(T, 200) + rng.normal(0, 0.002, T)
    cases = [
        ((_rise(T, 100), _rise(T, 190)), {}),                 # left first: A
        ((_rise(T, 190), _rise(T, 100)), {}),                 # right first: B
        ((_rise(T, 100), _rise(T, 110)), {}),                 # together: mixed
        ((_rise(T, 100), _rise(T, 100 + 31)), {}),            # just outside the window
        ((_rise(T, 100), _rise(T, 100)), {"within": 0}),      # same step, zero window: still mixed
        ((_rise(T, 80), _rise(T, None)), {}),                 # only the left object ever rises
        ((_rise(T, None), _rise(T, 150)), {}),                # only the right one
        ((_rise(T, None), _rise(T, None)), {}),               # nothing taken
        ((_rise(T, 60, height=0.015), _rise(T, 90)), {}),     # a 1.5 cm nudge is not a grasp
        ((_rise(T, 100) + 0.3, _rise(T, 150) - 0.1), {}),     # heights relative to each object's start
        (noisy, {}),
        (noisy, {"lift": 0.05, "within": 100}),
    ]
    return run_check("grasp_order", fn, reference_grasp_order, cases, **kw)
