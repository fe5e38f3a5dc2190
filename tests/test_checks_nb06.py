"""Notebook 06's checkers accept the reference, reject a broken version, and fall back."""

import numpy as np
import pytest

from bikc_lite import checks
from bikc_lite.evaluate import stage_rates
from checker_contract import assert_checker_contract
from fakes import ScriptedPredictor


def _zero_not_none(max_rewards, stage_rewards, stage_names):
    cond, cum, overall = stage_rates(max_rewards, stage_rewards, stage_names)
    return {k: 0.0 if v is None else v for k, v in cond.items()}, cum, overall


def _cumulative_as_conditional(max_rewards, stage_rewards, stage_names):
    _, cum, overall = stage_rates(max_rewards, stage_rewards, stage_names)
    return dict(cum), cum, overall


def _every_step(qpos, targets, epsilon, action_horizon):
    return checks.reference_switch_steps(qpos, targets, epsilon, 1)   # checks at every step, not every chunk


def _less_or_equal(qpos, targets, epsilon, action_horizon):
    steps, j = [0], 0
    for s in range(action_horizon, len(qpos), action_horizon):
        if j + 1 >= len(targets):
            break
        if np.linalg.norm(qpos[s] - targets[j]) <= epsilon:
            j += 1
            steps.append(s)
    return steps


def _newest_first(chunks, t, m):   # the weights reversed: w_0 on the newest prediction
    preds = [np.asarray(c)[t - s] for s, c in chunks if s <= t < s + len(c)][::-1]
    w = np.exp(-m * np.arange(len(preds)))
    return (w[:, None] * np.stack(preds)).sum(0) / w.sum()


def _keeps_ended_chunks(chunks, t, m):   # a chunk that has run out still votes with its last action
    preds = [np.asarray(c)[min(t - s, len(c) - 1)] for s, c in chunks if s <= t]
    w = np.exp(-m * np.arange(len(preds)))
    return (w[:, None] * np.stack(preds)).sum(0) / w.sum()


def _ensemble_by_hand():
    # two chunks of 3 steps, from steps 0 and 1; at step 2 both cover it: (c0[2] + e^-m c1[1]) / (1 + e^-m)
    c0, c1 = np.array([[0.0], [1.0], [2.0]]), np.array([[10.0], [11.0], [12.0]])
    m = 0.5
    want = (2.0 + np.exp(-m) * 11.0) / (1 + np.exp(-m))
    assert checks.reference_ensemble_step([(0, c0), (1, c1)], 2, m)[0] == pytest.approx(want)
    assert checks.reference_ensemble_step([(0, c0), (1, c1)], 3, m)[0] == pytest.approx(12.0)  # c0 has ended


def test_reference_ensemble_step_by_hand():
    _ensemble_by_hand()


CASES = [
    (checks.check_ensemble_step, checks.reference_ensemble_step, _newest_first),
    (checks.check_ensemble_step, checks.reference_ensemble_step, _keeps_ended_chunks),
    (checks.check_stage_rates, stage_rates, _zero_not_none),
    (checks.check_stage_rates, stage_rates, _cumulative_as_conditional),
    (checks.check_switch_steps, checks.reference_switch_steps, _every_step),
    (checks.check_switch_steps, checks.reference_switch_steps, _less_or_equal),
]


@pytest.mark.parametrize("checker,reference,broken", CASES)
def test_checker_pass_fail_unsolved(checker, reference, broken, capsys):
    assert_checker_contract(checker, reference, broken, capsys)


def test_fallback_is_the_reference():
    def stub(*a, **k):
        raise NotImplementedError

    f = checks.check_switch_steps(stub)
    q = np.zeros((17, 14))
    assert f(q, np.zeros((3, 14)), 0.1, 8) == [0, 8, 16]
    g = checks.check_stage_rates(stub)
    assert g([0, 0, 1], (1, 2, 4), ("a", "b", "c"))[0]["c"] is None


def test_reference_rule_reproduces_the_policy():
    """Replaying a real BiKC Policy's recorded joints gives exactly the steps it switched at."""
    from bikc_lite.config import get_preset
    from bikc_lite.normalizer import Normalizer
    from bikc_lite.policies import build_policy

    p = get_preset("smoke")
    unit = {"min": -np.ones(14), "max": np.ones(14)}   # identity normalization of joints and actions
    norm = Normalizer({"qpos": unit, "action": unit, "object_poses": {"min": -np.ones(7), "max": np.ones(7)}})
    pol = build_policy("bikc", "transfer_cube", "state", norm, p, "cpu")
    targets = np.stack([np.full(14, 0.2), np.full(14, -0.1), np.full(14, 0.3), np.zeros(14)])
    pol.predictor = ScriptedPredictor(targets)
    pol.reset(0)
    q, qs = np.zeros(14), []
    for t in range(100):   # a fake arm that moves 15% of the way to the policy's current target each step
        qs.append(q.copy())
        pol.select_action({"qpos": q.copy(), "object_poses": np.zeros(7)})
        q = q + 0.15 * (pol.target_keypose - q)
    events = [e.step for e in pol.keypose_events]
    taken = np.stack([e.target for e in pol.keypose_events])
    assert len(events) >= 3
    got = checks.reference_switch_steps(np.stack(qs), taken, p.eval.keypose_threshold, p.policy.action_horizon)
    assert got == events
