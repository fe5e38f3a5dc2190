"""Consistency-model pieces against closed forms and properties."""

import dataclasses
import math

import pytest
import torch

from bikc_lite import consistency as cm
from bikc_lite.config import ConsistencyConfig
from bikc_lite.toys import ToyDenoiser


def test_boundary_scalings_exact_at_sigma_min():
    for dtype in (torch.float32, torch.float64):
        s = torch.tensor([0.002], dtype=dtype)
        c_skip, c_out, _ = cm.scalings(s, 0.5, 0.002)
        assert c_skip.item() == 1.0 and c_out.item() == 0.0


@pytest.mark.parametrize("sigma", [0.01, 0.5, 2.0, 80.0])
def test_scalings_closed_form(sigma):
    sd, smin = 0.5, 0.002
    c_skip, c_out, c_in = cm.scalings(torch.tensor(sigma, dtype=torch.float64), sd, smin)
    assert c_skip.item() == pytest.approx(sd**2 / ((sigma - smin) ** 2 + sd**2), rel=1e-12)
    assert c_out.item() == pytest.approx(sd * (sigma - smin) / math.sqrt(sd**2 + sigma**2), rel=1e-12)
    assert c_in.item() == pytest.approx(1 / math.sqrt(sigma**2 + sd**2), rel=1e-12)


def test_denoise_is_identity_at_sigma_min_for_any_network():
    x = torch.randn(5, 3)
    junk = lambda x_in, noise, cond: 1e3 * torch.randn_like(x_in)  # noqa: E731
    out = cm.denoise(junk, x, torch.full((5,), 0.002), None, ConsistencyConfig())
    assert torch.equal(out, x)

def test_skip_scalings_give_a_unit_target_and_keep_the_boundary():
    sd, ss, smin = 0.5, 0.05, 0.002
    sig = torch.tensor([smin, 0.01, 0.1, 1.0, 10.0], dtype=torch.float64)
    c_skip, c_out, c_in = cm.skip_scalings(sig, sd, ss, smin)
    assert c_skip[0].item() == 1.0 and c_out[0].item() == 0.0
    # Monte Carlo: for x ~ N(0, sd^2), z ~ N(0, 1) the target (x - c_skip (x + sigma z)) / c_out has std 1
    g = torch.Generator().manual_seed(0)
    x, z = sd * torch.randn(200000, generator=g, dtype=torch.float64), torch.randn(200000, generator=g, dtype=torch.float64)
    for i in range(2, 5):  # (at sigma near sigma_min, c_out uses sigma - sigma_min to vanish exactly)
        target = (x - c_skip[i] * (x + sig[i] * z)) / c_out[i]
        assert target.std().item() == pytest.approx(1.0, abs=0.01)
    # sigma_skip = sigma_data is the paper's parametrization (c_out differs by sigma vs sigma - sigma_min only)
    std = cm.scalings(sig, sd, smin)
    same = cm.skip_scalings(sig, sd, sd, smin)
    assert torch.allclose(same[0], std[0], rtol=1e-12) and torch.allclose(same[1], std[1], rtol=2e-3)
    # denoise uses them when consistency.sigma_skip is set, and stays the identity at sigma_min
    net = lambda x_in, noise, cond: torch.ones_like(x_in)  # noqa: E731
    xs = torch.randn(3, 2)
    cfg = ConsistencyConfig(sigma_max=10.0, sigma_skip=ss)
    assert torch.equal(cm.denoise(net, xs, torch.full((3,), smin), None, cfg), xs)
    out = cm.denoise(net, xs, torch.full((3,), 1.0), None, cfg)
    cs, co, _ = cm.skip_scalings(torch.tensor(1.0), sd, ss, smin)
    assert torch.allclose(out, cs * xs + co, atol=1e-6)
    with pytest.raises(ValueError, match="sigma_skip"):
        ConsistencyConfig(sigma_skip=0.0)



def test_karras_endpoints_and_formula():
    s = cm.karras_sigmas(11, 0.002, 80.0, 7.0)
    assert s[0].item() == pytest.approx(0.002, rel=1e-12)
    assert s[-1].item() == pytest.approx(80.0, rel=1e-12)
    assert torch.all(s[1:] > s[:-1])
    i = 4  # 0-based: the formula's i = 5
    expect = (0.002 ** (1 / 7) + i / 10 * (80 ** (1 / 7) - 0.002 ** (1 / 7))) ** 7
    assert s[i].item() == pytest.approx(expect, rel=1e-12)
    with pytest.raises(ValueError, match="n >= 2"):
        cm.karras_sigmas(1)


def test_curriculum_table():
    # K = 1000, s0 = 10, s1 = 160: K' = floor(1000 / (log2(16) + 1)) = 200
    assert cm.curriculum_interval(1000, 10, 160) == 200
    table = {0: 11, 199: 11, 200: 21, 399: 21, 400: 41, 600: 81, 799: 81, 800: 161, 999: 161, 5000: 161}
    for k, n in table.items():
        assert cm.curriculum_n(k, 1000, 10, 160) == n, k
    # iCT's s1 = 1280: log2(128) + 1 = 8 stages
    assert cm.curriculum_interval(8000, 10, 1280) == 1000
    assert cm.curriculum_n(7999, 8000, 10, 1280) == 1281
    # a run shorter than the number of stages still terminates at s1 + 1
    assert cm.curriculum_n(4, 3, 10, 160) == 161
    with pytest.raises(ValueError):
        cm.curriculum_interval(0)


def test_pseudo_huber_limits_and_per_sample_form():
    x = torch.zeros(2, 4, dtype=torch.float64)
    assert torch.all(cm.pseudo_huber(x, x, 0.01) == 0)
    c = 0.01
    small = torch.full((1, 4), 1e-4, dtype=torch.float64)  # ||d|| = 2e-4 << c: ~ ||d||^2 / (2c)
    assert cm.pseudo_huber(small, x[:1], c).item() == pytest.approx((4 * 1e-8) / (2 * c), rel=1e-3)
    big = torch.full((1, 4), 10.0, dtype=torch.float64)  # ||d|| = 20 >> c: ~ ||d|| - c
    assert cm.pseudo_huber(big, x[:1], c).item() == pytest.approx(20 - c, abs=1e-5)
    # on the per-sample vector, not a sum over elements
    per_elem = sum(math.sqrt(10.0**2 + c * c) - c for _ in range(4))
    assert abs(cm.pseudo_huber(big, x[:1], c).item() - per_elem) > 1.0
    assert cm.huber_c(16 * 14) == pytest.approx(0.00054 * math.sqrt(224))


def test_index_probabilities():
    s = cm.karras_sigmas(21)
    u = cm.index_probabilities(s, ConsistencyConfig())
    assert u.shape == (20,) and torch.allclose(u, torch.full((20,), 1 / 20, dtype=torch.float64))
    ln = cm.index_probabilities(s, ConsistencyConfig(index_sampling="lognormal"))
    assert ln.sum().item() == pytest.approx(1.0) and torch.all(ln >= 0)
    # lognormal puts the most mass near exp(P_mean) ~ 0.33, not at the ends
    mid = ((s[:-1] + s[1:]) / 2)[ln.argmax()]
    assert 0.05 < mid.item() < 2.0
    with pytest.raises(ValueError, match="uniform"):
        cm.index_probabilities(s, ConsistencyConfig(index_sampling="bogus"))


class _Tiny(torch.nn.Module):
    def __init__(self):
        super().__init__()
        from bikc_lite.nets import SinusoidalEmbedding
        self.emb = SinusoidalEmbedding(16)
        self.net = torch.nn.Sequential(torch.nn.Linear(2 + 16, 64), torch.nn.SiLU(), torch.nn.Linear(64, 2))

    def forward(self, x, noise, cond=None):
        return self.net(torch.cat([x, self.emb(noise)], dim=1))


def _fixed_loss(net, data, cfg):
    g = torch.Generator().manual_seed(123)
    return cm.ct_loss(net, data, None, 0, 10, cfg, rng=g)[0].item()


def _near_modes(net, cfg):
    x = cm.sample_onestep(net, (400, 2), None, cfg, rng=torch.Generator().manual_seed(9))
    d = torch.minimum((x - 0.6).norm(dim=1), (x + 0.6).norm(dim=1))
    return (d < 0.2).float().mean().item()


def _two_modes():
    """A fresh toy denoiser (seed 0) and 512 points around the two modes +-(0.6, 0.6)."""
    torch.manual_seed(0)
    data = torch.cat([torch.randn(256, 2) * 0.05 + 0.6, torch.randn(256, 2) * 0.05 - 0.6])
    return ToyDenoiser(2, hidden=64, blocks=2, emb_dim=32), data


def _train_toy(loss_fn, net, data, cfg, steps: int = 600) -> None:
    """``steps`` Adam steps of ``loss_fn(net, batch, None, k, steps, cfg, rng=g)`` on batches of 128."""
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(1)
    for k in range(steps):
        loss, _ = loss_fn(net, data[torch.randint(0, 512, (128,), generator=g)], None, k, steps, cfg, rng=g)
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_ct_loss_decreases_and_one_step_samples_learn_the_modes():
    # The CT loss cannot go to zero (the two points of a pair carry the same z but sit on
    # different noise levels), so the check is: it decreases, and one-step samples that
    # start far from the data end up on its two modes.
    cfg = ConsistencyConfig(s0=10, s1=10)  # N(k) = 11 throughout: losses comparable
    net, data = _two_modes()
    before, near_before = _fixed_loss(net, data, cfg), _near_modes(net, cfg)
    _train_toy(cm.ct_loss, net, data, cfg)
    after, near_after = _fixed_loss(net, data, cfg), _near_modes(net, cfg)
    assert after < 0.9 * before, (before, after)
    assert near_before < 0.2 and near_after > 0.5, (near_before, near_after)


def test_target_network_default_is_stopgrad_copy():
    torch.manual_seed(0)
    net = _Tiny()
    copy = _Tiny()
    copy.load_state_dict(net.state_dict())
    x = torch.randn(32, 2) * 0.5
    a, _ = cm.ct_loss(net, x, None, 3, 10, rng=torch.Generator().manual_seed(5))
    b, _ = cm.ct_loss(net, x, None, 3, 10, rng=torch.Generator().manual_seed(5), target_net=copy)
    assert a.item() == pytest.approx(b.item(), rel=1e-6)
    a.backward()
    assert all(p.grad is not None for p in net.parameters())
    assert all(p.grad is None for p in copy.parameters())  # the target gets no gradient


def test_onestep_sampling_closed_form_with_zero_network():
    zero = lambda x_in, noise, cond: torch.zeros_like(x_in)  # noqa: E731
    cfg = ConsistencyConfig()
    out = cm.sample_onestep(zero, (4, 3), None, cfg, rng=torch.Generator().manual_seed(0))
    z = torch.randn((4, 3), generator=torch.Generator().manual_seed(0))
    c_skip = 0.25 / ((80 - 0.002) ** 2 + 0.25)
    assert torch.allclose(out, c_skip * 80 * z, atol=1e-6)


def test_multistep_shapes_clipping_and_validation():
    net = _Tiny()
    x = cm.sample_multistep(net, (7, 2), [80.0, 5.0, 0.5], clip=True, rng=torch.Generator().manual_seed(0))
    assert x.shape == (7, 2) and x.abs().max() <= 1.0
    _, path = cm.sample_multistep(net, (7, 2), [80.0, 0.5], return_path=True)
    assert len(path) == 2
    with pytest.raises(ValueError, match="descending"):
        cm.sample_multistep(net, (7, 2), [0.5, 80.0])
    with pytest.raises(ValueError, match="lie in"):
        cm.sample_multistep(net, (7, 2), [100.0])


# --------------------------------------------------------------------------- ECT and two-step sampling

def test_ect_gap_schedule_closed_form():
    t = torch.tensor([0.01, 0.5, 2.0, 10.0], dtype=torch.float64)
    # stage 0: r/t = 1 - n(t) <= 0 everywhere, so r is clipped to sigma_min (pure denoising)
    assert torch.equal(cm.ect_r(t, 0, 0.002), torch.full_like(t, 0.002))
    for stage in (1, 3, 7):
        n = 1 + 8 / (1 + torch.exp(t))  # 1 + 8 sigmoid(-t)
        want = (t * (1 - n / 2 ** stage)).clamp(min=0.002)
        assert torch.allclose(cm.ect_r(t, stage, 0.002), want, rtol=1e-12)
    r3, r7 = cm.ect_r(t, 3, 0.002), cm.ect_r(t, 7, 0.002)
    assert torch.all(r7 >= r3) and torch.all(r7 < t)  # the gap shrinks and stays positive
    # K = 800, 8 stages: 100 steps each; the last step is in the last stage
    assert [cm.ect_stage(k, 800, 8) for k in (0, 99, 100, 450, 799)] == [0, 0, 1, 4, 7]
    with pytest.raises(ValueError, match="ect_stages"):
        cm.ect_stage(0, 10, 0)


def test_ect_warmup_fraction_is_a_long_denoising_stage_then_equal_tuning_stages():
    # brute force: K = 1000, f = 0.6 -> steps 0..599 denoise, then 400 steps split into 3 stages
    want = [0] * 600 + [1 + (k * 3) // 400 for k in range(400)]
    assert [cm.ect_stage(k, 1000, 4, 0.6) for k in range(1000)] == want
    assert [cm.ect_stage(k, 1000, 4, None) for k in range(1000)] == [(k * 4) // 1000 for k in range(1000)]
    assert {cm.ect_stage(k, 1000, 1, 0.6) for k in range(1000)} == {0}  # one stage: a pure denoiser
    assert [cm.ect_stage(k, 10, 3, 0.0) for k in (0, 4, 5, 9)] == [1, 1, 2, 2]  # f = 0: no warm start
    with pytest.raises(ValueError, match="ect_warmup_fraction"):
        cm.ect_stage(0, 10, 4, 1.0)
    with pytest.raises(ValueError, match="ect_warmup_fraction"):
        ConsistencyConfig(ect_warmup_fraction=1.5)
    # the loss reads the field: at step 500 of 1000 it is still denoising with f = 0.6, not with f = None
    net, x = _Tiny(), torch.randn(8, 2) * 0.5
    warm = ConsistencyConfig(training="ect", sigma_max=10.0, ect_stages=4, ect_warmup_fraction=0.6)
    assert cm.ect_loss(net, x, None, 500, 1000, warm)[1]["stage"] == 0
    assert cm.ect_loss(net, x, None, 500, 1000, dataclasses.replace(warm, ect_warmup_fraction=None))[1]["stage"] == 2


def test_ect_stage_zero_is_the_denoising_loss():
    # at stage 0 the target is x + sigma_min z: the loss equals lambda d(f(x + t z, t), x + sigma_min z)
    torch.manual_seed(0)
    net, x = _Tiny(), torch.randn(16, 2) * 0.5
    cfg = ConsistencyConfig(training="ect", sigma_max=10.0)
    loss, info = cm.ect_loss(net, x, None, 0, 100, cfg, rng=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    t = torch.exp(cfg.ect_mean + cfg.ect_std * torch.randn(16, generator=g, dtype=torch.float64)).clamp(0.004, 10.0)
    z = torch.randn(x.shape, generator=g)
    tf = t.float()
    student = cm.denoise(net, x + tf[:, None] * z, tf, None, cfg)
    d = cm.pseudo_huber(student, x + cfg.sigma_min * z, cm.huber_c(2, cfg.huber_c_scale))
    assert info["stage"] == 0
    assert loss.item() == pytest.approx((d / (tf - cfg.sigma_min)).mean().item(), rel=1e-5)


def test_ect_later_stage_uses_a_stopgrad_target_and_top_fraction():
    torch.manual_seed(0)
    net, x = _Tiny(), torch.randn(64, 2) * 0.5
    cfg = ConsistencyConfig(training="ect", sigma_max=10.0, ect_top_fraction=1.0)
    loss, info = cm.ect_loss(net, x, None, 99, 100, cfg, rng=torch.Generator().manual_seed(1))
    assert info["stage"] == cfg.ect_stages - 1
    # every t is sigma_max: r/t = 1 - n(10)/2^7 for all of them
    n = 1 + 8 / (1 + math.exp(10.0))
    assert info["mean_gap_ratio"] == pytest.approx(1 - n / 2 ** 7, rel=1e-9)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_ect_learns_the_modes_in_one_step():
    cfg = ConsistencyConfig(training="ect", sigma_max=10.0, ect_stages=4)
    net, data = _two_modes()
    near_before = _near_modes(net, cfg)
    _train_toy(cm.ect_loss, net, data, cfg)
    assert near_before < 0.2 and _near_modes(net, cfg) > 0.5


def test_two_step_level_lies_on_the_training_grid():
    lesson = ConsistencyConfig(s0=10, s1=10, sigma_max=10.0)
    grid = cm.karras_sigmas(11, 0.002, 10.0, 7.0)
    level = cm.two_step_level(lesson)
    assert (torch.abs(grid / level - 1) < 1e-9).any()  # one of the 11 trained levels ...
    nearest = min(grid.tolist()[1:-1], key=lambda g: abs(math.log(g) - math.log(0.821)))  # brute force
    assert level == pytest.approx(nearest) and level == pytest.approx(0.988, abs=1e-3)
    assert cm.sampling_sigmas(2, lesson) == [10.0, level]
    paper = ConsistencyConfig()  # 161 levels up to 80: the nearest one is within a few percent
    assert abs(math.log(cm.two_step_level(paper) / 0.821)) < 0.05
    ect = ConsistencyConfig(training="ect")
    assert cm.two_step_level(ect) == 0.821 and cm.training_levels(ect) is None
    with pytest.raises(ValueError, match="consistency.training"):
        cm.two_step_level(ConsistencyConfig(training="bogus"))


def test_denoise_weight_adds_the_student_points_distance_to_the_clean_chunk():
    torch.manual_seed(0)
    net, x = _Tiny(), torch.randn(8, 2) * 0.5
    z, idx = torch.randn(8, 2), torch.randint(0, 10, (8,))
    base = ConsistencyConfig(sigma_max=10.0)
    sig = cm.karras_sigmas(11, base.sigma_min, base.sigma_max, base.rho)
    plain = cm.ct_pair_loss(net, x, z, idx, sig, base)
    lam = 0.7
    both = cm.ct_pair_loss(net, x, z, idx, sig, dataclasses.replace(base, denoise_weight=lam))
    # by hand: the student point and the EDM c_out = sd (s - s_min) / sqrt(sd^2 + s^2) of its level
    s_hi = sig[idx + 1].float()
    student = cm.denoise(net, x + s_hi[:, None] * z, s_hi, None, base)
    c_out = base.sigma_data * (s_hi - base.sigma_min) / torch.sqrt(base.sigma_data ** 2 + s_hi ** 2)
    extra = lam * torch.sqrt(((student - x) ** 2).sum(1) + cm.huber_c(2, base.huber_c_scale) ** 2) - \
        lam * cm.huber_c(2, base.huber_c_scale)
    torch.testing.assert_close(both, plain + extra / c_out, rtol=1e-5, atol=1e-6)
    # capped at a level: the pairs above it keep the plain loss
    capped = cm.ct_pair_loss(net, x, z, idx, sig, dataclasses.replace(base, denoise_weight=lam, denoise_max_sigma=0.5))
    low = s_hi <= 0.5
    assert 0 < int(low.sum()) < len(low)
    torch.testing.assert_close(capped, plain + low * extra / c_out, rtol=1e-5, atol=1e-6)
    # only consistency training has it, and it cannot be negative
    with pytest.raises(ValueError, match="denoise_weight"):
        ConsistencyConfig(training="ect", denoise_weight=1.0)
    with pytest.raises(ValueError, match="denoise_weight"):
        ConsistencyConfig(denoise_weight=-1.0)


@pytest.mark.parametrize("k, left", [(0, 1.0), (25, 0.5), (40, 0.2), (50, 0.0), (99, 0.0)])
def test_a_faded_denoising_term_weighs_what_is_left_of_its_fraction_of_the_run(k, left):
    # decay 0.5 of a 100-step run: full weight at step 0, half at 25, none from 50 on
    torch.manual_seed(0)
    net, x = _Tiny(), torch.randn(16, 2) * 0.5
    base = ConsistencyConfig(sigma_max=10.0, s0=10, s1=10)
    lam = 0.8

    def loss(cfg):
        return cm.ct_loss(net, x, None, k, 100, cfg, rng=torch.Generator().manual_seed(3))[1].per_sample

    plain = loss(base)
    full = loss(dataclasses.replace(base, denoise_weight=lam))
    faded = loss(dataclasses.replace(base, denoise_weight=lam, denoise_decay=0.5))
    # the pair loss is linear in the term's weight, so the faded loss lies that far along plain -> full
    torch.testing.assert_close(faded, plain + left * (full - plain), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(full, plain)
    # with a cap too: the capped term fades the same way, and past the fade the cap goes with it
    capped = dict(denoise_weight=lam, denoise_max_sigma=0.5)
    plain_c, full_c = plain, loss(dataclasses.replace(base, **capped))
    faded_c = loss(dataclasses.replace(base, **capped, denoise_decay=0.5))
    torch.testing.assert_close(faded_c, plain_c + left * (full_c - plain_c), rtol=1e-5, atol=1e-6)
    for bad in ({"denoise_decay": 0.0}, {"denoise_decay": 1.5}, {"denoise_decay": 0.5, "denoise_weight": 0.0}):
        with pytest.raises(ValueError, match="denoise_decay"):
            ConsistencyConfig(**{"denoise_weight": lam, **bad})
