"""Tests written against specific mutations: each one fails if the guarded line is broken.

- CT's stop-gradient on the target (``torch.no_grad`` in ``consistency.ct_loss``).
- CT's ``target_net`` argument being honoured.
- ``train.fit`` loading the EMA weights into the model it returns.
- ``Policy.select_action`` executing exactly ``predict_action_chunk()[:H_a]``, one chunk per
  ``action_horizon`` steps, with every observation in the history (LeRobot's convention).

Every test recomputes its reference independently of the code under test.
"""

from __future__ import annotations


import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.optim.optimizer import register_optimizer_step_post_hook

from bikc_lite import consistency as cm
from bikc_lite.config import ConsistencyConfig, get_preset
from bikc_lite.normalizer import Normalizer
from bikc_lite.policies import build_policy

from fakes import ScriptedPredictor


# --------------------------------------------------------------------------- consistency training

class TinyNet(nn.Module):
    """F(x_in, noise, cond) = x_in W^T + b + tanh(noise / 250) v, float64, weights from ``seed``."""

    def __init__(self, dim: int = 3, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.w = nn.Parameter(0.5 * torch.randn(dim, dim, generator=g, dtype=torch.float64))
        self.b = nn.Parameter(0.1 * torch.randn(dim, generator=g, dtype=torch.float64))
        self.v = nn.Parameter(torch.randn(dim, generator=g, dtype=torch.float64))

    def forward(self, x_in, noise, cond):
        return x_in @ self.w.T + self.b + torch.tanh(noise / 250.0)[:, None, None] * self.v


CFG = ConsistencyConfig()   # N(k) = 11 points at k = 0 of 100
K, TOTAL, SEED = 0, 100, 7


def _data():
    return torch.randn(6, 4, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)


def _hand_ct_loss(net, target_net, x, *, seed: int, detach_target: bool) -> torch.Tensor:
    """The CT loss by hand, drawing (n, z) from Generator(seed) in ct_loss's order: pair indices, then z.

    mean_b lambda_b d(f(x + s_hi z, s_hi), f^-(x + s_lo z, s_lo)), lambda = 1 / (s_hi - s_lo),
    d the pseudo-Huber distance on the per-sample vector, c = huber_c_scale sqrt(dim).
    """
    g = torch.Generator().manual_seed(seed)
    sigmas = cm.karras_sigmas(cm.curriculum_n(K, TOTAL, CFG.s0, CFG.s1), CFG.sigma_min, CFG.sigma_max, CFG.rho)
    probs = torch.full((len(sigmas) - 1,), 1.0 / (len(sigmas) - 1), dtype=torch.float64)  # 'uniform'
    idx = torch.multinomial(probs, x.shape[0], replacement=True, generator=g)
    z = torch.randn(x.shape, generator=g, dtype=x.dtype)
    lo, hi = sigmas[idx].to(x.dtype), sigmas[idx + 1].to(x.dtype)
    student = cm.denoise(net, x + hi[:, None, None] * z, hi, None, CFG)
    target = cm.denoise(target_net, x + lo[:, None, None] * z, lo, None, CFG)
    if detach_target:
        target = target.detach()
    c = CFG.huber_c_scale * math.sqrt(x[0].numel())
    dist = torch.sqrt((student - target).flatten(1).pow(2).sum(1) + c * c) - c
    return (dist / (hi - lo)).mean()


def _grads(loss, net):
    return torch.autograd.grad(loss, list(net.parameters()))


def test_ct_loss_target_is_stop_gradient():
    """Guards the ``torch.no_grad()`` around ct_loss's target: the gradient w.r.t. theta is the
    student term's alone, the target theta^- = stopgrad(theta) being a constant."""
    net, x = TinyNet(seed=0), _data()
    loss, _ = cm.ct_loss(net, x, None, K, TOTAL, CFG, rng=torch.Generator().manual_seed(SEED), target_net=None)
    got = _grads(loss, net)
    ref = _hand_ct_loss(net, net, x, seed=SEED, detach_target=True)
    assert loss.item() == pytest.approx(ref.item(), rel=1e-12)   # the hand draws are ct_loss's draws
    want = _grads(ref, net)
    through_target = _grads(_hand_ct_loss(net, net, x, seed=SEED, detach_target=False), net)
    # the target's gradient is not negligible here, so the check below can tell the two apart
    assert any(not torch.allclose(a, b, rtol=1e-3, atol=1e-8) for a, b in zip(want, through_target))
    for name, a, b in zip(("w", "b", "v"), got, want):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=lambda m: f"grad of {name}: {m}")


def test_ct_loss_uses_the_given_target_net():
    """Guards ct_loss using ``target_net`` (e.g. an EMA copy) for the target, not ``net``: a target
    net with other weights changes the loss to the hand value computed with that net's f, and
    gets no gradient."""
    net, other, x = TinyNet(seed=0), TinyNet(seed=5), _data()
    same, _ = cm.ct_loss(net, x, None, K, TOTAL, CFG, rng=torch.Generator().manual_seed(SEED))
    loss, _ = cm.ct_loss(net, x, None, K, TOTAL, CFG, rng=torch.Generator().manual_seed(SEED), target_net=other)
    assert loss.item() != pytest.approx(same.item(), rel=1e-3), "target_net did not change the loss"
    want = _hand_ct_loss(net, other, x, seed=SEED, detach_target=True)
    assert loss.item() == pytest.approx(want.item(), rel=1e-12)
    loss.backward()
    assert all(p.grad is None for p in other.parameters())
    assert all(p.grad is not None for p in net.parameters())


# --------------------------------------------------------------------------- EMA at inference

def test_fit_returns_the_ema_of_the_raw_weights():
    """Guards ``model.load_state_dict(ema.shadow.state_dict())`` at the end of train.fit: the
    returned weights are the EMA (decay_k = min(max_decay, 1 - (1 + k)^-power), k the 0-based
    step) of the raw weights after each optimizer step, not the raw last weights."""
    from bikc_lite import train

    preset = get_preset("smoke")
    tc = dataclasses.replace(preset.train, lr=0.05, warmup_steps=1, ema_power=0.75, ema_max_decay=0.9999)
    preset = preset.replace(train=tc)
    steps = 12
    g = torch.Generator().manual_seed(0)
    data = [{"x": torch.randn(3, generator=g), "y": torch.randn(2, generator=g)} for _ in range(32)]
    torch.manual_seed(0)
    model = nn.Linear(3, 2)
    raw = []
    hook = register_optimizer_step_post_hook(
        lambda opt, args, kwargs: raw.append([p.detach().clone() for p in model.parameters()]))
    try:
        r = train.fit(model, lambda m, b, s, n: F.mse_loss(m(b["x"]), b["y"]), data, [], steps=steps,
                      preset=preset, device="cpu", seed=0, name="ema_test", progress=False)
    finally:
        hook.remove()
    assert len(raw) == steps and len(r["losses"]) == steps
    ema = [w.double() for w in raw[0]]   # decay_0 = 0: the average starts at the first raw weights
    for k, ws in enumerate(raw):
        d = min(tc.ema_max_decay, 1.0 - (1.0 + k) ** -tc.ema_power)
        ema = [d * e + (1.0 - d) * w.double() for e, w in zip(ema, ws)]
    for p, e, last in zip(model.parameters(), ema, raw[-1]):
        assert (e - last.double()).abs().max() > 1e-3   # the EMA really differs from the raw last weights
        torch.testing.assert_close(p.detach().double(), e, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- online == offline chunks

def _normalizer(seed=0):
    rng = np.random.default_rng(seed)
    return Normalizer.fit({"qpos": rng.normal(size=(200, 14)), "action": rng.normal(size=(200, 14)),
                           "object_poses": rng.normal(size=(200, 7))})


def _policy(kind, norm, preset, targets):
    pol = build_policy(kind, "transfer_cube", "state", norm, preset, "cpu", 3)
    if kind == "bikc":
        pol.predictor = ScriptedPredictor(targets)
    pol.reset(seed=11)
    return pol


@pytest.mark.parametrize("kind", ["cp", "dp", "bikc"])
def test_select_action_executes_the_first_action_horizon_of_each_chunk(kind):
    """Guards Policy.select_action against executing chunk[1:], re-planning every step, replanning
    at the wrong period or keeping observations out of the history: over 2 H_a steps its actions
    equal predict_action_chunk()[:H_a] of an identical policy called at steps 0 and H_a with the
    same observations observed (BiKC with a scripted predictor, switching keypose at step H_a)."""
    preset = get_preset("smoke")
    ha = preset.policy.action_horizon
    norm = _normalizer()
    rng = np.random.default_rng(4)
    targets = [rng.uniform(-0.5, 0.5, 14), rng.uniform(-0.5, 0.5, 14)]
    obs = [{"qpos": rng.normal(size=14), "object_poses": rng.normal(size=7)} for _ in range(2 * ha)]
    # BiKC: at step H_a the joints sit on the first target, so the second chunk switches keypose
    obs[ha]["qpos"] = norm.unnormalize("qpos", np.asarray(targets[0], dtype=np.float64))

    online = _policy(kind, norm, preset, targets)
    acted = np.stack([online.select_action(o) for o in obs])

    offline = _policy(kind, norm, preset, targets)
    offline.observe(obs[0])
    first = offline.predict_action_chunk()
    for o in obs[1:ha + 1]:
        offline.observe(o)
    second = offline.predict_action_chunk()

    assert first.shape == (preset.policy.horizon, 14) and acted.shape == (2 * ha, 14)
    # the chunks are not constant along time and not alike, so a shifted or re-planned action shows
    assert not np.allclose(first[:ha], first[1:ha + 1]) and not np.allclose(first[:ha], second[:ha])
    np.testing.assert_allclose(acted[:ha], first[:ha], rtol=0, atol=1e-9, err_msg="first chunk")
    np.testing.assert_allclose(acted[ha:], second[:ha], rtol=0, atol=1e-9, err_msg="second chunk")
    if kind == "bikc":
        assert [e.step for e in online.keypose_events] == [0, ha]
        assert len(offline.keypose_events) == 2
        np.testing.assert_allclose(online.target_keypose, offline.target_keypose)
