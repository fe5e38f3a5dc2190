"""Helpers of notebooks 04 and 05 (bikc_lite.lessons) on smoke-sized demos and policies."""

import json

import numpy as np
import pytest
import torch

from bikc_lite import lessons
from bikc_lite.config import get_preset
from bikc_lite.policies import KeyposePredictor, TrajectoryGenerator, obs_keys_for

P = get_preset("smoke")
TASK = "transfer_cube"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from bikc_lite.sim.scripted import ensure_demos

    out = tmp_path_factory.mktemp("demos") / TASK
    ensure_demos(TASK, 2, 0, out, progress=False)
    return out


@pytest.fixture(scope="module")
def held(demos):
    from bikc_lite import datasets as ds

    data = ds.make_datasets(demos, obs_keys_for("state"), P.train.val_fraction, 0, P.policy.obs_horizon,
                            P.policy.horizon, task=TASK)
    return data, lessons.heldout_sets(TASK, demos, obs_keys_for("state"), data["normalizer"], P, 0)


def test_load_or_train_trains_then_loads_and_never_overwrites_another_preset(demos, tmp_path, monkeypatch):
    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path))
    policy, report, msg = lessons.load_or_train(TASK, "cp", demos, P)
    main = tmp_path / "runs" / TASK / "cp"
    assert msg.startswith("trained") and (main / "policy.pt").is_file() and report["preset"] == "smoke"
    again, report2, msg2 = lessons.load_or_train(TASK, "cp", demos, P)
    assert msg2.startswith("loaded") and report2["generator"]["steps"] == report["generator"]["steps"]
    b = {"qpos": torch.randn(2, 2, 14), "object_poses": torch.randn(2, 2, 7)}
    g = torch.Generator().manual_seed(0)
    x1 = policy.generator.sample(b, generator=g)
    x2 = again.generator.sample(b, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(x1, x2)
    # a checkpoint of another preset in the main folder: trained beside it, the original untouched
    meta = json.loads((main / "policy.json").read_text())
    meta["preset"]["name"] = "lesson"
    (main / "policy.json").write_text(json.dumps(meta))
    before = (main / "policy.pt").read_bytes()
    assert lessons.checkpoint_preset(main) == "lesson"
    _, _, msg3 = lessons.load_or_train(TASK, "cp", demos, P)
    assert msg3.startswith("trained") and str(main.with_name("cp_smoke")) in msg3
    assert (main / "policy.pt").read_bytes() == before
    assert lessons.load_or_train(TASK, "cp", demos, P)[2].startswith("loaded")


def test_checkpoint_preset_of_a_missing_or_broken_folder(tmp_path):
    assert lessons.checkpoint_preset(tmp_path / "nothing") is None
    (tmp_path / "policy.json").write_text("{not json")
    (tmp_path / "policy.pt").write_bytes(b"")
    assert lessons.checkpoint_preset(tmp_path) is None


def test_paired_batches_attach_the_last_keypose_of_the_same_step(held):
    _, h = held
    batches = lessons.paired_batches(h["traj"], h["keypose"], 2, 8, seed=1)
    assert len(batches) == 2 and batches[0]["action"].shape == (8, P.policy.horizon, 14)
    for b in batches:
        for e, t, last in zip(b["episode"].tolist(), b["t"].tolist(), b["last_keypose"]):
            i = lessons.episode_start(h["keypose"], e) + t
            assert torch.equal(h["keypose"][i]["last_keypose"], last)
            assert h["keypose"][i]["t"] == t
    again = lessons.paired_batches(h["traj"], h["keypose"], 2, 8, seed=1)
    assert torch.equal(again[0]["action"], batches[0]["action"])  # the same windows every call


def test_predictor_trace_errors_and_attention(held):
    data, h = held
    torch.manual_seed(0)
    model = KeyposePredictor(TASK, "state", P).eval()
    tr = lessons.predictor_trace(model, h["keypose"], 0, data["normalizer"])
    T = h["episodes"][0].length
    assert tr["pred"].shape == (T, 14) and tr["attention"].shape == (T, P.policy.predictor_layers, P.policy.state_tokens + 2)
    np.testing.assert_allclose(tr["qpos"], h["episodes"][0].qpos, atol=1e-5)  # raw joints back
    per = lessons.attention_by_type([tr, tr], P.policy.state_tokens)
    assert set(per) == set(np.unique(tr["stage"]).tolist())
    for m in per.values():
        np.testing.assert_allclose(m.sum(-1), 1.0, atol=1e-5)
    base = lessons.stage_mean_targets(h["keypose"], data["normalizer"])
    err = lessons.keypose_errors_by_stage(model, h["keypose"], data["normalizer"], base)
    assert sum(e["n"] for e in err.values()) == len(h["keypose"])
    assert all(e["l2_baseline"] < 1e-5 for e in err.values())  # the stage mean of one episode is its own target
    shuf = lessons.input_shuffle_errors(model, h["keypose"], data["normalizer"], max_samples=100)
    assert set(shuf) == {"none", "qpos", "object_poses", "last_keypose"}


def test_sampling_timing_and_offline_errors(held):
    data, h = held
    torch.manual_seed(0)
    gens = {k: TrajectoryGenerator(k, TASK, "state", P).eval() for k in ("bikc", "cp", "dp")}
    batches = lessons.paired_batches(h["traj"], h["keypose"], 1, 4)
    one = lessons.window_batch(h["traj"], h["keypose"], [5])
    rows = lessons.latency_rows(gens, one["obs"], one["target_keypose"],
                                [("ct", "bikc", None), ("ddim3", "dp", 3), ("cp", "cp", None)], repeats=2,
                                batches=batches, normalizer=data["normalizer"])
    assert [r["calls"] for r in rows] == [1, 3, 1] and all(r["median_ms"] > 0 for r in rows)
    predictor = KeyposePredictor(TASK, "state", P).eval()
    for kp in ("true", "predicted"):
        r = lessons.offline_errors(gens["bikc"], batches, data["normalizer"], keypose=kp, predictor=predictor)
        assert r["mae_raw"] > 0 and set(r["mae_raw_per_stage"]) <= {0, 1, 2}
    s = lessons.sample_chunks(gens["bikc"], one, 3, seed=0)
    assert s.shape == (3, 1, P.policy.horizon, 14) and s.abs().max() <= 1
    assert torch.equal(s, lessons.sample_chunks(gens["bikc"], one, 3, seed=0))
    scale, bias = lessons.capture_film(gens["bikc"], one)
    scale2, _ = lessons.capture_film(gens["bikc"], one, target=-one["target_keypose"])
    assert scale.shape == (1, P.policy.down_dims[0]) and not torch.allclose(scale, scale2)
    sens = lessons.keypose_sensitivity(gens["bikc"], batches, data["normalizer"])
    assert sens["keypose"] > 0 and sens["noise"] > 0


def test_summaries():
    torch.manual_seed(0)
    g = TrajectoryGenerator("bikc", TASK, "state", P)
    rows = lessons.param_table(g)
    assert rows[-1][2] == lessons.count_params(g) == sum(r[2] for r in rows[:-1])
    text = lessons.unet_summary(g.unet)
    assert "FiLM layers: 12" in text and f"{lessons.count_params(g.unet):,d}" in text
    m = KeyposePredictor(TASK, "state", P)
    rows = lessons.param_table(m)
    assert rows[-1][2] == sum(r[2] for r in rows[:-1])
    assert lessons.stage_label(TASK, 0) == "stage 0 -> grasp" and lessons.stage_label(TASK, 7) == "stage 7 -> k8"
    layout = lessons.memory_layout(m, {"qpos": torch.zeros(1, 14), "object_poses": torch.zeros(1, 7)}, torch.zeros(1, 14))
    assert layout == [("observation", P.policy.state_tokens), ("joints", 1), ("last keypose", 1)]


def test_same_normalizer(held):
    from bikc_lite.datasets import Normalizer

    data, _ = held
    n = data["normalizer"]
    assert lessons.same_normalizer(n, Normalizer.from_state_dict(n.state_dict()))
    other = Normalizer.from_state_dict(n.state_dict())
    other.stats["qpos"]["max"] = other.stats["qpos"]["max"] + 1
    assert not lessons.same_normalizer(n, other)


def test_a_run_with_other_step_counts_is_not_taken_for_the_presets_own(demos, tmp_path, monkeypatch):
    from bikc_lite.train import train_policy

    monkeypatch.setenv("BIKC_LITE_DATA", str(tmp_path))
    main = tmp_path / "runs" / TASK / "cp"
    want = P.train.generator_steps + 3
    _, report = train_policy(TASK, "cp", demos, main, preset=P, steps=want, progress=False, device="cpu")
    stored = json.loads((main / "policy.json").read_text())["preset"]["train"]
    assert report["generator"]["steps"] == want and stored["generator_steps"] == want
    # the preset asks for P.train.generator_steps: the longer run is left alone, a new one trained beside it
    _, report2, msg = lessons.load_or_train(TASK, "cp", demos, P)
    assert msg.startswith("trained") and report2["generator"]["steps"] == P.train.generator_steps
    for bad in (0, -5, 2.5):
        with pytest.raises(ValueError, match="generator steps must be a positive integer"):
            train_policy(TASK, "cp", demos, tmp_path / "bad", preset=P, steps=bad, progress=False, device="cpu")
