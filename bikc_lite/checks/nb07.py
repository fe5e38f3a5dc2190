"""Checkers for notebook 07 (latency in the loop, the conveyor).

- :func:`check_realtime_schedule`: which action of which chunk runs at each control step when
  the world does not wait for inference (reference: :func:`bikc_lite.realtime.timeline`).
"""

from __future__ import annotations

from typing import Callable

from .core import raised, run_check

__all__ = ["check_realtime_schedule", "reference_realtime_schedule"]


def reference_realtime_schedule(delays, period: int, chunk_len: int, steps: int) -> list:
    """``[(k, i) or None per step]``: the ``executed`` list of :func:`bikc_lite.realtime.timeline`."""
    from ..realtime import timeline

    return timeline(list(delays), period, chunk_len, steps)["executed"]


def check_realtime_schedule(fn: Callable, **kw) -> Callable:
    """Exercise: ``realtime_schedule(delays, period, chunk_len, steps) -> [(k, i) or None, ...]``.

    delays: the delay of each request (the last one repeats); request k is made at t_k, arrives
    at t_k + d_k, and step t then executes its action i = t - t_k while i < chunk_len; the next
    request comes ``period`` steps after the previous one, never while one is in flight; None =
    nothing to execute (idle).
    """
    cases = [
        (([0], 8, 16, 24), {}),          # the paused schedule: every chunk runs its first 8 actions
        (([1], 8, 16, 24), {}),          # one step late: index 0 of each chunk is dropped
        (([2], 8, 16, 30), {}),          # idle only before the first chunk
        (([5], 8, 16, 40), {}),          # DP at the paper's 114 ms
        (([8], 8, 16, 40), {}),          # d = H - H_a: the old chunk lasts exactly until the new one
        (([11], 8, 16, 40), {}),         # slower than a period: requests wait, the arm idles
        (([0, 3, 1, 6], 8, 16, 40), {}),  # a different delay per request
        (([2], 5, 16, 30), {}),          # lead 3: a request every 5 steps
        (([0], 8, 6, 20), {}),           # chunks shorter than the period: idle at each end
        (([3], 8, 16, 0), {}),           # no steps at all
    ]
    def first_not_idle(a, k, e, got):
        return not isinstance(got, BaseException) and a[3] > 0 and a[0][0] > 0 and bool(got) and got[0] is not None

    def negative_index(a, k, e, got):
        return not isinstance(got, BaseException) and any(isinstance(x, (tuple, list)) and x[1] < 0 for x in got if x)

    hints = [
        (first_not_idle, "Step 0 has nothing to execute when the first chunk is late: it arrives at step d_0."),
        (negative_index, "The index is t - t_k, counted from the request, not from the arrival; it is never negative."),
        (raised("index out of range"), "When there are more requests than delays, the last delay repeats."),
    ]
    return run_check("realtime_schedule", fn, reference_realtime_schedule, cases, hints=hints, **kw)
