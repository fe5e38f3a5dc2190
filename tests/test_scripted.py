"""Tests of the scripted demonstrator, the ``demos`` command line and ensure_demos."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from bikc_lite import sim
from bikc_lite.__main__ import main as cli
from bikc_lite.data import list_episodes, read_episode
from bikc_lite.sim import demos, scripted


def _interp_bruteforce(times, values, t):
    """Reference: walk the segments one by one (ACT's pop-the-waypoint loop, restated)."""
    if t <= times[0]:
        return values[0].copy()
    for k in range(len(times) - 1):
        if times[k] <= t < times[k + 1]:
            frac = (t - times[k]) / (times[k + 1] - times[k])
            return values[k] + frac * (values[k + 1] - values[k])
    return values[-1].copy()


def test_interpolate_waypoints_against_bruteforce():
    rng = np.random.default_rng(1)
    for _ in range(5):
        k = rng.integers(2, 8)
        times = np.sort(rng.choice(np.arange(0, 400), size=k, replace=False)).astype(float)
        values = rng.normal(size=(k, 5))
        ts = np.arange(-5, 410)
        got = scripted.interpolate_waypoints(times, values, ts)
        want = np.array([_interp_bruteforce(times, values, t) for t in ts])
        np.testing.assert_allclose(got, want, atol=1e-12)
        np.testing.assert_allclose(scripted.interpolate_waypoints(times, values, 7), want[12], atol=1e-12)
    with pytest.raises(ValueError, match="strictly increasing"):
        scripted.interpolate_waypoints([0, 10, 10], np.zeros((3, 2)), 3)


def test_quaternion_helpers_against_mujoco():
    rng = np.random.default_rng(2)
    for _ in range(10):
        a, b = rng.normal(size=4), rng.normal(size=4)
        want = np.zeros(4)
        mujoco.mju_mulQuat(want, a, b)
        np.testing.assert_allclose(scripted.quat_mul(a, b), want, atol=1e-12)
        axis, deg = rng.normal(size=3), rng.uniform(-180, 180)
        want = np.zeros(4)
        mujoco.mju_axisAngle2Quat(want, axis / np.linalg.norm(axis), np.deg2rad(deg))
        np.testing.assert_allclose(scripted.axis_angle_quat(axis, deg), want, atol=1e-12)


def test_schedule_waypoints_follow_facts():
    """Spot checks of the waypoint schedule against docs/facts.md Sec. 1 (the transfer task)."""
    obs = sim.make_task("transfer_cube", mocap=True).reset(0)
    s = scripted.make_schedule("transfer_cube", obs)
    cube = obs["object_poses"][:3]
    np.testing.assert_allclose(s.action(90)[8:11], cube + [0, 0, 0.08])
    np.testing.assert_allclose(s.action(130)[8:11], cube + [0, 0, -0.015])
    assert s.action(130)[15] == 1 and s.action(170)[15] == 0 and s.action(310)[15] == 1
    np.testing.assert_allclose(s.action(220)[8:11], [0, 0.5, 0.25])
    np.testing.assert_allclose(s.action(100)[0:3], [-0.1, 0.5, 0.23])
    c, h = np.cos(np.pi / 6), np.sin(np.pi / 6)  # -60 deg about y
    np.testing.assert_allclose(s.action(150)[11:15], [c, 0, -h, 0], atol=1e-12)
    np.testing.assert_allclose(s.action(0), np.concatenate([obs["mocap_pose"][0], [0], obs["mocap_pose"][1], [0]]))


def test_ee_actions_replace_gripper_with_command():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(6, 14))
    ctrl = rng.uniform(0.02, 0.06, size=(6, 4))
    a = scripted.ee_actions_to_joint(q, ctrl)
    np.testing.assert_array_equal(np.delete(a, [6, 13], axis=1), np.delete(q, [6, 13], axis=1))
    np.testing.assert_allclose(a[:, 6], (ctrl[:, 0] - 0.01844) / (0.058 - 0.01844))
    np.testing.assert_allclose(a[:, 13], (ctrl[:, 2] - 0.01844) / (0.058 - 0.01844))


@pytest.mark.parametrize("name,seeds", [("transfer_cube", (0, 1000)), ("insertion", (0, 1001))])
def test_scripted_success_and_determinism(name, seeds):
    demo = scripted.Demonstrator(name)
    for seed in seeds:
        ep = demo.record(seed)
        assert ep.success and ep.ee_success, (name, seed, ep.max_reward, int(ep.ee_rewards.max()))
        assert ep.qpos.shape == ep.action.shape == (400, 14) and ep.rewards.shape == (400,)
        # reward 4 comes late in the episode (about 290 transfer, 360 insertion) and not at the start
        first = int(np.argmax(ep.rewards == 4))
        assert (250 if name == "transfer_cube" else 320) < first < 400
    again = demo.record(seeds[-1])
    np.testing.assert_array_equal(again.qpos, ep.qpos)
    np.testing.assert_array_equal(again.rewards, ep.rewards)


def test_noise_is_seeded_and_changes_the_plan():
    a = scripted.Demonstrator("transfer_cube", noise=0.01)
    first, sched, q1, _, _ = a.ee_rollout(2)
    _, _, q2, _, _ = a.ee_rollout(2)
    _, _, q0, _, _ = scripted.Demonstrator("transfer_cube").ee_rollout(2)
    np.testing.assert_array_equal(q1, q2)
    assert np.abs(q1 - q0).max() > 1e-3
    with pytest.raises(ValueError, match="noise"):
        scripted.Demonstrator("transfer_cube", noise=-1)


@pytest.mark.slow
def test_cli_writes_episodes_and_summary(tmp_path, capsys):
    out = tmp_path / "tc"
    rc = cli(["demos", "--task", "transfer_cube", "--episodes", "2", "--seed", "5", "--out", str(out),
              "--camera", "top", "--image-size", "24x32", "--no-progress"])
    assert rc == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "2/2"
    s = json.loads((out / "summary.json").read_text())
    for key in ("task", "episodes", "seed", "successes", "success_per_episode", "max_reward_per_episode",
                "mujoco_version", "seconds"):
        assert key in s
    assert s["successes"] == 2 and s["mujoco_version"] == mujoco.__version__ and s["seed"] == 5
    paths = list_episodes(out)
    assert [p.name for p in paths] == ["episode_0.hdf5", "episode_1.hdf5"]
    ep = read_episode(paths[1])
    assert ep.seed == 6 and ep.images["top"].shape == (400, 24, 32, 3)
    assert ep.attrs["mujoco_version"] == mujoco.__version__ and ep.attrs["sim"] is True
    np.testing.assert_array_equal(ep.object_poses[0], sim.sample_object_poses("transfer_cube", 6))
    # a non-empty folder is refused without --overwrite
    rc = cli(["demos", "--task", "transfer_cube", "--episodes", "1", "--out", str(out), "--no-progress"])
    assert rc == 2 and "not empty" in capsys.readouterr().err
    rc = cli(["demos", "--task", "transfer_cube", "--episodes", "1", "--out", str(out), "--overwrite",
              "--no-progress"])
    assert rc == 0 and len(list_episodes(out)) == 1
    assert cli(["demos", "--task", "insertion", "--image-size", "big", "--out", str(tmp_path / "x")]) == 2
    assert "HEIGHTxWIDTH" in capsys.readouterr().err


def test_ensure_demos_reuses_extends_and_refuses(tmp_path):
    out = tmp_path / "demos"
    p1 = demos.ensure_demos("transfer_cube", 1, 3, out, progress=False)
    stamp = p1[0].stat().st_mtime_ns
    p2 = demos.ensure_demos("transfer_cube", 2, 3, out, progress=False)  # extends
    assert p2[0] == p1[0] and p1[0].stat().st_mtime_ns == stamp
    s = demos.read_summary(out)
    assert s["episodes"] == 2 and len(s["success_per_episode"]) == 2
    assert read_episode(p2[1]).seed == 4
    p3 = demos.ensure_demos("transfer_cube", 1, 3, out, progress=False)  # reuses a prefix
    assert p3 == p1 and p1[0].stat().st_mtime_ns == stamp
    with pytest.raises(FileExistsError, match="holds demos made with"):
        demos.ensure_demos("transfer_cube", 1, 9, out, progress=False)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="no summary.json"):
        demos.ensure_demos("insertion", 1, 0, junk, progress=False)
    assert (junk / "notes.txt").read_text() == "mine"
