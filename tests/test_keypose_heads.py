"""The keypose predictor's heads: the paper's MSE regressor averages two modes, the modal heads keep them.

Independent references: a two-mode target set given one and the same input (so the MSE optimum is
their mean, in closed form), k-means on separated blobs (the blob means), and the first-target
measures on targets placed by hand at a demonstrated keypose or at the two orders' mean.
"""

import dataclasses
import json

import numpy as np
import pytest
import torch

from bikc_lite.config import get_preset
from bikc_lite.policies import KeyposePredictor, obs_spec
from bikc_lite.policies.predictor import kmeans

P = get_preset("smoke")
SPEC = obs_spec("transfer_cube", "state", P.policy)
MODES = torch.stack([torch.full((14,), 0.6), torch.full((14,), -0.6)])


def _bimodal_batch(n=64):
    """One input repeated; half the targets are mode 0, half mode 1: the MSE optimum is their mean, 0."""
    torch.manual_seed(1)
    obs = {"qpos": torch.randn(1, 14).repeat(n, 1), "object_poses": torch.randn(1, SPEC.state_dim - 14).repeat(n, 1)}
    target = MODES[torch.arange(n) % 2]
    return {"obs": obs, "last_keypose": torch.zeros(n, 14), "target_keypose": target,
            "stage": torch.zeros(n, dtype=torch.long)}


def _predictor(head, **more):
    cfg = dataclasses.replace(P.policy, predictor_head=head, predictor_dim=32, **more)
    torch.manual_seed(0)
    return KeyposePredictor(SPEC, cfg, P.consistency)


class _Targets:
    """A minimal keypose set for :meth:`KeyposePredictor.prepare`: the distinct targets of the batch."""

    def __init__(self, targets):
        self.t = targets

    class _Ep:
        keyposes = np.array([0, 1, 2])

    @property
    def episodes(self):
        return [self._Ep()] * (len(self.t) // 2)

    def episode_start(self, e):
        return 2 * e

    def __getitem__(self, i):
        return {"target_keypose": self.t[i]}


def _train(p, batch, steps, lr=3e-3):
    opt = torch.optim.Adam(p.parameters(), lr=lr)
    p.train()
    for k in range(steps):
        loss = p.loss(batch, k, steps)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return p.eval()


def _draws(p, batch, n=200, sampling="sample"):
    g = torch.Generator().manual_seed(0)
    one = {k: v[:1].repeat(n, 1) for k, v in batch["obs"].items()}
    with torch.no_grad():
        return p(one, batch["last_keypose"][:1].repeat(n, 1), sampling=sampling, rng=g)


def _nearest_mode(x):
    d = torch.cdist(x, MODES)
    return d.min(1).values, d.argmin(1)


def test_mse_head_returns_the_mean_of_two_modes():
    b = _bimodal_batch()
    p = _train(_predictor("mse"), b, 300)
    with torch.no_grad():
        out = p({k: v[:1] for k, v in b["obs"].items()}, b["last_keypose"][:1])
    # the closed-form optimum of the squared error over {+0.6, -0.6}: 0, far from both modes
    assert out.abs().max() < 0.1
    assert _nearest_mode(out)[0].item() > 0.6 * MODES[0].norm().item()


@pytest.mark.parametrize("offsets", ["linear", "conditioned"])
def test_bins_head_keeps_both_modes_and_commits_to_one(offsets):
    b = _bimodal_batch()
    p = _predictor("bins", predictor_bins=2, predictor_offsets=offsets)
    p.prepare(_Targets(b["target_keypose"]), seed=0)
    _train(p, b, 300)
    out = _draws(p, b)
    dist, which = _nearest_mode(out)
    assert dist.max() < 0.05 * MODES[0].norm()  # every draw is one of the modes, none between them
    share = which.float().mean().item()
    assert 0.3 < share < 0.7  # both modes, in about the demonstrations' proportions
    # the most probable bin: one of the modes, the same one at every call (the two are near a tie here, so
    # rows of one batch may round to different bins; one row asked again may not)
    mode = torch.cat([_draws(p, b, n=1, sampling="mode") for _ in range(3)])
    assert torch.equal(mode, mode[:1].expand_as(mode)) and _nearest_mode(mode)[0].max() < 0.05 * MODES[0].norm()


@pytest.mark.slow
def test_consistency_head_keeps_both_modes():
    b = _bimodal_batch(128)
    p = _train(_predictor("consistency", predictor_head_width=64), b, 3000, lr=2e-3)
    out = _draws(p, b)
    dist, which = _nearest_mode(out)
    assert np.median(dist.numpy()) < 0.15 * MODES[0].norm()  # draws land on the modes ...
    assert 0.2 < which.float().mean().item() < 0.8  # ... on both of them


def test_kmeans_finds_separated_blobs_and_refuses_too_few_points():
    rng = np.random.default_rng(0)
    means = np.array([[0.0, 0.0], [5.0, 5.0], [-5.0, 5.0]])
    x = np.concatenate([m + 0.1 * rng.standard_normal((30, 2)) for m in means])
    c = kmeans(x, 3, seed=0)
    # each centre is the mean of one blob's points (the fixed point of Lloyd's iteration)
    blob_means = np.stack([x[30 * i:30 * (i + 1)].mean(0) for i in range(3)])
    d = np.linalg.norm(c[:, None] - blob_means[None], axis=-1)
    assert sorted(d.argmin(1).tolist()) == [0, 1, 2] and d.min(1).max() < 1e-9
    with pytest.raises(ValueError, match="predictor_bins"):
        kmeans(np.zeros((5, 2)), 2)


def test_bins_loss_is_cross_entropy_plus_the_true_bins_offset_error():
    p = _predictor("bins", predictor_bins=2, predictor_offset_weight=3.0)
    b = _bimodal_batch(8)
    p.prepare(_Targets(b["target_keypose"]), seed=0)
    h, _ = p.features(b["obs"], b["last_keypose"])
    logits, offsets = p.head.parts(h)
    lab = torch.cdist(b["target_keypose"], p.head.centers).argmin(1)
    ce = -torch.log_softmax(logits, 1)[torch.arange(8), lab].mean()
    off = ((offsets[torch.arange(8), lab] - (b["target_keypose"] - p.head.centers[lab])) ** 2).mean()
    assert torch.allclose(p.loss(b), ce + 3.0 * off, atol=1e-6)


def test_a_bad_head_name_is_refused_with_the_valid_ones():
    with pytest.raises(ValueError, match="predictor_head must be one of mse, bins, consistency"):
        dataclasses.replace(P.policy, predictor_head="gmm")


@pytest.fixture(scope="module")
def bikc_checkpoint(tmp_path_factory):
    from bikc_lite.__main__ import main as cli
    from bikc_lite.sim.demos import ensure_demos

    root = tmp_path_factory.mktemp("heads")
    ensure_demos("transfer_cube", 3, 0, root / "demos", progress=False)
    assert cli(["train", "--task", "transfer_cube", "--policy", "bikc", "--demos", str(root / "demos"),
                "--out", str(root / "ck"), "--preset", "smoke", "--no-progress"]) == 0
    return root


def test_predictor_only_keeps_the_generator_and_says_where_it_came_from(bikc_checkpoint, capsys):
    import json

    from bikc_lite.__main__ import main as cli
    from bikc_lite.policies import load_policy
    from bikc_lite.utils import file_digests

    root = bikc_checkpoint
    src, out = root / "ck", root / "bins"
    assert cli(["train", "--task", "transfer_cube", "--policy", "bikc", "--predictor-only", "--from", str(src),
                "--demos", str(root / "demos"), "--out", str(out), "--set", "policy.predictor_head=bins",
                "--set", "policy.predictor_bins=2", "--no-progress"]) == 0
    a, b = load_policy(src), load_policy(out)
    ga, gb = a.generator.state_dict(), b.generator.state_dict()
    assert ga.keys() == gb.keys() and all(torch.equal(ga[k], gb[k]) for k in ga)
    assert a.normalizer.state_dict() == b.normalizer.state_dict()
    assert b.predictor.head_kind == "bins" and b.preset.policy.predictor_bins == 2
    assert b.preset.replace(policy=a.preset.policy) == a.preset  # nothing but the predictor's fields changed
    rep = json.loads((out / "train.json").read_text())
    assert rep["generator_from"]["checkpoint"] == str(src)
    assert rep["generator_from"]["sha256"] == file_digests([src / "policy.pt"])
    assert rep["generator"] == json.loads((src / "train.json").read_text())["generator"]
    assert rep["predictor_head"]["kind"] == "bins" and sum(rep["predictor_head"]["targets_per_bin"]) > 0
    assert "keypose_l2_raw_per_stage_mode" in rep["offline"]
    capsys.readouterr()


@pytest.mark.parametrize("extra, message", [
    (["--set", "consistency.sigma_max=10"], "only the predictor's fields"),
    (["--set", "policy.horizon=8"], "only the predictor's fields"),
    (["--preset", "smoke"], "--preset does not apply"),
    (["--steps", "10"], "--steps sets generator steps"),
])
def test_predictor_only_refuses_what_would_change_the_generator(bikc_checkpoint, tmp_path, capsys, extra, message):
    from bikc_lite.__main__ import main as cli

    root = bikc_checkpoint
    rc = cli(["train", "--task", "transfer_cube", "--policy", "bikc", "--predictor-only", "--from", str(root / "ck"),
              "--demos", str(root / "demos"), "--out", str(tmp_path / "o"), "--no-progress", *extra])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_predictor_only_refuses_its_own_source_and_a_half_given_pair(bikc_checkpoint, capsys):
    from bikc_lite.__main__ import main as cli

    root = bikc_checkpoint
    before = (root / "ck" / "policy.pt").read_bytes()
    base = ["train", "--task", "transfer_cube", "--policy", "bikc", "--demos", str(root / "demos"), "--no-progress"]
    assert cli(base + ["--predictor-only", "--from", str(root / "ck"), "--out", str(root / "ck"), "--overwrite"]) == 2
    assert "is the --from checkpoint itself" in capsys.readouterr().err
    assert cli(base + ["--predictor-only", "--out", str(root / "x")]) == 2
    assert "go together" in capsys.readouterr().err
    assert (root / "ck" / "policy.pt").read_bytes() == before


def test_bins_keypose_inverts_the_softmax_cdf_and_takes_the_argmax_without_draws():
    from bikc_lite.policies.predictor import bins_keypose

    logits = torch.log(torch.tensor([[0.2, 0.5, 0.3]]))
    centers = torch.arange(3.0)[:, None].repeat(1, 14)
    offsets = torch.full((1, 3, 14), 0.25)
    # cumulative 0.2, 0.7, 1.0: u below 0.2 -> bin 0, in [0.2, 0.7) -> bin 1, from 0.7 -> bin 2
    for u, k in ((0.0, 0), (0.19, 0), (0.2, 1), (0.69, 1), (0.7, 2), (0.999, 2)):
        assert torch.allclose(bins_keypose(logits, offsets, centers, torch.tensor([u])), torch.full((1, 14), k + 0.25))
    assert torch.allclose(bins_keypose(logits, offsets, centers), torch.full((1, 14), 1.25))
    # the draws' frequencies are the softmax (a large sample, brute force)
    n = 20000
    u = torch.rand(n, generator=torch.Generator().manual_seed(0))
    ks = bins_keypose(logits.repeat(n, 1), offsets.repeat(n, 1, 1), centers, u)[:, 0] - 0.25
    freq = torch.bincount(ks.round().long(), minlength=3).float() / n
    assert torch.allclose(freq, torch.tensor([0.2, 0.5, 0.3]), atol=0.015)


class _FixedTarget(torch.nn.Module):
    """A predictor whose first target is given per seed (raw joints; the normalizer is the identity below)."""

    def __init__(self, targets):
        super().__init__()
        self.targets, self.seed = targets, None

    def forward(self, obs, last):
        return torch.tensor(np.array(self.targets[self.seed]), dtype=torch.float32)[None]


def test_first_targets_measure_distances_to_each_order_and_to_their_mean(monkeypatch):
    from bikc_lite import first_targets
    from bikc_lite.normalizer import Normalizer
    from bikc_lite.aloha import task_spec
    from bikc_lite.policies import build_policy

    d = task_spec("insertion").state_dim - 14
    ident = Normalizer({"qpos": {"min": -np.ones(14), "max": np.ones(14)},
                        "action": {"min": -np.ones(14), "max": np.ones(14)},
                        "object_poses": {"min": -np.ones(d), "max": np.ones(d)}})
    pol = build_policy("bikc", "insertion", "state", ident, P)
    seeds = (2000, 2001)
    refs = {s: first_targets.order_keyposes("insertion", s) for s in seeds}
    # brute-force references: seed 2000 answers order A's keypose itself, seed 2001 the two orders' mean
    fixed = _FixedTarget({2000: refs[2000]["A"], 2001: (refs[2001]["A"] + refs[2001]["B"]) / 2})
    pol.predictor = fixed
    real_reset = pol.reset

    def reset(seed=None):
        fixed.seed = seed
        real_reset(seed)
    monkeypatch.setattr(pol, "reset", reset)
    rep = first_targets.first_target_report(pol, "insertion", seeds)
    a, m = rep["per_seed"]
    arms = list(range(6)) + list(range(7, 13))
    apart = np.linalg.norm(refs[2000]["A"][arms] - refs[2000]["B"][arms])
    assert a["nearest"] == pytest.approx(0, abs=1e-5) and a["order"] == "A" and a["hit"] and not a["closer_to_mean"]
    assert a["to_mean"] == pytest.approx(apart / 2, rel=1e-5) and a["orders_apart"] == pytest.approx(apart, rel=1e-5)
    half = np.linalg.norm(refs[2001]["A"][arms] - refs[2001]["B"][arms]) / 2
    assert m["to_mean"] == pytest.approx(0, abs=1e-5) and m["nearest"] == pytest.approx(half, rel=1e-5)
    assert m["closer_to_mean"] and not m["hit"]
    s = rep["summary"]
    assert s["closer_to_mean"] == 0.5 and s["hit_rate"] == 0.5 and s["first_order_A"] + s["first_order_B"] == 2


def test_train_json_measures_first_targets_only_on_held_out_episodes_of_two_orders():
    from types import SimpleNamespace

    from bikc_lite.normalizer import Normalizer
    from bikc_lite.aloha import task_spec
    from bikc_lite.policies import build_policy
    from bikc_lite.train_keypose import heldout_first_targets

    d = task_spec("insertion").state_dim - 14
    ident = Normalizer({"qpos": {"min": -np.ones(14), "max": np.ones(14)},
                        "action": {"min": -np.ones(14), "max": np.ones(14)},
                        "object_poses": {"min": -np.ones(d), "max": np.ones(d)}})
    pol = build_policy("bikc", "insertion", "state", ident, P)
    ep = lambda seed, order: SimpleNamespace(attrs={"seed": seed, "order": order})  # noqa: E731
    one_order = SimpleNamespace(episodes=[ep(3, "A"), ep(5, "A")])
    assert heldout_first_targets(pol, one_order) is None
    rep = heldout_first_targets(pol, SimpleNamespace(episodes=[ep(3, "A"), ep(4, "B")]), samples=2)
    assert rep["seeds"] == [3, 4] and rep["samples_per_seed"] == 2 and 0 <= rep["hit_rate"] <= 1


def test_the_two_order_head_table_in_results_md_is_the_scripts_rendering_of_its_json(tmp_path):
    """docs/results.md quotes bench/two_order_heads.py's tables; with the reports gone (an empty --evals) the
    committed JSON stands in for them and renders the same markdown, row for row."""
    import importlib.util
    import io
    from contextlib import redirect_stdout
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("two_order_heads", root / "bench" / "two_order_heads.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = io.StringIO()
    with redirect_stdout(out):
        assert mod.main(["--evals", str(tmp_path), "--keep", str(root / "docs" / "two_order_heads.json"),
                         "--markdown"]) == 0
    results = (root / "docs" / "results.md").read_text()
    for part in out.getvalue().strip().split("\n\n"):
        assert part in results, part[:120]
    table = json.loads((root / "docs" / "two_order_heads.json").read_text())
    for r in table["pooled"]:   # a pooled row is the sum of its rows
        if not r.get("missing"):
            rows = {x["reports"]: x for x in table["rows"]}
            assert r["successes"] == sum(rows[n]["successes"] for n in r["rows"])


def test_a_bins_head_trained_without_its_centres_says_what_to_call():
    p = _predictor("bins", predictor_bins=2)
    with pytest.raises(RuntimeError, match="prepare"):
        p.loss(_bimodal_batch(4))
