"""DDPM / DDIM against closed forms: the schedule, the posterior variance, an oracle network."""

import math

import pytest
import torch

from bikc_lite.config import DiffusionConfig
from bikc_lite.diffusion import DDPM, cosine_betas


def _alpha_bar(u, s=0.008):
    return math.cos((u + s) / (1 + s) * math.pi / 2) ** 2


def test_cosine_betas_closed_form():
    b = cosine_betas(100)
    assert b.shape == (100,) and b.max() <= 0.999 and b.min() > 0
    ab = torch.cumprod(1 - b, 0)
    for t in (0, 10, 50, 90):  # no cap before the last step: alpha_bar_t = f((t+1)/T) / f(0)
        assert ab[t].item() == pytest.approx(_alpha_bar((t + 1) / 100) / _alpha_bar(0), rel=1e-9)


def test_ddpm_step_variance_is_the_posterior_variance():
    d = DDPM(DiffusionConfig())
    for t in (1, 30, 99):
        _, _, sig = d.step_coefficients(t, t - 1, eta=1.0)
        ab_t, ab_prev = d.alphas_cumprod[t].item(), d.alphas_cumprod[t - 1].item()
        beta_tilde = (1 - ab_prev) / (1 - ab_t) * d.betas[t].item()
        assert sig**2 == pytest.approx(beta_tilde, rel=1e-9)
        assert d.step_coefficients(t, t - 1, eta=0.0)[2] == 0.0


def test_timesteps_leading_spacing():
    d = DDPM()
    assert d.timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert d.timesteps(100) == list(range(99, -1, -1))
    with pytest.raises(ValueError, match="1..100"):
        d.timesteps(0)


def _oracle(c, d):
    """The exact epsilon-predictor for data concentrated on the point c."""
    def net(x, t, cond):
        ab = d.alphas_cumprod[t.long()].to(x.dtype).reshape(-1, 1)
        return (x - ab.sqrt() * c) / (1 - ab).sqrt()
    return net


@pytest.mark.parametrize("sampler,steps", [("ddim", 10), ("ddpm", 100), ("ddpm", 10), ("ddim", 1)])
def test_oracle_network_recovers_the_point(sampler, steps):
    d = DDPM()
    c = torch.tensor([0.3, -0.5])
    x = d.sample(_oracle(c, d), (64, 2), sampler=sampler, steps=steps, rng=torch.Generator().manual_seed(0))
    assert torch.allclose(x, c.expand(64, 2), atol=1e-4)


def test_output_is_clipped():
    d = DDPM()
    c = torch.tensor([2.0, -3.0])
    x = d.sample(_oracle(c, d), (8, 2), sampler="ddim", steps=10)
    assert torch.allclose(x, torch.tensor([1.0, -1.0]).expand(8, 2))


def test_loss_is_zero_for_the_oracle_and_positive_otherwise():
    d = DDPM()
    c = torch.tensor([0.1, 0.2])
    x0 = c.expand(32, 2).clone()
    assert d.loss(_oracle(c, d), x0) < 1e-8
    assert d.loss(lambda x, t, cond: torch.zeros_like(x), x0) > 0.5


def test_bad_names():
    with pytest.raises(ValueError, match="ddpm, ddim"):
        DDPM().sample(lambda x, t, c: x, (2, 2), sampler="euler")
    with pytest.raises(ValueError, match="squaredcos_cap_v2"):
        DDPM(DiffusionConfig(beta_schedule="linear"))
