"""Two demonstrated orders of Insertion and the grasp-order classifier (bikc_lite/modes.py).

References: the order each scripted episode was built with (the schedule is the ground
truth), hand-built height traces for the rule's boundaries, and the staged reward for the
keyposes' stage boundaries.
"""

import json

import numpy as np
import pytest

from bikc_lite.__main__ import main as cli
from bikc_lite.data import read_episode
from bikc_lite.keyposes import KeyposeConfig
from bikc_lite.keyposes_cli import episode_keyposes
from bikc_lite.modes import MODES, WITHIN_STEPS, classify_mode, histogram, mode_report
from bikc_lite.sim.demos import default_demo_dir, ensure_demos, episode_order
from bikc_lite.sim.scripted import Demonstrator
from bikc_lite.tasks.insertion import SPEC as INSERTION

from test_evaluate import ReplayPolicy


@pytest.fixture(scope="module")
def both_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("orders") / "insertion_order_both"
    return ensure_demos("insertion", 4, 0, out, order="both", progress=False)


def _trace(t_left, t_right, T=300):
    """Joints and poses of a synthetic Insertion episode whose socket / peg rise 5 cm at the given steps."""
    poses = np.zeros((T, 14))
    poses[:, 2] = poses[:, 9] = 0.01
    if t_right is not None:
        poses[t_right:, 2] += 0.05  # peg: the right arm's object
    if t_left is not None:
        poses[t_left:, 9] += 0.05  # socket: the left arm's object
    return np.zeros((T, 14)), poses


@pytest.mark.parametrize("t_left, t_right, want", [
    (100, 100 + WITHIN_STEPS + 1, "A"), (100 + WITHIN_STEPS + 1, 100, "B"),
    (100, 100 + WITHIN_STEPS, "mixed"), (100 + WITHIN_STEPS, 100, "mixed"), (50, 50, "mixed"),
    (120, None, "A"), (None, 120, "B"), (None, None, "neither")])
def test_rule_on_hand_built_traces(t_left, t_right, want):
    m = classify_mode(*_trace(t_left, t_right))
    assert m.mode == want
    assert (m.left_take, m.right_take) == (t_left, t_right)
    assert m.lag == (None if None in (t_left, t_right) else t_right - t_left)


def test_reach_order_from_the_grippers_when_no_grasp_succeeds():
    q, poses = _trace(None, None)
    q[40:, 6] = q[40:, 13] = 1.0                       # both grippers open at step 40, nothing is lifted
    m = classify_mode(q, poses)
    assert (m.mode, m.reach, m.left_open, m.right_open, m.reach_lag) == ("neither", "mixed", 40, 40, 0)
    q[:, 13] = 0.0
    q[40 + WITHIN_STEPS + 1:, 13] = 0.6                 # the right one opens 31 steps later, past 0.5
    assert classify_mode(q, poses).reach == "A"
    q[:, 6] = 0.4                                       # the left one never passes 0.5
    assert classify_mode(q, poses).reach == "B"
    rep = mode_report([classify_mode(q, poses)], [False])
    assert rep["reach_histogram"] == {"A": 0, "B": 1, "mixed": 0, "neither": 0}


def test_small_wobble_is_not_a_grasp():
    q, poses = _trace(None, None)
    poses[100:110, 9] += 0.015  # a nudge below the 2 cm threshold
    assert classify_mode(q, poses).mode == "neither"


def test_bad_input():
    q, poses = _trace(10, 20)
    with pytest.raises(ValueError, match="object_poses must be"):
        classify_mode(q, poses[:, :7])
    with pytest.raises(ValueError, match="qpos must be"):
        classify_mode(q[:, :7], poses)
    with pytest.raises(ValueError, match="no per-arm objects"):
        classify_mode(q, poses[:, :7], "transfer_cube")
    with pytest.raises(ValueError, match="unknown mode labels"):
        histogram(["A", "left"])
    with pytest.raises(ValueError, match="unknown demonstration order"):
        INSERTION.order_schedule({"mocap_pose": np.zeros((2, 7)), "object_poses": np.zeros(14)}, "C")
    with pytest.raises(ValueError, match="insertion only"):
        Demonstrator("transfer_cube", order="A")


def test_demos_both_alternate_and_are_labelled(both_demos):
    summary = json.loads((both_demos[0].parent / "summary.json").read_text())
    assert summary["order"] == "both" and summary["order_per_episode"] == ["A", "B", "A", "B"]
    assert summary["successes"] == 4  # every scripted replay inserts the peg
    for i, p in enumerate(both_demos):
        ep = read_episode(p, images=False)
        assert ep.attrs["order"] == episode_order("both", i)
        m = classify_mode(ep.qpos, ep.object_poses)
        assert m.mode == ep.attrs["order"]  # the classifier recovers the demonstrated order
        assert abs(m.lag) > 2 * WITHIN_STEPS  # and the two grasps are far apart
        assert m.reach == ep.attrs["order"] and abs(m.reach_lag) > 2 * WITHIN_STEPS   # the first arm also set out first


def test_act_script_is_mixed():
    demo = Demonstrator("insertion")
    try:
        ep = demo.record(3)
    finally:
        demo.close()
    m = classify_mode(ep.qpos, ep.object_poses)
    assert ep.success and m.mode == "mixed" and abs(m.lag) < 10
    assert m.reach == "mixed" and abs(m.reach_lag) <= 2   # both grippers open together in ACT's script


def test_keyposes_mark_stage_boundaries_in_each_order(both_demos):
    for p in both_demos:
        ep = read_episode(p, images=False)
        merged = np.asarray(episode_keyposes(ep, KeyposeConfig.for_task("insertion")).merged)
        inner = merged[1:-1]
        held = int(np.argmax(ep.rewards >= 2))      # both objects off the table: 'To grasp' reached
        contact = int(np.argmax(ep.rewards >= 3))   # peg touches socket: 'To contact' reached
        assert np.min(np.abs(inner - held)) <= 15, (p.name, merged, held)
        assert np.any((inner > held) & (inner < contact)), (p.name, merged, held, contact)  # the meeting pose
        m = classify_mode(ep.qpos, ep.object_poses)
        first = m.left_take if m.mode == "A" else m.right_take
        # the first arm's grasp: a keypose from its gripper's closing (<= 60 steps before the lift) to just after
        assert np.any((inner >= first - 60) & (inner <= first + 15)), (p.name, merged, first)
        assert first < held - WITHIN_STEPS  # and it comes well before both are held


def test_ensure_demos_refuses_another_order(both_demos):
    with pytest.raises(FileExistsError, match="order"):
        ensure_demos("insertion", 4, 0, both_demos[0].parent, order="A", progress=False)
    assert default_demo_dir("insertion", order="both").name == "insertion_order_both"
    with pytest.raises(ValueError, match="insertion only"):
        default_demo_dir("transfer_cube", order="A")


def test_demos_command_rejects_order_on_transfer(tmp_path, capsys):
    rc = cli(["demos", "--task", "transfer_cube", "--order", "A", "--episodes", "1", "--out", str(tmp_path / "d")])
    assert rc == 2 and "insertion only" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_eval_report_has_modes(both_demos):
    from bikc_lite.eval_cli import summary_lines
    from bikc_lite.evaluate import evaluate_policy

    eps = [read_episode(p, images=False) for p in both_demos[:2]]
    reports = [evaluate_policy(ReplayPolicy(ep.action), "insertion", 1, seed=ep.seed, steps=len(ep.action),
                               progress=False)[0] for ep in eps]
    for ep, rep in zip(eps, reports):
        modes = rep["modes"]
        assert modes["per_episode"][0]["mode"] == ep.attrs["order"]
        assert sum(modes["histogram"].values()) == 1 and modes["histogram"][ep.attrs["order"]] == 1
        assert modes["success_by_mode"][ep.attrs["order"]] == int(rep["overall_success"] == 1.0)
        rep["policy"] = "replay"
        assert any("grasp order" in line for line in summary_lines(rep))
    with pytest.raises(ValueError, match="success flags"):
        mode_report([], [True])
    assert list(mode_report([], [])["histogram"]) == list(MODES)


# ----------------------------------------------------------------------------- notebook 08's exercise
from bikc_lite import checks  # noqa: E402
from checker_contract import assert_checker_contract  # noqa: E402


def _from_the_table(left_z, right_z, lift=0.02, within=30):  # height above the table, not above the start
    t_l = next((t for t, z in enumerate(left_z) if z > lift), None)
    t_r = next((t for t, z in enumerate(right_z) if z > lift), None)
    if t_l is None and t_r is None:
        return "neither", None
    if t_l is None or t_r is None:
        return ("A" if t_r is None else "B"), None
    lag = t_r - t_l
    return ("mixed" if abs(lag) <= within else "A" if lag > 0 else "B"), lag


def _strict_window(left_z, right_z, lift=0.02, within=30):  # |lag| < within instead of <=
    mode, lag = checks.reference_grasp_order(left_z, right_z, lift, within)
    if lag is not None and abs(lag) == within:
        mode = "A" if lag > 0 else "B"
    return mode, lag


def _lag_reversed(left_z, right_z, lift=0.02, within=30):
    mode, lag = checks.reference_grasp_order(left_z, right_z, lift, within)
    return mode, None if lag is None else -lag


@pytest.mark.parametrize("broken", [_from_the_table, _strict_window, _lag_reversed])
def test_grasp_order_checker_contract(broken, capsys):
    assert_checker_contract(checks.check_grasp_order, checks.reference_grasp_order, broken, capsys)


def test_grasp_order_reference_by_hand():
    z = np.full(10, 0.01)
    left, right = z.copy(), z.copy()
    left[3:] += 0.03
    right[6:] += 0.03
    assert checks.reference_grasp_order(left, right, within=2) == ("A", 3)
    assert checks.reference_grasp_order(left, right, within=3) == ("mixed", 3)
    assert checks.reference_grasp_order(right, left, within=2) == ("B", -3)
    with pytest.raises(ValueError, match="same length"):
        checks.reference_grasp_order(left, right[:5])
