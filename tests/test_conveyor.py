"""The simulated conveyor task: belt motion, staged reward, scripted demonstrator, keyposes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from bikc_lite import sim
from bikc_lite.keyposes import KeyposeConfig, contact_mode_keyposes, find_keyposes
from bikc_lite.sim import scripted
from bikc_lite.sim import tasks as T
from bikc_lite.tasks import conveyor as C


@pytest.fixture(scope="module")
def episodes():
    """Scripted conveyor episodes on a demo seed and two unseen blocks."""
    demo = scripted.Demonstrator("conveyor")
    try:
        return {seed: demo.record(seed) for seed in (0, 1000, 5000)}
    finally:
        demo.close()


def _drop_box_on_belt(task, x=-0.2):
    """Place the box 2 cm above the belt (at rest) and return the task."""
    q = task.data.qpos.copy()
    q[16:19] = [x, C.BELT_Y, C.BELT_TOP + 0.04]
    q[19:23] = [1, 0, 0, 0]
    task.set_state({"qpos": q})
    return task


@pytest.mark.parametrize("speed", [0.074, 0.15])
def test_belt_carries_the_box_at_the_set_speed(speed):
    """A box dropped on the belt settles and then moves along +x at the belt's speed (within 2%)."""
    task = sim.make_task("conveyor", belt_speed=speed)
    obs = task.reset(0)
    _drop_box_on_belt(task)
    hold = obs["qpos"]
    xs, belt = [], []
    for _ in range(120):
        obs, r = task.step(hold)
        xs.append(obs["object_poses"][:3].copy())
        belt.append(task.belt_velocity)
    xs = np.array(xs)
    v = np.diff(xs[40:, 0]) / T.DT  # after the box has landed and caught up with the belt
    assert np.median(v) == pytest.approx(speed, rel=0.02)
    assert np.all(np.abs(v - speed) < 0.02 * speed)
    assert np.abs(np.diff(xs[40:, 1])).max() < 1e-4  # it does not drift sideways
    assert xs[-1, 2] == pytest.approx(C.BELT_TOP + 0.02, abs=2e-3)  # resting on the belt's top
    assert np.median(belt) == pytest.approx(speed, rel=0.02)
    assert r == 3  # on the belt, released: the 'put' level


def test_a_box_put_after_the_belt_has_travelled_far_still_lands_on_it():
    """The belt is a slab that moves along: after 4 m of travel (16 s at 0.25 m/s, as long as a slow
    blocking loop can take to reach the put) its first slab has left the table, and the second one,
    upstream, must be under the put point. Without it the box falls to the table."""
    task = sim.make_task("conveyor", belt_speed=0.25)
    try:
        obs = task.reset(0)
        q = task.data.qpos.copy()
        q[task.joint_qpos("belt_joint")] = 4.0
        q[16:19] = [-0.2, C.BELT_Y, C.BELT_TOP + 0.04]
        q[19:23] = [1, 0, 0, 0]
        task.set_state({"qpos": q})
        for _ in range(60):
            obs, _ = task.step(obs["qpos"])
        assert obs["object_poses"][2] == pytest.approx(C.BELT_TOP + 0.02, abs=2e-3)   # resting on the belt's top
        assert obs["object_poses"][0] > -0.2 + 0.25 * 30 * T.DT   # carried along +x
    finally:
        task.close()


def test_the_long_belt_keeps_the_pictures_of_the_short_one():
    """The cameras' near plane scales with the scene's size: the conveyor keeps the size of its scene
    without the upstream slab, so its pictures show the table (a 9 m scene made every camera black)."""
    task = sim.make_task("conveyor")
    ref = sim.make_task("transfer_cube")
    try:
        task.reset(0)
        ref.reset(0)
        assert task.model.stat.extent < 2 * C.BELT_HALF_LENGTH + 0.5   # the short slab sets the size, not the long one
        for cam in ("top", "angle"):
            assert task.render(cam, 60, 80).mean() > 0.5 * ref.render(cam, 60, 80).mean()
    finally:
        task.close()
        ref.close()


def test_belt_speed_zero_keeps_the_box_still():
    task = sim.make_task("conveyor", belt_speed=0.0)
    obs = task.reset(0)
    _drop_box_on_belt(task)
    for _ in range(80):
        obs, _ = task.step(obs["qpos"])
    x0 = obs["object_poses"][0]
    for _ in range(40):
        obs, _ = task.step(obs["qpos"])
    assert abs(obs["object_poses"][0] - x0) < 1e-4


def test_conveyor_reward_against_highest_satisfied_level():
    """'Later rule overrides' equals 'highest satisfied level', with the pick gated on the belt history."""
    keys = ["left_finger_box", "right_finger_box", "box_table", "box_belt", "was_on_belt"]
    for bits in itertools.product([False, True], repeat=len(keys)):
        c = dict(zip(keys, bits))
        free = not (c["box_table"] or c["box_belt"])
        levels = [0, 1 * c["left_finger_box"], 2 * (c["left_finger_box"] and free),
                  3 * (c["box_belt"] and not c["box_table"] and not c["left_finger_box"] and not c["right_finger_box"]),
                  4 * (c["right_finger_box"] and free and not c["left_finger_box"] and c["was_on_belt"])]
        assert sim.staged_reward("conveyor", c) == max(levels), c
    assert sim.stage_success("conveyor", 3) == {"Put": True, "Pick": False}
    assert sim.stage_success("conveyor", 4) == {"Put": True, "Pick": True}


def test_scripted_conveyor_succeeds_and_the_box_rides_the_belt(episodes):
    for seed, ep in episodes.items():
        assert ep.success and ep.ee_success, (seed, ep.max_reward)
        put, pick = int(np.argmax(ep.rewards == 3)), int(np.argmax(ep.rewards == 4))
        assert 150 < put < pick < 400, (seed, put, pick)
        x_put, x_pick = ep.object_poses[put, 0], ep.object_poses[pick, 0]
        # between release and pick the box travelled with the belt (0.074 m/s), to within a few mm
        expected = 0.074 * (pick - put) * T.DT
        assert x_pick - x_put == pytest.approx(expected, abs=0.01), (seed, x_pick - x_put, expected)
        assert ep.object_poses[-1, 2] > 0.1  # lifted off the belt at the end


def test_pick_waypoints_follow_the_predicted_box():
    """Each pick waypoint sits where a box moving at the belt speed will be at that step (closed form)."""
    task = sim.make_task("conveyor", mocap=True)
    first = task.reset(7)
    sched = C.SPEC.schedule(first)
    t_now, v = C.PICK_TIMES["plan"], 0.074
    box = np.array([-0.05, C.BELT_Y, 0.04, 1, 0, 0, 0])
    new = C.pick(sched, box, t_now, v)
    np.testing.assert_array_equal(new.left_rows, sched.left_rows)  # the left arm is untouched
    p = C.PICK_TIMES
    for name, dz in (("above", 0.07), ("down", 0.015), ("close", 0.015), ("lift", 0.12)):
        t = p[name]
        want = box[:3] + [v * (t - t_now) * T.DT, 0, dz]
        np.testing.assert_allclose(new.action(t)[8:11], want, atol=1e-12)
    # between 'down' and 'close' the gripper moves with the box, step by step
    for t in range(p["down"], p["close"] + 1):
        assert new.action(t)[8] == pytest.approx(box[0] + v * (t - t_now) * T.DT, abs=1e-12)
    # before planning, the right arm's schedule is what it was
    for t in range(0, t_now + 1, 20):
        np.testing.assert_allclose(new.action(t), sched.action(t), atol=1e-12)


def test_conveyor_keyposes_are_start_put_pick_end(episodes):
    cfg = KeyposeConfig.for_task("conveyor")
    for seed, ep in episodes.items():
        k = find_keyposes(ep.qpos, ep.action, cfg=cfg).merged
        assert len(k) == 4, (seed, k)
        put, pick = int(np.argmax(ep.rewards == 3)), int(np.argmax(ep.rewards == 4))
        assert k[0] == 0 and k[3] == 399
        assert abs(k[1] - put) <= 10, (seed, k, put)  # the left gripper opens on the belt
        assert abs(k[2] - pick) <= 15, (seed, k, pick)  # the right gripper has closed on the box


def test_contact_events_select_per_arm():
    """contact_events keeps only the named (arm, event) pairs of the contact heuristic."""
    t = np.arange(200)
    g = np.where(t < 50, 0.0, np.where(t < 100, 1.0, 0.0))  # opens at 50, closes at 100
    g = np.convolve(np.pad(g, 5, mode="edge"), np.ones(11) / 11, mode="valid")  # smooth transitions
    q = np.zeros((200, 14))
    q[:, 6] = q[:, 13] = g
    act = q.copy()
    full = find_keyposes(q, act, cfg=KeyposeConfig(merge_gap=1))
    only = find_keyposes(q, act, cfg=KeyposeConfig(merge_gap=1, contact_events=(("left", "open_onset"),
                                                                               ("right", "close_end"))))
    assert set(full.events["left"]) == {"open_onset", "close_end"}
    assert set(only.events["left"]) == {"open_onset"} and set(only.events["right"]) == {"close_end"}
    np.testing.assert_array_equal(only.events["left"]["open_onset"], full.events["left"]["open_onset"])
    np.testing.assert_array_equal(only.events["right"]["close_end"], full.events["right"]["close_end"])
    with pytest.raises(ValueError, match="contact_events"):
        KeyposeConfig(contact_events=(("left", "close_onset"),))
    with pytest.raises(ValueError, match="contact_events"):
        KeyposeConfig(contact_events=(("middle", "open_onset"),))


def test_fingers_pushed_open_while_commanded_closed_are_not_an_opening():
    """A slow passive opening (0.3 /s, above the 0.2 /s threshold) counts only when the command is open."""
    t = np.arange(100)
    pos = np.where(t < 40, 0.5, 0.5 + 0.3 * (t - 40) * 0.02)
    closed = np.zeros(100)
    assert contact_mode_keyposes(pos, closed)["open_onset"].size == 0
    # brute force: the first step whose forward difference of the 5-step centred average exceeds 0.2 /s
    padded = np.pad(pos, 2, mode="edge")
    smooth = np.array([padded[i:i + 5].mean() for i in range(100)])
    onset = int(np.argmax(np.diff(smooth) / 0.02 > 0.2))
    opened = np.where(t < 40, 0.0, 1.0)
    assert contact_mode_keyposes(pos, opened)["open_onset"].tolist() == [onset]
    assert contact_mode_keyposes(pos, None)["open_onset"].tolist() == [onset]  # position alone: an opening


def test_belt_speed_is_checked():
    with pytest.raises(ValueError, match="no conveyor belt"):
        sim.make_task("transfer_cube", belt_speed=0.1)
    with pytest.raises(ValueError, match="between 0 and"):
        sim.make_task("conveyor", belt_speed=-0.01)
    with pytest.raises(ValueError, match="m/s"):
        sim.make_task("conveyor", belt_speed="fast")
    with pytest.raises(ValueError, match="no conveyor belt"):
        _ = sim.make_task("insertion").belt_position
