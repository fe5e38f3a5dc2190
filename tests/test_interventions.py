"""Keypose interventions in closed loop (eval --keypose, --keypose-noise)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bikc_lite.__main__ import main as cli
from bikc_lite.aloha import ARM_JOINTS
from bikc_lite.interventions import KeyposeIntervention, demonstrated_keyposes


@pytest.fixture(scope="module")
def bikc(tmp_path_factory):
    """A smoke BiKC of Transfer (its targets are poor, which is fine: only where they come from is tested)."""
    from bikc_lite.config import get_preset
    from bikc_lite.sim.demos import ensure_demos
    from bikc_lite.train import train_policy

    root = tmp_path_factory.mktemp("iv")
    ensure_demos("transfer_cube", 2, 0, root / "demos", progress=False)
    train_policy("transfer_cube", "bikc", root / "demos", root / "bikc", preset=get_preset("smoke"), progress=False)
    return root / "bikc"


def _run(folder, intervention, seed=1000, steps=120):
    from bikc_lite.evaluate import rollout
    from bikc_lite.policies import load_policy
    from bikc_lite.sim import make_task

    pol = load_policy(folder)
    pol.keypose_threshold = 5.0  # a loose arrival test: a switch at (nearly) every chunk
    pol.keypose_intervention = intervention
    return rollout(pol, make_task("transfer_cube"), seed, steps)


def test_oracle_targets_are_the_demonstrators_keyposes_in_order(bikc):
    want = demonstrated_keyposes("transfer_cube", 1000)
    assert 2 <= len(want) <= 6  # a scripted Transfer demo: grasp, hand-over, end
    r = _run(bikc, KeyposeIntervention("oracle"))
    got = np.stack([t for _, t, _ in r.targets])
    assert len(got) > len(want)  # the loose test runs past the last keypose, which is then repeated
    np.testing.assert_allclose(got[:len(want)], want)
    np.testing.assert_allclose(got[len(want):], np.repeat(want[-1:], len(got) - len(want), axis=0))


def test_frozen_keeps_the_first_prediction_and_zero_noise_changes_nothing(bikc):
    free = _run(bikc, None)
    assert len(free.targets) > 1
    frozen = _run(bikc, KeyposeIntervention("frozen"))
    assert len(frozen.targets) == 1
    np.testing.assert_array_equal(frozen.targets[0][1], free.targets[0][1])  # the same first prediction
    same = _run(bikc, KeyposeIntervention("predicted", 0.0))
    np.testing.assert_array_equal(same.qpos, free.qpos)  # the generator's noise stream is untouched


def test_noise_moves_the_arm_joints_of_each_target_by_its_size(bikc):
    s = 0.2
    r = _run(bikc, KeyposeIntervention("oracle", s))
    want = demonstrated_keyposes("transfer_cube", 1000)
    got = np.stack([t for _, t, _ in r.targets])[:len(want)]
    diff = got - want
    grippers = [6, 13]
    np.testing.assert_array_equal(diff[:, grippers], 0.0)
    arms = diff[:, list(ARM_JOINTS)]
    assert np.all(arms != 0) and 0.5 * s < float(arms.std()) < 1.6 * s
    again = _run(bikc, KeyposeIntervention("oracle", s))  # the noise is the episode's, reproducible
    np.testing.assert_array_equal(np.stack([t for _, t, _ in again.targets]), np.stack([t for _, t, _ in r.targets]))


def test_eval_records_the_intervention_and_refuses_it_where_it_does_not_apply(bikc, tmp_path, capsys):
    out = tmp_path / "e.json"
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(bikc), "--episodes", "1", "--steps", "16",
                "--json", str(out), "--keypose", "frozen", "--keypose-noise", "0.05", "--no-progress"]) == 0
    assert json.loads(out.read_text())["keypose_intervention"] == {"mode": "frozen", "noise_rad": 0.05,
                                                                   "arrival": "target"}
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(bikc), "--episodes", "1", "--steps", "16",
                "--json", str(tmp_path / "n.json"), "--keypose-noise", "-1", "--no-progress"]) == 2
    assert "keypose noise must be a number of radians >= 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="keypose mode must be one of predicted, frozen, oracle"):
        KeyposeIntervention("swap")


def test_batched_episodes_each_keep_their_own_intervention_state(bikc):
    from bikc_lite.evaluate import evaluate_policy
    from bikc_lite.policies import load_policy

    pol = load_policy(bikc)
    pol.keypose_threshold = 5.0
    pol.keypose_intervention = KeyposeIntervention("oracle", 0.1)
    _, alone = evaluate_policy(pol, "transfer_cube", 2, 1000, steps=60, progress=False, batch=1)
    _, together = evaluate_policy(pol, "transfer_cube", 2, 1000, steps=60, progress=False, batch=2)
    for a, b in zip(alone, together):
        assert [s for s, _, _ in a.targets] == [s for s, _, _ in b.targets]
        np.testing.assert_allclose(np.stack([t for _, t, _ in a.targets]), np.stack([t for _, t, _ in b.targets]))


@pytest.mark.parametrize("arrival, switches", [("clean", True), ("target", False)])
def test_the_arrival_test_compares_with_the_clean_or_the_given_target(bikc, arrival, switches):
    """At the demonstrated keypose exactly, a target given with 1 rad of noise is reached only when the
    arrival test compares the joints with the target before the noise."""
    from bikc_lite.policies import load_policy
    from bikc_lite.sim import make_task

    pol = load_policy(bikc)
    pol.keypose_intervention = KeyposeIntervention("oracle", 1.0, arrival)
    pol.reset(1000)
    obs = make_task("transfer_cube").reset(1000)
    pol.predict_action_chunk(obs)
    first = demonstrated_keyposes("transfer_cube", 1000)[0]
    assert np.linalg.norm(pol.target_keypose - first) > 1.0  # the generator is given the noisy one
    pol.predict_action_chunk({**obs, "qpos": first.copy()})
    assert (len(pol.keypose_events) == 2) == switches


@pytest.mark.parametrize("order", ["A", "B"])
def test_an_oracle_order_gives_the_keyposes_of_a_demonstration_in_that_order(order):
    from bikc_lite.keypose_config import KeyposeConfig
    from bikc_lite.keyposes_cli import episode_keyposes
    from bikc_lite.modes import classify_mode
    from bikc_lite.sim.scripted import Demonstrator

    demo = Demonstrator("insertion", order=order)
    try:
        ep = demo.record(1000)
    finally:
        demo.close()
    # the recorded episode is in the asked order, judged by which object left the table first
    assert classify_mode(ep.qpos, ep.object_poses, "insertion").mode == order
    merged = episode_keyposes(ep, KeyposeConfig.for_task("insertion")).merged
    state = KeyposeIntervention("oracle", order=order).start("insertion", 1000)
    np.testing.assert_allclose(state["oracle"], np.asarray(ep.qpos)[merged[1:]])
    # and it is not the default schedule's (both arms together)
    default = KeyposeIntervention("oracle").start("insertion", 1000)["oracle"]
    assert default.shape != state["oracle"].shape or not np.allclose(default, state["oracle"])


def test_a_keypose_order_is_refused_off_the_oracle_and_off_insertion(bikc, tmp_path, capsys):
    with pytest.raises(ValueError, match="applies to the oracle's targets only"):
        KeyposeIntervention("frozen", order="A")
    with pytest.raises(ValueError, match="keypose order must be 'A' or 'B'"):
        KeyposeIntervention("oracle", order="C")
    assert KeyposeIntervention("oracle", order="B").describe()["order"] == "B"
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(bikc), "--episodes", "1", "--steps", "16",
                "--json", str(tmp_path / "o.json"), "--keypose", "oracle", "--keypose-order", "A",
                "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--keypose-order" in err and "not 'transfer_cube'" in err
    assert not (tmp_path / "o.json").exists()
    # an order without the oracle names the flag it needs, not a mode nobody chose
    assert cli(["eval", "--task", "insertion", "--checkpoint", str(bikc), "--episodes", "1", "--steps", "16",
                "--json", str(tmp_path / "p.json"), "--keypose-order", "B", "--no-progress"]) == 2
    assert "--keypose-order needs --keypose oracle" in capsys.readouterr().err
    # the two orders' oracles differ
    a = KeyposeIntervention("oracle", order="A").start("insertion", 1000)["oracle"]
    b = KeyposeIntervention("oracle", order="B").start("insertion", 1000)["oracle"]
    assert a.shape != b.shape or not np.allclose(a, b)
