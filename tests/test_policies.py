"""Policy networks, the policy interface and checkpoints."""

import dataclasses

import numpy as np
import pytest
import torch

from bikc_lite.config import get_preset
from bikc_lite.normalizer import Normalizer
from bikc_lite.nets import ConditionalUnet1D, FiLM, sine_position_2d
from bikc_lite.policies import (KeyposePredictor, build_networks, obs_spec, build_policy, load_policy,
                                obs_keys_for)
from bikc_lite.aloha import task_spec
from fakes import ScriptedPredictor

P = get_preset("smoke")
H, HO = P.policy.horizon, P.policy.obs_horizon


def _obs(task, mode, b, history=True, size=(48, 64)):
    lead = (b, HO) if history else (b,)
    o = {"qpos": torch.randn(*lead, 14)}
    if mode == "state":
        o["object_poses"] = torch.randn(*lead, task_spec(task).state_dim - 14)
    else:
        o["images/top"] = torch.rand(*lead, 3, *size)
    return o


def _normalizer(task):
    d = task_spec(task).state_dim - 14
    return Normalizer({"qpos": {"min": -np.ones(14), "max": np.ones(14)},
                       "action": {"min": -np.ones(14), "max": np.ones(14)},
                       "object_poses": {"min": -np.ones(d), "max": np.ones(d)}})


@pytest.mark.parametrize("mode", ["state", "image"])
@pytest.mark.parametrize("kind", ["bikc", "cp", "dp"])
def test_generator_loss_reaches_every_parameter_and_samples_chunks(kind, mode):
    g = build_networks(kind, "insertion", mode, P)[0]
    b = {"obs": _obs("insertion", mode, 3, size=(60, 80)), "action": torch.rand(3, H, 14) * 2 - 1,
         "target_keypose": torch.randn(3, 14)}
    loss, info = g.loss(b, 0, 10)
    assert loss.dim() == 0 and torch.isfinite(loss) and isinstance(info, dict)
    loss.backward()  # every part is wired into the loss: encoder, keypose MLP (BiKC only), UNet
    dead = [n for n, p in g.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, f"parameters without gradient: {dead[:5]}"
    assert g.uses_keypose == (kind == "bikc")
    x = g.sample(b["obs"], b["target_keypose"])
    assert x.shape == (3, H, 14)


@pytest.mark.parametrize("mode", ["state", "image"])
def test_predictor_shapes_and_attention(mode):
    p = KeyposePredictor(obs_spec("transfer_cube", mode, P.policy), P.policy)
    out, w = p(_obs("transfer_cube", mode, 4, history=False), torch.randn(4, 14), return_attention=True)
    assert out.shape == (4, 14)
    assert w.shape[:2] == (4, P.policy.predictor_layers)
    assert torch.allclose(w.sum(-1), torch.ones_like(w.sum(-1)), atol=1e-5)  # a distribution over memory


def test_film_is_scale_and_bias():
    f = FiLM(3, 2)
    with torch.no_grad():
        f.proj[1].weight.zero_()
        f.proj[1].bias.copy_(torch.tensor([2.0, 3.0, 0.5, -1.0]))  # scales (2, 3), biases (0.5, -1)
    x = torch.randn(5, 2, 7)
    y = f(x, torch.randn(5, 3))
    assert torch.allclose(y[:, 0], 2 * x[:, 0] + 0.5) and torch.allclose(y[:, 1], 3 * x[:, 1] - 1)


def test_unet_rejects_bad_horizon():
    u = ConditionalUnet1D(14, 4, (8, 16, 32))
    with pytest.raises(ValueError, match="divisible"):
        u(torch.randn(2, 10, 14), torch.zeros(2), torch.zeros(2, 4))


def test_sine_position_2d_distinguishes_cells():
    e = sine_position_2d(3, 4, 16)
    assert e.shape == (12, 16)
    assert torch.cdist(e, e).add(torch.eye(12) * 10).min() > 1e-3  # all positions differ


def test_keypose_input_changes_the_generator_output():
    torch.manual_seed(0)
    g = build_networks("bikc", "transfer_cube", "state", P)[0].eval()
    obs = _obs("transfer_cube", "state", 1)
    a = g.sample(obs, torch.zeros(1, 14), rng=torch.Generator().manual_seed(1))
    b = g.sample(obs, torch.ones(1, 14), rng=torch.Generator().manual_seed(1))
    c = g.sample(obs, torch.zeros(1, 14), rng=torch.Generator().manual_seed(1))
    assert torch.equal(a, c) and (a - b).abs().max() > 1e-4
    cp = build_networks("cp", "transfer_cube", "state", P)[0]
    assert cp.keypose_mlp is None and not cp.uses_keypose  # CP has no keypose input at all
    assert not any(n.startswith("keypose_mlp") for n, _ in cp.named_parameters())
    assert torch.equal(cp.sample(obs, torch.zeros(1, 14), rng=torch.Generator().manual_seed(1)),
                       cp.sample(obs, torch.ones(1, 14), rng=torch.Generator().manual_seed(1)))


@pytest.mark.parametrize("kind,steps", [("bikc", None), ("cp", None), ("dp", None), ("dp", 4)])
def test_network_calls_per_chunk(kind, steps):
    g = build_networks(kind, "transfer_cube", "state", P)[0].eval()
    g.calls = 0
    g.sample(_obs("transfer_cube", "state", 1), torch.zeros(1, 14), steps=steps)
    expected = 1 if kind != "dp" else (steps or P.diffusion.eval_steps)
    assert g.calls == expected


def _overfit(model, loss_fn, steps=150, lr=3e-3):
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    first = None
    for i in range(steps):
        loss = loss_fn(model, i, steps)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return first, loss.item()


def test_predictor_overfits_a_tiny_batch():
    torch.manual_seed(0)
    p = KeyposePredictor(obs_spec("transfer_cube", "state", P.policy), P.policy)
    b = {"obs": _obs("transfer_cube", "state", 8, history=False), "last_keypose": torch.randn(8, 14),
         "target_keypose": torch.rand(8, 14) * 2 - 1}
    first, last = _overfit(p, lambda m, i, n: m.loss(b), 200)
    assert last < 0.05 * first


def _tiny_traj_batch():
    obs = _obs("transfer_cube", "state", 2)
    target = torch.stack([torch.full((H, 14), 0.5), torch.full((H, 14), -0.5)])
    rep = lambda v: v.repeat(16, *([1] * (v.dim() - 1)))  # noqa: E731  (average over noise draws)
    return obs, target, {"obs": {k: rep(v) for k, v in obs.items()}, "action": rep(target)}


@pytest.mark.slow
def test_ct_generator_learns_a_tiny_batch():
    # One-step samples of a CT generator trained on 2 fixed chunks land near their chunk.
    torch.manual_seed(0)
    g = build_networks("cp", "transfer_cube", "state", P)[0]
    obs, target, b = _tiny_traj_batch()
    before = (g.eval().sample(obs) - target).abs().mean().item()
    _overfit(g.train(), lambda m, i, n: m.loss(b, i, n)[0], 300, lr=3e-3)
    after = (g.eval().sample(obs) - target).abs().mean().item()
    assert after < 0.2 < before, (before, after)


@pytest.mark.slow
def test_dp_generator_overfits_a_tiny_batch():
    # The epsilon-prediction loss on a fixed set of chunks falls far below its start (~1).
    torch.manual_seed(0)
    g = build_networks("dp", "transfer_cube", "state", P)[0]
    _, _, b = _tiny_traj_batch()
    first, _ = _overfit(g, lambda m, i, n: m.loss(b, i, n)[0], 300, lr=1e-2)
    torch.manual_seed(1)
    after = np.mean([g.loss(b, 0, 1)[0].item() for _ in range(5)])
    assert after < 0.2 * first, (first, after)


def test_save_load_round_trip_and_mismatch_errors(tmp_path):
    pol = build_policy("bikc", "transfer_cube", "state", _normalizer("transfer_cube"), P, "cpu")
    pol.save(tmp_path / "ck")
    again = load_policy(tmp_path / "ck")
    obs = {"qpos": np.zeros(14), "object_poses": np.zeros(7)}
    pol.reset(3)
    again.reset(3)
    assert np.array_equal(pol.predict_action_chunk(obs), again.predict_action_chunk(obs))
    assert np.array_equal(pol.target_keypose, again.target_keypose)
    with pytest.raises(ValueError, match="task 'transfer_cube'.*'insertion'"):
        load_policy(tmp_path / "ck", task="insertion")
    with pytest.raises(ValueError, match="observation mode 'state'.*'image'"):
        load_policy(tmp_path / "ck", obs_mode="image")
    import json
    meta = json.loads((tmp_path / "ck" / "policy.json").read_text())
    meta["format"] = 99
    (tmp_path / "ck" / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format 99"):
        load_policy(tmp_path / "ck")
    with pytest.raises(FileNotFoundError, match="not a policy checkpoint"):
        load_policy(tmp_path)


def test_online_keypose_update_rule():
    pol = build_policy("bikc", "transfer_cube", "state", _normalizer("transfer_cube"), P, "cpu")
    targets = [np.full(14, 0.5), np.full(14, -0.5), np.zeros(14)]
    pol.predictor = ScriptedPredictor(targets)
    pol.reset()
    eps = P.eval.keypose_threshold
    far = {"qpos": np.zeros(14), "object_poses": np.zeros(7)}
    pol.predict_action_chunk(far)  # reset: last = q, first target predicted
    assert np.allclose(pol.last_keypose, 0) and np.allclose(pol.target_keypose, 0.5)
    pol.predict_action_chunk(far)  # ||q - target|| = 0.5 sqrt(14) > eps: keep the target
    assert pol.predictor.calls == 1
    near = {"qpos": np.full(14, 0.5) + eps / 20, "object_poses": np.zeros(7)}  # deviation eps*sqrt(14)/20 < eps
    pol.predict_action_chunk(near)
    assert pol.predictor.calls == 2 and np.allclose(pol.last_keypose, 0.5) and np.allclose(pol.target_keypose, -0.5)
    assert pol.keypose_events[1].deviation == pytest.approx(eps * np.sqrt(14) / 20, rel=1e-5)


def test_first_target_threshold_applies_to_the_first_target_only():
    """With first_keypose_threshold = 0.4 and epsilon = 0.15: a deviation of 0.3 from the first
    target switches (0.3 < 0.4); the same 0.3 from the second target does not (0.3 > 0.15)."""
    pol = build_policy("bikc", "transfer_cube", "state", _normalizer("transfer_cube"), P, "cpu")
    targets = [np.full(14, 0.5), np.full(14, -0.5), np.zeros(14)]
    pol.predictor = ScriptedPredictor(targets)
    pol.keypose_threshold, pol.first_keypose_threshold = 0.15, 0.4
    pol.reset()
    off = 0.3 / np.sqrt(14)   # a deviation of exactly 0.3 in the 14-D norm
    pol.predict_action_chunk({"qpos": np.zeros(14), "object_poses": np.zeros(7)})
    assert pol.threshold_now() == 0.4
    pol.predict_action_chunk({"qpos": np.full(14, 0.5 + off), "object_poses": np.zeros(7)})
    assert pol.predictor.calls == 2 and np.allclose(pol.target_keypose, -0.5) and pol.threshold_now() == 0.15
    pol.predict_action_chunk({"qpos": np.full(14, -0.5 + off), "object_poses": np.zeros(7)})
    assert pol.predictor.calls == 2   # 0.3 > 0.15 from the second target: kept
    # unset, every target uses epsilon: the same 0.3 from the first target does not switch
    pol.first_keypose_threshold, pol.predictor = None, ScriptedPredictor(targets)
    pol.reset()
    pol.predict_action_chunk({"qpos": np.zeros(14), "object_poses": np.zeros(7)})
    pol.predict_action_chunk({"qpos": np.full(14, 0.5 + off), "object_poses": np.zeros(7)})
    assert pol.predictor.calls == 1 and np.allclose(pol.target_keypose, 0.5) and pol.threshold_now() == 0.15
    with pytest.raises(ValueError, match="first_keypose_threshold must be > 0"):
        build_policy("bikc", "transfer_cube", "state", _normalizer("transfer_cube"),
                     P.replace(eval=dataclasses.replace(P.eval, first_keypose_threshold=-1.0)), "cpu")


def test_select_action_executes_action_horizon_per_chunk():
    pol = build_policy("cp", "transfer_cube", "state", _normalizer("transfer_cube"), P, "cpu")
    pol.reset()
    obs = {"qpos": np.zeros(14), "object_poses": np.zeros(7)}
    for _ in range(3 * P.policy.action_horizon):
        assert pol.select_action(obs).shape == (14,)
    assert len(pol.latencies_ms) == 3


def test_obs_keys_and_bad_names():
    assert obs_keys_for("state") == ("qpos", "object_poses")
    assert obs_keys_for("image", "angle") == ("qpos", "images/angle")
    with pytest.raises(ValueError, match="state, image"):
        obs_keys_for("depth")
    with pytest.raises(ValueError, match="bikc, cp, dp, act"):
        build_policy("vla", "transfer_cube", "state", _normalizer("transfer_cube"), P)


def test_chunk_smoothing_is_a_centered_moving_average_with_repeated_edges():
    from bikc_lite.policies import smooth_chunk

    rng = np.random.default_rng(0)
    a = rng.normal(size=(16, 14))
    for w in (1, 3, 9):
        h = w // 2
        want = np.stack([np.mean([a[min(max(s, 0), 15)] for s in range(t - h, t + h + 1)], axis=0)
                         for t in range(16)])
        np.testing.assert_allclose(smooth_chunk(a, w), want, atol=1e-12)
    line = np.outer(np.arange(16.0), np.ones(14))
    np.testing.assert_allclose(smooth_chunk(line, 5)[2:-2], line[2:-2])  # a straight line keeps its inner points
    for bad in (0, 2, -3, 1.5, True):
        with pytest.raises(ValueError, match="odd number of steps"):
            smooth_chunk(a, bad)


def test_a_smoothing_policy_executes_the_smoothed_chunk():
    from bikc_lite.policies import smooth_chunk

    obs = {"qpos": np.linspace(-0.5, 0.5, 14), "object_poses": np.full(7, 0.2)}
    raw = build_policy("cp", "transfer_cube", "state", _normalizer("transfer_cube"), P, "cpu", seed=4)
    smooth = build_policy("cp", "transfer_cube", "state", _normalizer("transfer_cube"), P, "cpu", seed=4)
    smooth.action_smoothing = 5
    raw.reset(2)
    smooth.reset(2)
    chunk = raw.predict_action_chunk(obs)
    np.testing.assert_allclose(smooth.predict_action_chunk(obs), smooth_chunk(chunk, 5))
    assert not np.allclose(smooth_chunk(chunk, 5), chunk)
    assert P.eval.action_smoothing == 1  # the paper's rule unless asked for


def test_arrival_test_on_the_arms_ignores_the_grippers():
    # a target that differs from q only in the two grippers: 'all' never arrives, 'arms' arrives at once
    import torch

    from bikc_lite.policies import check_keypose_joints

    pol = build_policy("bikc", "transfer_cube", "state", _normalizer("transfer_cube"), P, "cpu")
    q = np.zeros(14)
    far_grippers = q.copy()
    far_grippers[[6, 13]] = 1.0   # ||q - k|| = sqrt(2) over all joints, 0 over the arms
    obs = {"qpos": q, "object_poses": np.zeros(7)}

    class Fixed(torch.nn.Module):
        def forward(self, o, last):
            return torch.as_tensor(pol.normalizer.normalize("qpos", far_grippers), dtype=torch.float32)[None]

    for joints, switches in (("all", 1), ("arms", 3)):
        pol.predictor, pol.keypose_joints = Fixed(), joints
        pol.reset()
        for _ in range(3):
            pol.predict_action_chunk(obs)
        assert len(pol.keypose_events) == switches, joints
    with pytest.raises(ValueError, match="all, arms"):
        check_keypose_joints("wrists")
