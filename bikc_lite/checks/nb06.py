"""Checkers for notebook 06 (closed-loop evaluation).

- :func:`check_stage_rates`: per-stage success from the episodes' max rewards, conditional
  as the paper computes it (with the zero-attempts case), cumulative, and overall
  (reference: :func:`bikc_lite.evaluate.stage_rates`).
- :func:`check_switch_steps`: BiKC's online keypose rule replayed on a recorded joint
  trajectory (reference: :func:`reference_switch_steps`, the rule of
  :meth:`bikc_lite.policies.Policy.predict_action_chunk`).
- :func:`check_ensemble_step`: ACT's temporal ensembling of the chunks that cover one step
  (reference: :func:`reference_ensemble_step`, the rule of :meth:`bikc_lite.policies.Policy.select_action`).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from .core import run_check

__all__ = ["check_ensemble_step", "check_stage_rates", "check_switch_steps", "reference_ensemble_step",
           "reference_switch_steps"]


def check_stage_rates(fn: Callable, **kw) -> Callable:
    """Exercise: ``stage_rates(max_rewards, stage_rewards, stage_names) -> (cond, cum, overall)``.

    ``cond`` and ``cum`` are ``{stage name: fraction}``; a conditional rate is None when no
    episode reached the stage before (zero attempts).
    """
    from ..evaluate import stage_rates

    tr, ins = ("To grasp", "Lifting", "Transferring"), ("To grasp", "To contact", "To insert")
    rng = np.random.default_rng(6)
    cases = [
        (([0, 1, 2, 2, 4], (1, 2, 4), tr), {}),             # every stage attempted
        (([4, 4, 4, 3], (1, 2, 4), tr), {}),                 # reward 3 counts as 'Lifting' reached
        (([0, 0, 1], (1, 2, 4), tr), {}),                    # nobody lifted: 'Transferring' has no attempts
        (([0, 1, 1, 0], (2, 3, 4), ins), {}),                # insertion: no grasp at all
        (([int(v) for v in rng.integers(0, 5, 50)], (2, 3, 4), ins), {}),
    ]
    return run_check("stage_rates", fn, stage_rates, cases, atol=1e-12, rtol=1e-9, **kw)


def reference_switch_steps(qpos: np.ndarray, targets: np.ndarray, epsilon: float,
                           action_horizon: int) -> list[int]:
    """Steps at which online BiKC takes each row of ``targets (K, 14)``, replayed from ``qpos (T, 14)``.

    The first target is taken at step 0. A new chunk starts every ``action_horizon`` steps;
    at each one (step s > 0), when ``||qpos[s] - current target||_2 < epsilon`` the next
    target of the list is taken at s. The replay stops when the list is used up.
    Returns ``[0, s_1, s_2, ...]``, one step per target taken.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    steps, j = [0], 0
    for s in range(action_horizon, len(qpos), action_horizon):
        if j + 1 >= len(targets):
            break
        if np.linalg.norm(qpos[s] - np.asarray(targets[j], dtype=np.float64)) < epsilon:
            j += 1
            steps.append(s)
    return steps


def _path(points: Sequence[np.ndarray], lengths: Sequence[int]) -> np.ndarray:
    """Piecewise-linear joint trajectory through ``points`` with ``lengths[i]`` steps per segment."""
    out = [np.linspace(a, b, n, endpoint=False) for a, b, n in zip(points[:-1], points[1:], lengths)]
    return np.concatenate(out + [np.asarray(points[-1])[None]])


def check_switch_steps(fn: Callable, **kw) -> Callable:
    """Exercise: ``switch_steps(qpos (T, 14), targets (K, 14), epsilon, action_horizon) -> [steps]``."""
    rng = np.random.default_rng(60)
    k = rng.normal(0, 0.6, (4, 14))
    # a path that reaches k1, k2, k3 in turn (each held a while), targets predicted exactly
    held = _path([k[0], k[1], k[1], k[2], k[2], k[3], k[3]], [37, 12, 45, 9, 50, 20])
    # a path that passes close to its target only between two chunk boundaries
    e0 = np.eye(14)[0]
    brush = np.stack([k[1] + (0.5 - 0.45 * np.exp(-((t - 20) / 2.0) ** 2)) * e0 for t in range(64)])
    # the deviation is exactly epsilon at a boundary: '<', not '<='
    exact = np.stack([k[1] + (0.25 if t < 24 else 0.1) * e0 for t in range(48)])
    cases = [
        ((held, k[1:], 0.3, 8), {}),
        ((held, k[1:], 1.0, 8), {}),                       # a loose epsilon switches earlier
        ((held, k[1:3], 0.3, 8), {}),                      # the list runs out after one switch
        ((held + 0.01 * rng.normal(size=held.shape), k[1:], 0.3, 4), {}),
        ((brush, k[1:3], 0.2, 8), {}),
        ((exact, k[1:3], 0.25, 8), {}),
    ]
    return run_check("switch_steps", fn, reference_switch_steps, cases, **kw)


def reference_ensemble_step(chunks: Sequence[tuple[int, np.ndarray]], t: int, m: float) -> np.ndarray:
    """ACT's action at step ``t`` from ``chunks`` = [(start step s, chunk (k, D)), ...], oldest first.

    Every chunk with s <= t < s + k predicts ``chunk[t - s]`` for step t; those predictions,
    oldest first, are averaged with weights w_i = exp(-m i) (i = 0 the oldest), normalized.
    """
    from ..policies.act import ensemble_actions

    preds = [np.asarray(c)[t - s] for s, c in chunks if s <= t < s + len(c)]
    if not preds:
        raise ValueError(f"no chunk covers step {t}")
    return ensemble_actions(np.stack(preds), m)


def check_ensemble_step(fn: Callable, **kw) -> Callable:
    """Exercise: ``ensemble_step(chunks, t, m) -> (D,)`` (see :func:`reference_ensemble_step`)."""
    rng = np.random.default_rng(14)
    k = 5
    every = [(s, rng.normal(size=(k, 3))) for s in range(8)]       # a chunk every step, as ACT queries
    sparse = [(0, rng.normal(size=(k, 2))), (3, rng.normal(size=(k, 2))), (6, rng.normal(size=(k, 2)))]
    cases = [
        ((every[:1], 0, 0.01), {}),            # one chunk: its own prediction
        ((every[:4], 3, 0.01), {}),            # four chunks cover step 3
        ((every, 7, 0.01), {}),                # only the last k chunks still cover step 7
        ((every, 7, 0.0), {}),                 # m = 0: the plain mean
        ((every, 7, 2.0), {}),                 # large m: the oldest dominates
        ((sparse, 4, 0.01), {}),               # chunk 0 covers steps 0..4 and chunk 3 steps 3..7
        ((sparse, 6, 0.5), {}),                # chunk 0 has ended: chunks 3 and 6
    ]
    return run_check("ensemble_step", fn, reference_ensemble_step, cases, atol=1e-9, rtol=1e-7, **kw)
