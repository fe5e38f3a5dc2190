"""Checkers for notebook 03 (keyposes and the two datasets)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .core import run_check

__all__ = ["check_merge_keyposes", "check_motion_stall", "reference_motion_stall", "reference_merge_keyposes"]


def reference_merge_keyposes(left, right, min_gap: int, length: int) -> np.ndarray:
    """Reference: sort(unique(left U right U {0, T-1})), then the gap rule of
    :func:`bikc_lite.keyposes.enforce_min_gap` (later survives, step 0 always survives)."""
    from ..keyposes import merge_keyposes

    return merge_keyposes(left, right, min_gap, length=length)


def reference_motion_stall(ee_pos: np.ndarray, dt: float = 0.02, speed_threshold: float = 0.05) -> np.ndarray:
    """Reference: steps t with v_{t-1} > threshold >= v_t, v_t = ||p_{t+1} - p_t|| / dt (v_{T-1} = v_{T-2})."""
    from ..keyposes import motion_stall_keyposes

    return motion_stall_keyposes(ee_pos, dt=dt, speed_threshold=speed_threshold, window=1, hold=1)


def _as_int_array(fn: Callable) -> Callable:
    def wrapped(*a, **k):
        out = fn(*a, **k)
        return np.asarray(out, dtype=np.int64).ravel() if out is not None else out
    return wrapped


def check_merge_keyposes(fn: Callable, **kw) -> Callable:
    """Exercise: ``merge_keyposes(left, right, min_gap, length) -> sorted int array``."""
    rng = np.random.default_rng(3)
    cases = [(([0, 3, 170, 399], [0, 173, 310, 399], 5, 400), {}),  # two close ones: the later survives
             (([0, 16, 167, 399], [0, 16, 306, 273, 399], 50, 400), {}),  # Transfer with the gap of 50
             (([4, 9], [1, 7, 30], 5, 40), {}),  # 4 is within the gap of step 0: step 0 survives
             (([5, 1, 9], [9, 3], 1, 12), {}),  # gap 1: the paper's sort(unique(...)) plus 0 and T-1
             (([], [], 5, 10), {})]
    for _ in range(4):
        T = int(rng.integers(30, 300))
        cases.append(((sorted(rng.integers(0, T, 6).tolist()), rng.integers(0, T, 5).tolist(),
                       int(rng.integers(2, 25)), T), {}))
    return run_check("merge_keyposes", _as_int_array(fn), reference_merge_keyposes, cases, atol=0, rtol=0, **kw)


def check_motion_stall(fn: Callable, **kw) -> Callable:
    """Exercise: ``motion_stall(ee_pos (T, 3), dt, speed_threshold) -> int array`` of stall steps."""
    rng = np.random.default_rng(11)
    cases = []
    T, dt = 120, 0.02
    v = np.where(np.arange(T) < 60, 0.1, 0.0)  # 0.1 m/s until step 60, then still
    p = np.zeros((T, 3))
    p[1:, 0] = np.cumsum(v[:-1] * dt)
    cases.append(((p, dt, 0.05), {}))
    speeds = np.abs(np.sin(np.arange(200) / 9.0)) * 0.12  # several slow-downs
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = np.cumsum(d * speeds[:, None] * dt, axis=0)
    cases.append(((q, dt, 0.05), {}))
    cases.append(((q, dt, 0.08), {}))
    cases.append(((q, 0.01, 0.1), {}))
    return run_check("motion_stall", _as_int_array(fn), reference_motion_stall, cases, atol=0, rtol=0, **kw)
