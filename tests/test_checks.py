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


def _consistency_without_skip(net, x, sigma, cfg):       # forgot c_skip * x: the boundary f(x, eps) = x breaks
    c_skip, c_out, c_in = cm.scalings(sigma, cfg.sigma_data, cfg.sigma_min)
    return c_out[:, None] * net(c_in[:, None] * x, cfg.noise_input_scale * torch.log(sigma))


def _pair_loss_target_with_grad(net, x, z, idx, sigmas, cfg, *, cond=None, target_net=None):
    lo, hi = sigmas[idx].to(x.dtype), sigmas[idx + 1].to(x.dtype)
    student = cm.denoise(net, x + hi[:, None] * z, hi, None, cfg)
    target = cm.denoise(net, x + lo[:, None] * z, lo, None, cfg)      # no stop-gradient: same value, other gradient
    return cm.pseudo_huber(student, target, cm.huber_c(x[0].numel())) / (hi - lo)


def _pair_loss_two_noises(net, x, z, idx, sigmas, cfg, *, cond=None, target_net=None):
    lo, hi = sigmas[idx].to(x.dtype), sigmas[idx + 1].to(x.dtype)
    student = cm.denoise(net, x + hi[:, None] * z, hi, None, cfg)
    with torch.no_grad():
        target = cm.denoise(net, x + lo[:, None] * z.flip(0), lo, None, cfg)   # not the shared z
    return cm.pseudo_huber(student, target, cm.huber_c(x[0].numel())) / (hi - lo)


@pytest.mark.parametrize("checker,reference,broken", [
    (checks.check_consistency_fn, checks.reference_consistency_fn, _consistency_without_skip),
    (checks.check_ct_pair_loss, checks.reference_ct_pair_loss, _pair_loss_target_with_grad),
    (checks.check_ct_pair_loss, checks.reference_ct_pair_loss, _pair_loss_two_noises),
])
def test_ct_step_checkers(checker, reference, broken, capsys):
    assert_checker_contract(checker, reference, broken, capsys)


def test_target_without_stop_gradient_has_the_same_loss_but_another_gradient():
    # why the checker compares gradients: an independent check that the two differ only there
    from bikc_lite.config import ConsistencyConfig

    cfg = ConsistencyConfig()
    sig = cm.karras_sigmas(11)
    g = torch.Generator().manual_seed(0)
    x, z = torch.randn(4, 2, generator=g, dtype=torch.float64), torch.randn(4, 2, generator=g, dtype=torch.float64)
    idx = torch.tensor([0, 3, 5, 9])
    out = []
    for f in (cm.ct_pair_loss, _pair_loss_target_with_grad):
        torch.manual_seed(3)
        net = checks.nb01._tiny_net()
        per = f(net, x, z, idx, sig, cfg)
        grad = torch.autograd.grad(per.mean(), list(net.parameters()))
        out.append((per.detach(), torch.cat([gr.flatten() for gr in grad])))
    assert torch.allclose(out[0][0], out[1][0])
    assert not torch.allclose(out[0][1], out[1][1])


def test_targeted_hints_name_the_common_mistakes(capsys):
    # c_out with sigma instead of sigma - sigma_min (the review's first trial)
    def c_out_without_eps(sigma, sigma_data=0.5, sigma_min=0.002):
        c_skip, c_out, c_in = cm.scalings(sigma, sigma_data, sigma_min)
        return c_skip, sigma_data * sigma / torch.sqrt(sigma_data ** 2 + sigma ** 2), c_in

    checks.check_scalings(c_out_without_eps)
    out = capsys.readouterr().out
    assert "FAILED" in out and "c_out must vanish at sigma = sigma_min" in out

    # pseudo-Huber per element instead of on the per-sample vector
    def per_element(s, t, lo, hi, c):
        return ((torch.sqrt((s - t) ** 2 + c * c) - c).flatten(1).sum(1) / (hi - lo)).mean()

    checks.check_ct_loss(per_element)
    assert "per-sample vector" in capsys.readouterr().out

    # a correct function gets no hint
    checks.check_scalings(cm.scalings)
    assert "Hint" not in capsys.readouterr().out
    # banners stay narrow: no line of the failure message is longer than about 170 characters
    checks.check_ct_loss(per_element)
    assert max(len(line) for line in capsys.readouterr().out.splitlines()) < 180
