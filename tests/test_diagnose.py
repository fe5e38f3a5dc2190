"""The failure taxonomy of closed-loop rollouts (bikc_lite.diagnose) on hand-made episodes."""

import numpy as np
import pytest

from bikc_lite.diagnose import classify, taxonomy
from bikc_lite.evaluate import Rollout

T = 40


def _rollout(rewards, peg_z=None, socket_z=None, targets=(), qpos=None, peg_xy=(0.1, 0.5), socket_xy=(-0.1, 0.5)):
    poses = np.zeros((T, 14))
    poses[:, 0:2], poses[:, 7:9] = peg_xy, socket_xy
    poses[:, 2] = 0.01 if peg_z is None else peg_z
    poses[:, 9] = 0.022 if socket_z is None else socket_z
    return Rollout(seed=7, rewards=list(rewards), latencies_ms=[], duration_s=0.0,
                   qpos=np.zeros((T, 14)) if qpos is None else qpos, targets=list(targets), object_poses=poses)


def test_insertion_categories_follow_the_rewards_and_the_object_heights():
    up = np.r_[np.zeros(10), np.full(20, 2), np.zeros(10)]
    lifted = np.r_[np.full(10, 0.01), np.full(20, 0.1), np.full(10, 0.1)]
    assert classify(_rollout(np.zeros(T)), "insertion")["category"] == "no grasp"
    assert classify(_rollout(np.r_[np.zeros(10), np.full(30, 2)]), "insertion")["category"] == "no contact"
    assert classify(_rollout(np.r_[np.zeros(10), np.full(20, 2), np.full(10, 3)]), "insertion")["category"] == \
        "contact, not inserted"
    assert classify(_rollout(np.r_[np.zeros(39), 4]), "insertion")["category"] == "success"
    # both lifted, then the peg falls back to the table while the socket stays up
    peg = np.r_[np.full(10, 0.01), np.full(20, 0.1), np.full(10, 0.01)]
    o = classify(_rollout(up, peg_z=peg, socket_z=lifted), "insertion")
    assert (o["category"], o["dropped"]) == ("dropped", "peg")
    sock = np.r_[np.full(10, 0.022), np.full(20, 0.1), np.full(10, 0.022)]
    assert classify(_rollout(up, peg_z=lifted, socket_z=sock), "insertion")["dropped"] == "socket"
    flung = np.r_[np.full(10, 0.022), np.full(20, 0.1), np.full(10, 0.9)]
    assert classify(_rollout(up, peg_z=lifted, socket_z=flung), "insertion")["dropped"] == "flung"


def test_insertion_reports_the_closest_peg_socket_offset():
    peg_x = np.linspace(0.3, 0.02, T)  # the peg comes to 2 cm of the socket in x, 1 cm off in y
    r = _rollout(np.full(T, 2), peg_xy=(0.0, 0.51), socket_xy=(0.0, 0.5))
    r.object_poses[:, 0] = peg_x
    r.object_poses[:, 7] = 0.0
    ps = classify(r, "insertion")["peg_socket"]
    assert ps["step"] == T - 1 and ps["dx"] == pytest.approx(0.02) and ps["dy"] == pytest.approx(0.01)
    assert ps["dz"] == pytest.approx(0.01 - 0.022)  # the peg's rest height minus the socket's
    assert ps["distance"] == pytest.approx(np.linalg.norm([0.02, 0.01, 0.01 - 0.022]))


def test_transfer_categories_and_keypose_switch_counts():
    assert classify(_rollout(np.r_[np.zeros(10), np.ones(30)]), "transfer_cube")["category"] == "no lift"
    assert classify(_rollout(np.r_[np.zeros(10), np.full(20, 2), np.zeros(10)]), "transfer_cube")["category"] == \
        "dropped"
    q = np.zeros((T, 14))
    q[:, 0] = np.linspace(1.0, 0.3, T)  # approaches the target (0 in every joint) to 0.3, never within epsilon
    targets = [(0, np.full(14, 5.0), np.inf), (16, np.zeros(14), 0.1)]
    o = classify(_rollout(np.full(T, 2), qpos=q, targets=targets), "transfer_cube")
    assert o["switches"] == 1 and o["stuck_on"] == 2 and o["closest_to_target"] == pytest.approx(0.3)
    tax = taxonomy([o, classify(_rollout(np.full(T, 4), targets=targets[:1]), "transfer_cube")])
    assert tax["category"] == {"no hand-over touch": 1, "success": 1}
    assert tax["switches_by_max_reward"] == {"0": {4: 1}, "1": {2: 1}}


def test_offline_diagnosis_of_a_checkpoint(tmp_path, capsys):
    """`diagnose --offline DEMOS` without --seeds: the generator's offline measures, printed and written."""
    import json

    from bikc_lite.__main__ import main as cli
    from bikc_lite.config import get_preset
    from bikc_lite.sim.demos import ensure_demos
    from bikc_lite.train import train_policy

    demos = ensure_demos("transfer_cube", 2, 0, tmp_path / "demos", progress=False)[0].parent
    train_policy("transfer_cube", "cp", demos, tmp_path / "cp", preset=get_preset("smoke"), progress=False)
    out = tmp_path / "off.json"
    assert cli(["diagnose", "--task", "transfer_cube", "--checkpoint", str(tmp_path / "cp"),
                "--offline", str(demos), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "chunk jitter" in text and "denoising error" in text and "from z against -z" in text
    off = json.loads(out.read_text())["offline"]
    assert off["jitter"]["ratio"] > 0 and len(off["denoising_error"]) == 13 and set(off["by_steps"]) == {"1", "2"}
    assert cli(["diagnose", "--task", "transfer_cube", "--checkpoint", str(tmp_path / "cp")]) == 2
    assert "needs --seeds" in capsys.readouterr().err


def test_diagnose_takes_every_evaluation_setting_of_eval():
    """One option set: every policy setting eval accepts, diagnose accepts under the same name and default."""
    import argparse

    from bikc_lite import diagnose, eval_cli

    def settings(add):
        p = argparse.ArgumentParser()
        add(p)
        return {a.dest: a.default for a in p._actions
                if a.dest in ("epsilon", "epsilon_first", "action_smoothing", "keypose_joints", "no_ensemble",
                              "sampling_steps")}

    ev, dg = settings(eval_cli.add_arguments), settings(diagnose.add_arguments)
    assert len(ev) == 6 and dg == ev
