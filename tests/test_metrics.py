"""Offline measurements (bikc_lite.metrics), lesson runs (bikc_lite.runs) and notebook glue
(bikc_lite.lessons) on smoke-sized demos and policies."""

import json

import numpy as np
import pytest
import torch

from bikc_lite import lessons, metrics, runs
from bikc_lite.config import get_preset
from bikc_lite.datasets import fixed_batches, window_batch
from bikc_lite.policies import KeyposePredictor, build_networks, obs_keys_for, obs_spec

P = get_preset("smoke")
TASK = "transfer_cube"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from bikc_lite.sim.demos import ensure_demos

    out = tmp_path_factory.mktemp("demos") / TASK
    ensure_demos(TASK, 2, 0, out, progress=False)
    return out


@pytest.fixture(scope="module")
def held(demos):
    from bikc_lite import datasets as ds

    data = ds.make_datasets(demos, obs_keys_for("state"), P.train.val_fraction, 0, P.policy.obs_horizon,
                            P.policy.horizon, task=TASK)
    return data, runs.heldout_sets(TASK, demos, obs_keys_for("state"), data["normalizer"], P, 0)


@pytest.mark.slow
def test_load_or_train_trains_then_loads_and_never_overwrites_another_preset(demos, tmp_path, monkeypatch):
    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path))
    policy, report, msg = runs.load_or_train(TASK, "cp", demos, P)
    main = tmp_path / "runs" / TASK / "cp"
    assert msg.startswith("trained") and (main / "policy.pt").is_file() and report["preset"] == "smoke"
    again, report2, msg2 = runs.load_or_train(TASK, "cp", demos, P)
    assert msg2.startswith("loaded") and report2["generator"]["steps"] == report["generator"]["steps"]
    b = {"qpos": torch.randn(2, 2, 14), "object_poses": torch.randn(2, 2, 7)}
    g = torch.Generator().manual_seed(0)
    x1 = policy.generator.sample(b, rng=g)
    x2 = again.generator.sample(b, rng=torch.Generator().manual_seed(0))
    assert torch.allclose(x1, x2)
    # a checkpoint of another preset in the main folder: trained beside it, the original untouched
    meta = json.loads((main / "policy.json").read_text())
    meta["preset"]["name"] = "lesson"
    (main / "policy.json").write_text(json.dumps(meta))
    before = (main / "policy.pt").read_bytes()
    assert runs.checkpoint_preset(main) == "lesson"
    _, _, msg3 = runs.load_or_train(TASK, "cp", demos, P)
    assert msg3.startswith("trained") and str(main.with_name("cp_smoke")) in msg3
    assert (main / "policy.pt").read_bytes() == before
    assert runs.load_or_train(TASK, "cp", demos, P)[2].startswith("loaded")


def test_checkpoint_preset_of_a_missing_or_broken_folder(tmp_path):
    assert runs.checkpoint_preset(tmp_path / "nothing") is None
    (tmp_path / "policy.json").write_text("{not json")
    (tmp_path / "policy.pt").write_bytes(b"")
    assert runs.checkpoint_preset(tmp_path) is None


def test_paired_batches_attach_the_last_keypose_of_the_same_step(held):
    _, h = held
    batches = fixed_batches(h["traj"], 2, 8, seed=1, keypose_set=h["keypose"])
    assert len(batches) == 2 and batches[0]["action"].shape == (8, P.policy.horizon, 14)
    for b in batches:
        for e, t, last in zip(b["episode"].tolist(), b["t"].tolist(), b["last_keypose"]):
            i = h["keypose"].episode_start(e) + t
            assert torch.equal(h["keypose"][i]["last_keypose"], last)
            assert h["keypose"][i]["t"] == t
    again = fixed_batches(h["traj"], 2, 8, seed=1, keypose_set=h["keypose"])
    assert torch.equal(again[0]["action"], batches[0]["action"])  # the same windows every call
    plain = fixed_batches(h["traj"], 2, 8, seed=1)  # the same windows without the pairing
    assert torch.equal(plain[1]["action"], batches[1]["action"]) and "last_keypose" not in plain[0]


def test_predictor_trace_errors_and_attention(held):
    data, h = held
    torch.manual_seed(0)
    model = KeyposePredictor(obs_spec(TASK, "state", P.policy), P.policy).eval()
    tr = metrics.predictor_trace(model, h["keypose"], 0, data["normalizer"])
    T = h["episodes"][0].length
    assert tr["pred"].shape == (T, 14) and tr["attention"].shape == (T, P.policy.predictor_layers, P.policy.state_tokens + 2)
    np.testing.assert_allclose(tr["qpos"], h["episodes"][0].qpos, atol=1e-5)  # raw joints back
    per = metrics.attention_by_type([tr, tr], P.policy.state_tokens)
    assert set(per) == set(np.unique(tr["stage"]).tolist())
    for m in per.values():
        np.testing.assert_allclose(m.sum(-1), 1.0, atol=1e-5)
    base = metrics.stage_mean_targets(h["keypose"], data["normalizer"])
    from torch.utils.data import DataLoader

    err = metrics.keypose_error_by_stage(model, DataLoader(h["keypose"], batch_size=64), data["normalizer"], base)
    assert sum(e["n"] for e in err.values()) == len(h["keypose"])
    assert all(e["l2_baseline"] < 1e-5 for e in err.values())  # the stage mean of one episode is its own target
    shuf = metrics.input_shuffle_errors(model, h["keypose"], data["normalizer"], max_samples=100)
    assert set(shuf) == {"none", "qpos", "object_poses", "last_keypose"}


class _Replay(torch.nn.Module):
    """A fake generator: returns each batch's demonstrated chunk plus ``offset`` (normalized units),
    and records the target keypose it was given."""

    def __init__(self, batches, offset: float, uses_keypose: bool):
        super().__init__()
        self.batches, self.offset, self.uses_keypose, self.seen, self.i = batches, offset, uses_keypose, [], 0

    def sample(self, obs, target_keypose=None, *, rng=None, steps=None):
        self.seen.append(target_keypose)
        b = self.batches[self.i]
        self.i += 1
        return b["action"] + self.offset


def test_action_error_against_the_closed_form(held):
    data, h = held
    norm = data["normalizer"]
    batches = fixed_batches(h["traj"], 2, 8, seed=3, keypose_set=h["keypose"])
    exact = metrics.action_error(_Replay(batches, 0.0, False), batches, norm)
    assert exact["action_mse_normalized"] == 0 and exact["action_mae_raw"] == 0
    c = 0.1
    r = metrics.action_error(_Replay(batches, c, False), batches, norm, action_horizon=4)
    center, scale = norm._params("action")
    np.testing.assert_allclose(r["action_mse_normalized"], c * c, rtol=1e-5)
    np.testing.assert_allclose(r["action_mae_raw"], np.mean(c / scale), rtol=1e-5)  # raw = normalized / s
    np.testing.assert_allclose(r["executed_action_mae_raw"], np.mean(c / scale), rtol=1e-5)
    stages = set(torch.cat([b["stage"] for b in batches]).tolist())
    assert set(r["action_mae_raw_per_stage"]) == stages
    # keypose='true' passes the batch's k_{j+1}; 'predicted' passes g_w(o_t, k_j) of the current step
    true = _Replay(batches, 0.0, True)
    metrics.action_error(true, batches, norm, keypose="true")
    assert all(torch.equal(t, b["target_keypose"]) for t, b in zip(true.seen, batches))
    torch.manual_seed(0)
    predictor = KeyposePredictor(obs_spec(TASK, "state", P.policy), P.policy).eval()
    pred = _Replay(batches, 0.0, True)
    metrics.action_error(pred, batches, norm, keypose="predicted", predictor=predictor)
    for t, b in zip(pred.seen, batches):
        want = predictor({k: v[:, -1] for k, v in b["obs"].items()}, b["last_keypose"])
        assert torch.allclose(t, want) and not torch.allclose(t, b["target_keypose"])
    cp = _Replay(batches, 0.0, False)
    metrics.action_error(cp, batches, norm, keypose="predicted")  # no keypose input: nothing predicted
    assert cp.seen == [None, None]
    with pytest.raises(ValueError, match="'true' or 'predicted'"):
        metrics.action_error(cp, batches, norm, keypose="oracle")
    assert metrics.action_error(cp, [], norm) == {}


class _Oracle(torch.nn.Module):
    """A fake predictor that answers the batch's true next keypose, or the last one."""

    def __init__(self, keyposes):
        super().__init__()
        self.keyposes = keyposes

    def forward(self, obs, last_keypose):
        return self.keyposes.pop(0) if self.keyposes else last_keypose


def test_keypose_errors_of_an_oracle_and_of_staying(held):
    data, h = held
    norm = data["normalizer"]
    batches = fixed_batches(h["keypose"], 3, 16, seed=2)
    right = metrics.keypose_error(_Oracle([b["target_keypose"] for b in batches]), batches, norm)
    assert right["keypose_mse_normalized"] == 0
    assert all(v == 0 for v in right["keypose_l2_raw_per_stage"].values())
    stay = metrics.keypose_error_by_stage(_Oracle([]), batches, norm)
    for s, e in stay.items():  # predicting k_j is exactly the "stay at the last keypose" baseline
        assert e["l2"] == pytest.approx(e["l2_last"]) and np.isnan(e["l2_baseline"])
        tgt = torch.cat([b["target_keypose"][b["stage"] == s] for b in batches]).double().numpy()
        last = torch.cat([b["last_keypose"][b["stage"] == s] for b in batches]).double().numpy()
        want = np.linalg.norm(norm.unnormalize("qpos", tgt) - norm.unnormalize("qpos", last), axis=1).mean()
        assert e["l2_last"] == pytest.approx(want) and e["n"] == len(tgt)


def test_sampling_timing_and_keypose_sensitivity(held):
    data, h = held
    torch.manual_seed(0)
    gens = {k: build_networks(k, TASK, "state", P)[0].eval() for k in ("bikc", "cp", "dp")}
    batches = fixed_batches(h["traj"], 1, 4, keypose_set=h["keypose"])
    one = window_batch(h["traj"], [5], h["keypose"])
    rows = metrics.latency_rows(gens, one["obs"], one["target_keypose"],
                                [("ct", "bikc", None), ("ddim3", "dp", 3), ("cp", "cp", None)], repeats=2,
                                batches=batches, normalizer=data["normalizer"])
    assert [r["calls"] for r in rows] == [1, 3, 1] and [r["sampler"] for r in rows] == ["ct", "ddim3", "cp"]
    want = metrics.action_error(gens["dp"], batches, data["normalizer"], steps=3)["action_mae_raw"]
    assert rows[1]["mae_raw"] == pytest.approx(want)  # the same seeded noise as a direct call
    s = metrics.sample_chunks(gens["bikc"], one, 3, seed=0)
    assert s.shape == (3, 1, P.policy.horizon, 14)
    assert torch.equal(s, metrics.sample_chunks(gens["bikc"], one, 3, seed=0))
    assert not torch.equal(s[0], s[1])  # three draws, not one repeated
    scale, bias = metrics.capture_film(gens["bikc"], one)
    scale2, _ = metrics.capture_film(gens["bikc"], one, target=-one["target_keypose"])
    assert scale.shape == (1, P.policy.down_dims[0]) and not torch.allclose(scale, scale2)
    cp = metrics.keypose_sensitivity(gens["cp"], batches, data["normalizer"])
    assert cp["keypose"] == 0 and cp["mae_true"] == cp["mae_swapped"]  # CP has no keypose input
    bikc = metrics.keypose_sensitivity(gens["bikc"], batches, data["normalizer"])
    assert bikc["keypose"] > 0


def test_summaries():
    torch.manual_seed(0)
    g = build_networks("bikc", TASK, "state", P)[0]
    rows = lessons.param_table(g)
    assert rows[-1][2] == lessons.count_params(g) == sum(r[2] for r in rows[:-1])
    text = lessons.unet_summary(g.unet)
    assert "FiLM layers: 12" in text and f"{lessons.count_params(g.unet):,d}" in text
    m = KeyposePredictor(obs_spec(TASK, "state", P.policy), P.policy)
    rows = lessons.param_table(m)
    assert rows[-1][2] == sum(r[2] for r in rows[:-1])
    assert lessons.stage_label(TASK, 0) == "stage 0 -> grasp" and lessons.stage_label(TASK, 7) == "stage 7 -> k8"
    layout = lessons.memory_layout(m, {"qpos": torch.zeros(1, 14), "object_poses": torch.zeros(1, 7)}, torch.zeros(1, 14))
    assert layout == [("observation", P.policy.state_tokens), ("joints", 1), ("last keypose", 1)]


def test_same_normalizer(held):
    from bikc_lite.normalizer import Normalizer

    data, _ = held
    n = data["normalizer"]
    assert n.same_as(Normalizer.from_state_dict(n.state_dict()))
    other = Normalizer.from_state_dict(n.state_dict())
    other.stats["qpos"]["max"] = other.stats["qpos"]["max"] + 1
    assert not n.same_as(other)


@pytest.mark.slow
def test_a_run_with_other_step_counts_is_not_taken_for_the_presets_own(demos, tmp_path, monkeypatch):
    from bikc_lite.train import train_policy

    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path))
    main = tmp_path / "runs" / TASK / "cp"
    want = P.train.generator_steps + 3
    _, report = train_policy(TASK, "cp", demos, main, preset=P, steps=want, progress=False, device="cpu")
    stored = json.loads((main / "policy.json").read_text())["preset"]["train"]
    assert report["generator"]["steps"] == want and stored["generator_steps"] == want
    # the preset asks for P.train.generator_steps: the longer run is left alone, a new one trained beside it
    _, report2, msg = runs.load_or_train(TASK, "cp", demos, P)
    assert msg.startswith("trained") and report2["generator"]["steps"] == P.train.generator_steps
    for bad in (0, -5, 2.5):
        with pytest.raises(ValueError, match="generator steps must be a positive integer"):
            train_policy(TASK, "cp", demos, tmp_path / "bad", preset=P, steps=bad, progress=False, device="cpu")


@pytest.mark.slow
def test_a_checkpoint_is_reused_under_other_evaluation_settings(demos, tmp_path, monkeypatch):
    import dataclasses

    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path))
    first, _, msg = runs.load_or_train(TASK, "cp", demos, P)
    assert msg.startswith("trained") and first.action_smoothing == P.eval.action_smoothing
    other = P.replace(eval=dataclasses.replace(P.eval, action_smoothing=3, keypose_threshold=0.3))
    again, _, msg = runs.load_or_train(TASK, "cp", demos, other)
    assert msg.startswith("loaded") and (again.action_smoothing, again.keypose_threshold) == (3, 0.3)
    retrain = P.replace(train=dataclasses.replace(P.train, lr=P.train.lr / 2))  # a training setting: not reused
    assert runs.load_or_train(TASK, "cp", demos, retrain)[2].startswith("trained")


# ----------------------------------------------------------------------------- device and observations of the lessons

def _devices(policy):
    nets = [policy.generator] + ([policy.predictor] if policy.predictor is not None else [])
    return {str(p.device) for n in nets for p in n.parameters()}


def test_lesson_policies_follow_the_lesson_device(demos, tmp_path, monkeypatch):
    """Nothing in the lessons pins the CPU: the policies load onto runs.lesson_device() (here a
    stand-in 'meta' device, as a GPU would be), training is asked to run there, and a notebook that
    feeds its own CPU batches can still ask for 'cpu'."""
    from bikc_lite import train as train_mod

    monkeypatch.setattr(runs, "lesson_device", lambda: "meta")
    shipped, _, _ = runs.get_policy(TASK, "bikc", demos, P, source="pretrained")
    assert shipped.device == "meta" and _devices(shipped) == {"meta"}
    on_cpu, _, _ = runs.get_policy(TASK, "bikc", demos, P, source="pretrained", device="cpu")
    assert on_cpu.device == "cpu" and _devices(on_cpu) == {"cpu"}
    asked = {}

    def fake_train(*args, device=None, **kwargs):
        asked["device"] = device
        raise RuntimeError("stop here")

    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path))
    monkeypatch.setattr(train_mod, "train_policy", fake_train)
    with pytest.raises(RuntimeError, match="stop here"):
        runs.load_or_train(TASK, "cp", demos, P)
    assert asked["device"] == "meta"


def test_policy_to_moves_both_networks():
    pol, _, _ = runs.get_policy(TASK, "bikc", None, P, source="pretrained", device="cpu")
    assert pol.to("meta") is pol and pol.device == "meta" and _devices(pol) == {"meta"}


def test_lesson_obs_reads_the_environment(monkeypatch):
    monkeypatch.delenv(runs.OBS_ENV, raising=False)
    assert runs.lesson_obs() == "state"
    monkeypatch.setenv(runs.OBS_ENV, "image")
    assert runs.lesson_obs() == "image"
    monkeypatch.setenv(runs.OBS_ENV, "pixels")
    with pytest.raises(ValueError, match=r"BIKC_LITE_OBS='pixels': expected one of state, image"):
        runs.lesson_obs()


def test_image_lessons_train_on_camera_demos(tmp_path, monkeypatch):
    """With image observations the lessons use demos that store the preset's camera, and the
    shipped (state) policies are not offered."""
    from bikc_lite.sim import demos as D

    asked = []
    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path))
    monkeypatch.setattr(D, "ensure_demos", lambda *a, **kw: asked.append((a, kw)))
    lesson = get_preset("lesson")
    folder = runs.lesson_demos(TASK, lesson, "image")
    h, w = lesson.demos.image_size
    assert folder == tmp_path / "demos" / f"{TASK}_{lesson.policy.camera}_{h}x{w}"
    assert asked[0][1]["camera"] == lesson.policy.camera and asked[0][1]["image_size"] == (h, w)
    assert runs.lesson_demos(TASK, lesson, "state") == tmp_path / "demos" / TASK
    assert asked[1][1]["camera"] is None
    monkeypatch.delenv(runs.SOURCE_ENV, raising=False)
    assert runs.default_source(lesson, obs_mode="state") == "pretrained"
    assert runs.default_source(lesson, obs_mode="image") == "train"
    with pytest.raises(ValueError, match="obs_mode 'rgb'"):
        runs.lesson_demos(TASK, lesson, "rgb")


def test_same_recipe_names_the_preset_a_policy_was_trained_like():
    """A run stored as 'lesson' with the reference's step count is the reference recipe (what the
    loader prints for the shipped Insertion BiKC); a step count no preset uses is none of them."""
    import dataclasses
    from bikc_lite.config import get_preset

    lesson = get_preset("lesson")
    longer = lesson.replace(train=dataclasses.replace(lesson.train, generator_steps=get_preset("reference").train.generator_steps))
    assert runs.same_recipe(lesson) == "lesson"
    assert longer.name == "lesson" and runs.same_recipe(longer) == "reference"
    assert runs.same_recipe(lesson.replace(train=dataclasses.replace(lesson.train, generator_steps=12345))) is None
    # the eval section does not change what training produces, so it does not change the recipe
    assert runs.same_recipe(lesson.replace(eval=dataclasses.replace(lesson.eval, keypose_threshold=0.3))) == "lesson"


def test_chunk_jitter_of_the_demo_and_of_a_zigzag(held):
    data, h = held
    norm = data["normalizer"]
    batches = fixed_batches(h["traj"], 2, 8, seed=3)
    same = metrics.chunk_jitter(_Replay(batches, 0.0, False), batches, norm)
    assert same["ratio"] == pytest.approx(1.0) and same["demo_rad_per_step"] > 0
    # a +-c zigzag along time on top of the demo adds about 2c/scale per step where the demo moves less

    class _Zig(_Replay):
        def sample(self, obs, target_keypose=None, *, rng=None, steps=None):
            a = super().sample(obs, target_keypose)
            sign = (-1.0) ** torch.arange(a.shape[1], dtype=a.dtype)
            return a + 0.05 * sign[None, :, None]

    zig = metrics.chunk_jitter(_Zig(batches, 0.0, False), batches, norm)
    assert zig["ratio"] > 1.5
    assert metrics.chunk_jitter(_Replay(batches, 0.0, False), [], norm) == {}


def test_noise_dependence_and_denoising_error_of_a_consistency_generator(held):
    from bikc_lite import consistency as cm
    from bikc_lite.config import ConsistencyConfig
    from bikc_lite.policies import ConsistencyObjective, build_generator

    data, h = held
    norm = data["normalizer"]
    batches = fixed_batches(h["traj"], 1, 8, seed=3)
    cfg = ConsistencyConfig(s0=10, s1=10, sigma_max=10.0)
    torch.manual_seed(0)
    gen = build_generator(obs_spec(TASK, "state", P.policy), P.policy, ConsistencyObjective(cfg), with_keypose=False)
    # a network that outputs zeros: f = c_skip x, so f(z) - f(-z) = 2 c_skip sigma_max z exactly
    for p in gen.unet.parameters():
        torch.nn.init.zeros_(p)
    nd = metrics.noise_dependence(gen, batches, norm, seed=4)
    z = torch.randn(batches[0]["action"].shape, generator=torch.Generator().manual_seed(4))
    c_skip = cm.scalings(torch.tensor(10.0), 0.5, 0.002)[0]
    f = lambda s: (c_skip * s * 10.0 * z).clamp(-1, 1).double().numpy()  # noqa: E731
    want = np.abs(norm.unnormalize("action", f(1)) - norm.unnormalize("action", f(-1))).mean()
    assert nd["antithetic_mae_raw"] == pytest.approx(want, rel=1e-5) and want > 0
    rows = metrics.denoising_error(gen, batches, norm, [0.002 * 1.0001, 0.99, 10.0])
    grid = cm.karras_sigmas(11, 0.002, 10.0, 7.0)
    assert [r["on_grid"] for r in rows] == [False, False, True]
    assert (torch.abs(grid - 0.99) > 1e-3).all()
    assert rows[0]["mae_raw"] < 1e-3 < rows[2]["mae_raw"]  # near sigma_min f is the identity
    with pytest.raises(ValueError, match="outside"):
        metrics.denoising_error(gen, batches, norm, [20.0])
    with pytest.raises(ValueError, match="consistency generator"):
        metrics.noise_dependence(_Replay(batches, 0.0, False), batches, norm)
