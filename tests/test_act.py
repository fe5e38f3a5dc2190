"""ACT: temporal ensembling by hand, the KL term against torch's closed form, a fit probe, save/load."""

import math

import numpy as np
import pytest
import torch

from bikc_lite.__main__ import main as cli
from bikc_lite.config import get_preset
from bikc_lite.normalizer import Normalizer
from bikc_lite.policies import Policy, build_policy, load_policy
from bikc_lite.policies.act import ACTModel, ensemble_actions, kl_to_standard_normal
from bikc_lite.policies.encoders import obs_spec
from bikc_lite.sim import make_task
from bikc_lite.sim.demos import ensure_demos


def test_ensemble_weights_favour_the_oldest_prediction():
    preds = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])
    w = [1.0, math.exp(-0.01), math.exp(-0.02)]
    want = [(1 * w[0] + 2 * w[1] + 3 * w[2]) / sum(w), (10 * w[0] + 20 * w[1] + 30 * w[2]) / sum(w)]
    assert np.allclose(ensemble_actions(preds, 0.01), want)
    assert np.allclose(ensemble_actions(preds, 0.0), [2.0, 20.0])  # m = 0: the plain mean
    assert ensemble_actions(preds, 50.0)[0] == pytest.approx(1.0)  # large m: the oldest alone
    with pytest.raises(ValueError, match="predictions"):
        ensemble_actions(np.zeros((0, 14)), 0.01)


class _Counting(torch.nn.Module):
    """A stand-in ACT: the chunk made at step s predicts 10 s + i for step s + i (every joint)."""

    uses_keypose = False

    def __init__(self, spec, k):
        super().__init__()
        self.spec, self.horizon, self.open_loop_steps, self.calls = spec, k, k, 0
        self.w = torch.nn.Parameter(torch.zeros(1))

    def sample(self, obs, target_keypose=None, *, rng=None, steps=None):
        s = self.calls
        self.calls += 1
        return (10.0 * s + torch.arange(self.horizon, dtype=torch.float32))[None, :, None].expand(1, -1, 14) / 100


def _counting_policy(ensemble, k=4, m=0.01):
    preset = get_preset("smoke")
    preset = preset.replace(eval=preset.eval.__class__(**{**preset.eval.__dict__, "ensemble_m": m}))
    spec = obs_spec("transfer_cube", "state", preset.policy)
    ident = {"min": -np.ones(14), "max": np.ones(14)}  # the identity map
    norm = Normalizer({"action": ident, "qpos": ident,
                       "object_poses": {"min": -np.ones(spec.state_dim - 14), "max": np.ones(spec.state_dim - 14)}})
    return Policy("act", "transfer_cube", "state", preset, _Counting(spec, k), norm, temporal_ensemble=ensemble,
                  action_smoothing=1)


def test_policy_ensembles_every_chunk_covering_the_step():
    k, m = 4, 0.01
    pol = _counting_policy(True, k, m)
    task = make_task("transfer_cube")
    obs = task.reset(3)
    got = [pol.select_action(obs)[0] * 100 for _ in range(7)]
    for t, g in enumerate(got):
        # by hand: chunks s = max(0, t-k+1)..t (oldest first) predict 10 s + (t - s) for step t
        starts = list(range(max(0, t - k + 1), t + 1))
        w = [math.exp(-m * i) for i in range(len(starts))]
        want = sum(wi * (10 * s + (t - s)) for wi, s in zip(w, starts)) / sum(w)
        assert g == pytest.approx(want), t
    assert pol.generator.calls == 7  # one query per step


def test_without_ensembling_each_chunk_runs_open_loop():
    pol = _counting_policy(False, k=4)
    task = make_task("transfer_cube")
    obs = task.reset(3)
    got = [round(pol.select_action(obs)[0] * 100, 6) for _ in range(9)]
    assert got == [0, 1, 2, 3, 10, 11, 12, 13, 20] and pol.generator.calls == 3


def test_kl_matches_torch_closed_form():
    torch.manual_seed(0)
    mu, logvar = torch.randn(5, 8), torch.randn(5, 8)
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mu, (0.5 * logvar).exp()),
                                            torch.distributions.Normal(0.0, 1.0)).sum(-1)
    assert torch.allclose(kl_to_standard_normal(mu, logvar), ref, atol=1e-5)
    assert torch.allclose(kl_to_standard_normal(torch.zeros(2, 3), torch.zeros(2, 3)), torch.zeros(2))


@pytest.mark.slow
def test_act_fits_a_small_deterministic_task_in_seconds():
    # chunk i = qpos * (i + 1) / k: a function of the joints alone; the decoder must learn it through z = 0
    torch.manual_seed(0)
    preset = get_preset("smoke")
    spec = obs_spec("transfer_cube", "state", preset.policy)
    model = ACTModel(spec, preset.policy, preset.act)
    k = preset.act.chunk_size
    qpos = torch.rand(64, 1, 14) * 1.6 - 0.8
    batch = {"obs": {"qpos": qpos, "object_poses": torch.zeros(64, 1, spec.state_dim - 14)},
             "action": qpos * (torch.arange(1, k + 1, dtype=torch.float32) / k)[None, :, None],
             "action_is_pad": torch.zeros(64, k, dtype=torch.bool)}
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    first = None
    for step in range(400):
        loss, info = model.loss(batch)
        first = info["l1"] if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    err = (model.sample(batch["obs"]) - batch["action"]).abs().mean().item()
    base = (batch["action"] - batch["action"].mean(0, keepdim=True)).abs().mean().item()
    assert err < 0.25 * base, (err, base, first)


def test_padded_actions_do_not_count():
    torch.manual_seed(1)
    preset = get_preset("smoke")
    spec = obs_spec("transfer_cube", "state", preset.policy)
    model = ACTModel(spec, preset.policy, preset.act).eval()
    k = preset.act.chunk_size
    obs = {"qpos": torch.zeros(2, 1, 14), "object_poses": torch.zeros(2, 1, spec.state_dim - 14)}
    a = torch.zeros(2, k, 14)
    pad = torch.zeros(2, k, dtype=torch.bool)
    pad[:, k // 2:] = True
    b = {"obs": obs, "action": a, "action_is_pad": pad}
    l_a = model.loss(b, rng=torch.Generator().manual_seed(0))[1]["l1"]
    a2 = a.clone()
    a2[:, k // 2:] = 5.0  # changing only padded steps leaves the reconstruction term alone
    l_b = model.loss({**b, "action": a2}, rng=torch.Generator().manual_seed(0))[1]["l1"]
    assert l_a == pytest.approx(l_b, rel=1e-6)


def test_act_trains_saves_loads_and_evaluates(tmp_path, capsys):
    demos = ensure_demos("transfer_cube", 2, 21, tmp_path / "demos", progress=False)[0].parent
    out = tmp_path / "act"
    assert cli(["train", "--task", "transfer_cube", "--policy", "act", "--demos", str(demos), "--out", str(out),
                "--preset", "smoke", "--no-progress"]) == 0
    capsys.readouterr()
    pol = load_policy(out)
    assert pol.kind == "act" and pol.ensembling
    fresh = build_policy("act", "transfer_cube", "state", pol.normalizer, pol.preset, "cpu")
    assert not all(torch.equal(a, b) for a, b in zip(fresh.generator.parameters(), pol.generator.parameters()))
    obs = make_task("transfer_cube").reset(2000)
    again = load_policy(out)
    assert np.array_equal(pol.predict_action_chunk(obs), again.predict_action_chunk(obs))
    assert pol.predict_action_chunk(obs).shape == (pol.preset.act.chunk_size, 14)
    js = tmp_path / "e.json"
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(out), "--episodes", "1", "--steps", "12",
                "--json", str(js), "--no-progress"]) == 0
    import json

    rep = json.loads(js.read_text())
    assert rep["policy"] == "act" and rep["temporal_ensemble"] is True and rep["chunks_per_episode"] == 12
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(out), "--episodes", "1", "--steps", "12",
                "--json", str(js), "--no-progress", "--overwrite", "--no-ensemble"]) == 0
    rep = json.loads(js.read_text())
    k = pol.preset.act.chunk_size
    assert rep["temporal_ensemble"] is False and rep["chunks_per_episode"] == -(-12 // k)


def test_act_in_the_image_mode_trains_a_step_and_acts():
    # image tokens: ResNet cells with 2-D sine positions, no learned state-token positions
    torch.manual_seed(2)
    preset = get_preset("smoke")
    spec = obs_spec("insertion", "image", preset.policy)
    model = ACTModel(spec, preset.policy, preset.act)
    h, w = preset.policy.image_size
    k = preset.act.chunk_size
    batch = {"obs": {"qpos": torch.rand(3, 2, 14), spec.image_key: torch.rand(3, 2, 3, h, w)},
             "action": torch.rand(3, k, 14) * 2 - 1, "action_is_pad": torch.zeros(3, k, dtype=torch.bool)}
    loss, info = model.loss(batch)
    loss.backward()
    # the loss is the L1 term plus beta times the KL term it reports (not, e.g., the KL alone)
    assert abs(loss.item() - (info["l1"] + preset.act.kl_weight * info["kl"])) < 1e-5 * max(1.0, loss.item())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.trunk.parameters())
    out = model.eval().sample(batch["obs"])
    # sampling is the decoder at z = 0 from the current (last) observation, clamped
    cur = {key: v[:, -1] for key, v in batch["obs"].items()}
    with torch.no_grad():
        ref = model(cur, torch.zeros(3, preset.act.latent_dim)).clamp(-1, 1)
    assert out.shape == (3, k, 14) and torch.allclose(out, ref)
    assert model.token_pos.shape[1] == 2
