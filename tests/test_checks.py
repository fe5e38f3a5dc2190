"""Every exercise checker accepts the reference, rejects a broken version, and falls back."""

import pytest
import torch

from bikc_lite import checks, consistency as cm
from checker_contract import assert_checker_contract

CASES = [
    (checks.check_karras_sigmas, cm.karras_sigmas,
     lambda n, a, b, r: cm.karras_sigmas(n, a, b, r).flip(0)),
    (checks.check_karras_sigmas, cm.karras_sigmas,   # right values, but float32 where float64 is asked for
     lambda n, a, b, r: cm.karras_sigmas(n, a, b, r).float()),
    (checks.check_scalings, cm.scalings,
     lambda s, sd=0.5, sm=0.002: tuple(v * 1.01 for v in cm.scalings(s, sd, sm))),
    (checks.check_curriculum_n, cm.curriculum_n,
     lambda k, K, s0=10, s1=160: min(s0 * 2 ** (k // max(1, K // 5)), s1)),  # forgot the +1
    (checks.check_ct_loss, checks.reference_ct_loss_from_outputs,
     lambda s, t, lo, hi, c: ((s - t).flatten(1).pow(2).sum(1) / (hi - lo)).mean()),  # L2, not Huber
]


@pytest.mark.parametrize("checker,reference,broken", CASES)
def test_checker_pass_fail_unsolved(checker, reference, broken, capsys):
    assert_checker_contract(checker, reference, broken, capsys)


def test_fallback_returns_reference_values():
    def stub(*a, **k):
        raise NotImplementedError

    f = checks.check_scalings(stub)
    s = torch.tensor([0.5])
    assert all(torch.equal(a, b) for a, b in zip(f(s), cm.scalings(s)))


def test_a_crashing_solution_is_reported_not_raised(capsys):
    f = checks.check_curriculum_n(lambda *a: 1 / 0)
    assert f.check.status == "fail" and "ZeroDivisionError" in capsys.readouterr().out


def test_compare_reports_shape_and_value_differences():
    assert "shape" in checks.compare(torch.zeros(3), torch.zeros(4), 1e-6, 1e-6)
    assert "largest deviation" in checks.compare(torch.zeros(3), torch.tensor([0, 0, 1.0]), 1e-6, 1e-6)
    assert checks.compare((1, torch.ones(2)), (1, torch.ones(2)), 1e-6, 1e-6) is None
    assert "expected 3, got 4" in checks.compare(3, 4, 0, 0)


def test_summary_reports_the_latest_attempt_of_each_exercise(capsys):
    def stub(*a, **k):
        raise NotImplementedError

    checks.check_scalings(stub)
    checks.check_karras_sigmas(cm.karras_sigmas)
    capsys.readouterr()
    got = checks.summary(["karras_sigmas", "scalings", "never_checked"])
    assert got == {"karras_sigmas": "pass", "scalings": "unsolved", "never_checked": "not run"}
    assert "1/3 passed" in capsys.readouterr().out
    checks.check_scalings(cm.scalings)                 # solved later: the latest attempt counts
    capsys.readouterr()
    assert checks.summary(["scalings"]) == {"scalings": "pass"}
