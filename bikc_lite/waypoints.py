"""Waypoint schedules of the scripted demonstrators: quaternion helpers, piecewise-linear
interpolation and the two-arm :class:`Schedule` (plain numpy; no simulator).

Each task module (:mod:`bikc_lite.tasks`) builds its schedule from these; the demonstrator
(:mod:`bikc_lite.sim.scripted`) follows it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


# ----------------------------------------------------------------------------- quaternions
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of two quaternions ``(4,)`` in wxyz order."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def axis_angle_quat(axis: Sequence[float], degrees: float) -> np.ndarray:
    """Unit quaternion ``(4,)`` wxyz of a rotation by ``degrees`` about ``axis``."""
    ax = np.asarray(axis, dtype=np.float64)
    ax = ax / np.linalg.norm(ax)
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * ax])


# ----------------------------------------------------------------------------- waypoints
def interpolate_waypoints(times: np.ndarray, values: np.ndarray, t) -> np.ndarray:
    """Piecewise-linear interpolation of a waypoint schedule.

    times: ``(K,)`` strictly increasing time steps; values: ``(K, D)`` waypoint rows;
    t: a time step or an array ``(T,)``. Between ``times[k] <= t < times[k+1]`` the result
    is ``values[k] + (t - times[k]) / (times[k+1] - times[k]) * (values[k+1] - values[k])``;
    before the first / after the last waypoint it holds the first / last row.
    Returns ``(D,)`` for a scalar ``t``, ``(T, D)`` for an array.
    """
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if times.ndim != 1 or values.ndim != 2 or len(times) != len(values) or len(times) < 1:
        raise ValueError(f"expected times (K,) and values (K, D) with the same K >= 1, "
                         f"got {times.shape} and {values.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError(f"waypoint times must be strictly increasing, got {times}")
    tt = np.asarray(t, dtype=np.float64)
    out = np.stack([np.interp(tt.ravel(), times, values[:, j]) for j in range(values.shape[1])], axis=-1)
    return out[0] if tt.ndim == 0 else out.reshape(*tt.shape, values.shape[1])


@dataclass
class Schedule:
    """Waypoints of both arms: ``times`` ``(K,)`` and ``rows`` ``(K, 8)`` = xyz, quat wxyz, gripper."""

    left_times: np.ndarray
    left_rows: np.ndarray
    right_times: np.ndarray
    right_rows: np.ndarray

    @classmethod
    def from_points(cls, left, right) -> "Schedule":
        """A schedule from each arm's ``(time, xyz, quat wxyz, gripper)`` waypoints."""
        lt, lr = schedule_rows(left)
        rt, rr = schedule_rows(right)
        return cls(lt, lr, rt, rr)

    def action(self, t) -> np.ndarray:
        """Mocap action(s) at step(s) ``t``: ``(16,)`` or ``(T, 16)`` = [left 8, right 8]."""
        return np.concatenate([interpolate_waypoints(self.left_times, self.left_rows, t),
                               interpolate_waypoints(self.right_times, self.right_rows, t)], axis=-1)


def schedule_rows(points) -> tuple[np.ndarray, np.ndarray]:
    """``(times (K,), rows (K, 8))`` from ``(time, xyz, quat wxyz, gripper)`` waypoints."""
    times = np.array([p[0] for p in points], dtype=np.float64)
    rows = np.array([np.concatenate([p[1], p[2], [p[3]]]) for p in points], dtype=np.float64)
    return times, rows
