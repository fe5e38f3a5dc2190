"""The lessons read a shipped policy's recorded evaluation only where it answers the same question."""

import json

import numpy as np
import pytest

from bikc_lite import evaluate, pretrained, runs
from bikc_lite.config import get_preset

TASK, KIND = "transfer_cube", "bikc"


@pytest.fixture(scope="module")
def shipped():
    preset = get_preset("lesson")
    policy, _, _ = runs.get_policy(TASK, KIND, None, preset, source="pretrained", device="cpu")
    record = json.loads((pretrained.policy_dir(TASK, KIND) / "eval.json").read_text())
    return policy, evaluate.rollout_steps(TASK, preset.eval), record


def test_the_record_counts_only_for_the_same_seeds_steps_and_execution(shipped):
    policy, steps, record = shipped
    n, seed = record["episodes"], record["seed"]
    assert runs.shipped_record(TASK, KIND, policy, n, seed, steps) == record
    assert runs.shipped_record(TASK, KIND, policy, n - 1, seed, steps) is None
    assert runs.shipped_record(TASK, KIND, policy, n, seed + 1, steps) is None
    assert runs.shipped_record(TASK, KIND, policy, n, seed, steps - 1) is None
    for attr, value in (("action_smoothing", 1), ("sampling_steps", 2), ("keypose_threshold", 0.3)):
        old = getattr(policy, attr)
        setattr(policy, attr, value)
        try:
            assert runs.shipped_record(TASK, KIND, policy, n, seed, steps) is None, attr
        finally:
            setattr(policy, attr, old)
    assert runs.shipped_record(TASK, KIND, policy, n, seed, steps) == record   # restored


def test_evaluate_lesson_reads_the_rates_and_runs_the_first_seeds_again(shipped):
    policy, steps, record = shipped
    seed = record["seed"]
    rep, rolls = runs.evaluate_lesson(policy, TASK, KIND, record["episodes"], seed, steps=steps,
                                      source="pretrained", live=2, timed_episodes=1)
    assert rep["recorded"] and rep["episodes"] == record["episodes"]
    assert rep["max_reward_per_episode"] == record["max_reward_per_episode"]
    assert rep["stage_success"] == record["stage_success"] and rep["overall_success"] == record["overall_success"]
    # the live part is the same two episodes evaluate_policy runs in lockstep
    ref, ref_rolls = evaluate.evaluate_policy(policy, TASK, 2, seed, steps=steps, progress=False, batch=2)
    assert [r.seed for r in rolls] == [seed, seed + 1]
    assert rep["live"]["max_reward_per_episode"] == ref["max_reward_per_episode"]
    np.testing.assert_allclose(rolls[1].qpos, ref_rolls[1].qpos)
    assert rep["timed_episodes"] == 1 and rep["latency_ms"]["n"] > 0   # this machine's times, one robot's
    same = sum(a == b for a, b in zip(ref["max_reward_per_episode"], record["max_reward_per_episode"]))
    line = runs.describe_lesson_eval(rep)
    assert "recorded evaluation" in line and f"the same max reward as the record on {same} of 2" in line
    # from any other source every episode runs here
    mine, mine_rolls = runs.evaluate_lesson(policy, TASK, KIND, 2, seed, steps=steps, source="train")
    assert not mine["recorded"] and len(mine_rolls) == 2
    assert mine["max_reward_per_episode"] == ref["max_reward_per_episode"]
    assert runs.describe_lesson_eval(mine).startswith("2 episodes run here")
    # shipped, but no record of these 2 episodes: every episode runs here too
    other, other_rolls = runs.evaluate_lesson(policy, TASK, KIND, 2, seed, steps=steps, source="pretrained", live=1)
    assert not other["recorded"] and len(other_rolls) == 2
    assert other["max_reward_per_episode"] == ref["max_reward_per_episode"]
    with pytest.raises(ValueError, match="live must be at least 1"):
        runs.evaluate_lesson(policy, TASK, KIND, 2, seed, steps=steps, source="pretrained", live=0)


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_every_record_the_evaluation_lessons_read_matches_its_shipped_policy(task):
    # notebooks 06 and 06b read these eight records; one that stopped matching would silently run 50 episodes live
    preset = get_preset("lesson")
    steps = evaluate.rollout_steps(task, preset.eval)
    for kind in ("bikc", "cp", "dp", "act"):
        policy, _, _ = runs.get_policy(task, kind, None, preset, source="pretrained", device="cpu")
        assert runs.shipped_record(task, kind, policy, preset.eval.episodes, preset.eval.seed, steps) is not None, kind


def test_a_belt_record_counts_only_at_its_speed():
    preset = get_preset("lesson")
    policy, _, _ = runs.get_policy("conveyor", "bikc", None, preset, source="pretrained", device="cpu")
    record = json.loads((pretrained.policy_dir("conveyor", "bikc") / "eval.json").read_text())
    args = ("conveyor", "bikc", policy, record["episodes"], record["seed"], record["steps"])
    assert runs.shipped_record(*args, belt_speed=record["belt_speed"]) == record
    assert runs.shipped_record(*args, belt_speed=record["belt_speed"] + 0.05) is None
