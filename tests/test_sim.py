"""Tests of the ALOHA tasks: seeding, gripper maps, staged reward, peer comparison with gym-aloha."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

from bikc_lite import sim
from bikc_lite.sim import scripted

ACT_TASKS = ("transfer_cube", "insertion")
"""The tasks gym-aloha also implements (the peer the comparisons below run against)."""


@pytest.fixture(scope="module")
def demos():
    """One scripted episode per task (seed 3), shared by the tests of this module."""
    return {name: scripted.record_episode(name, 3) for name in sim.task_names()}


# ----------------------------------------------------------------------------- closed forms
def test_gripper_normalization_closed_form():
    assert sim.normalize_gripper_position(0.01844) == pytest.approx(0.0, abs=1e-12)
    assert sim.normalize_gripper_position(0.058) == pytest.approx(1.0, abs=1e-12)
    x = np.linspace(0.0, 0.07, 29).reshape(29, 1)
    g = sim.normalize_gripper_position(x)
    assert g.shape == x.shape
    np.testing.assert_allclose(sim.unnormalize_gripper_position(g), x, atol=1e-12)
    # the joint range 0.021..0.057 maps to about 0.065..0.974 (docs/facts.md Sec. 1)
    np.testing.assert_allclose(sim.normalize_gripper_position([0.021, 0.057]), [0.0647, 0.9747], atol=1e-3)
    # velocity: derivative of the position map
    np.testing.assert_allclose(sim.normalize_gripper_velocity(0.5), 0.5 / (0.058 - 0.01844))


def test_qpos_maps_roundtrip():
    rng = np.random.default_rng(0)
    q14 = rng.uniform(-1, 1, size=(5, 14))
    raw = sim.qpos_raw_from14(q14)
    assert raw.shape == (5, 16)
    np.testing.assert_allclose(raw[:, 7], -raw[:, 6])  # the two fingers slide symmetrically
    np.testing.assert_allclose(raw[:, 15], -raw[:, 14])
    np.testing.assert_allclose(sim.qpos14_from_raw(raw), q14, atol=1e-12)


def test_staged_reward_against_max_of_satisfied_levels():
    """ACT's 'later rule overrides' equals 'highest satisfied level' (an independent formulation)."""
    keys = ["right_finger_cube", "left_finger_cube", "cube_table"]
    for bits in itertools.product([False, True], repeat=3):
        c = dict(zip(keys, bits))
        levels = [0, 1 * c["right_finger_cube"], 2 * (c["right_finger_cube"] and not c["cube_table"]),
                  3 * c["left_finger_cube"], 4 * (c["left_finger_cube"] and not c["cube_table"])]
        assert sim.staged_reward("transfer_cube", c) == max(levels), c
    keys = ["left_finger_socket", "right_finger_peg", "peg_table", "socket_table", "peg_socket", "peg_pin"]
    for bits in itertools.product([False, True], repeat=6):
        c = dict(zip(keys, bits))
        both, off = c["left_finger_socket"] and c["right_finger_peg"], not (c["peg_table"] or c["socket_table"])
        levels = [0, 1 * both, 2 * (both and off), 3 * (c["peg_socket"] and off), 4 * c["peg_pin"]]
        assert sim.staged_reward("insertion", c) == max(levels), c


def test_stage_success_thresholds():
    assert sim.stage_success("transfer_cube", 2) == {"To grasp": True, "Lifting": True, "Transferring": False}
    assert sim.stage_success("insertion", 4) == dict.fromkeys(sim.task_spec("insertion").stage_names, True)
    assert not any(sim.stage_success("insertion", 1).values())


# ----------------------------------------------------------------------------- seeding
def test_object_poses_match_gym_aloha_sampler_and_ranges():
    from gym_aloha.utils import sample_box_pose, sample_insertion_pose

    for seed in (0, 1, 7, 1000, 2**31):
        np.testing.assert_array_equal(sim.sample_object_poses("transfer_cube", seed), sample_box_pose(seed))
        np.testing.assert_array_equal(sim.sample_object_poses("insertion", seed),
                                      np.concatenate(sample_insertion_pose(seed)))
    poses = np.array([sim.sample_object_poses("insertion", s) for s in range(200)])
    assert np.all((poses[:, 0] >= 0.1) & (poses[:, 0] <= 0.2) & (poses[:, 7] >= -0.2) & (poses[:, 7] <= -0.1))
    assert np.all((poses[:, [1, 8]] >= 0.4) & (poses[:, [1, 8]] <= 0.6))
    np.testing.assert_array_equal(poses[:, [3, 4, 5, 6]], np.tile([1, 0, 0, 0], (200, 1)))


@pytest.mark.parametrize("mocap", [False, True])
def test_seeded_determinism(mocap):
    """Two resets with one seed give identical trajectories; another seed gives another episode."""
    def rollout(seed):
        task = sim.make_task("transfer_cube", mocap=mocap)
        obs = task.reset(seed)
        a0 = obs["mocap_pose"].ravel() if mocap else sim.START_ARM_POSE[[0, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14]]
        if mocap:
            a0 = np.concatenate([a0[:7], [1.0], a0[7:], [1.0]])
        traj = [np.concatenate([obs["qpos"], obs["qvel"], obs["object_poses"]])]
        for t in range(40):
            a = np.array(a0, dtype=float)
            a[2] += 0.002 * t if mocap else 0.0
            obs, _ = task.step(a)
            traj.append(np.concatenate([obs["qpos"], obs["qvel"], obs["object_poses"]]))
        return np.array(traj)

    a, b, c = rollout(11), rollout(11), rollout(12)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])


# ----------------------------------------------------------------------------- peer comparison
def _dm_physics(name):
    from dm_control.mujoco import Physics

    phys = Physics.from_xml_path(str(sim.asset_dir() / f"bimanual_viperx_{name}.xml"))
    phys.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    return phys


def _gym_task(name):
    from gym_aloha.tasks import sim as gsim

    return gsim.TransferCubeTask() if name == "transfer_cube" else gsim.InsertionTask()


@pytest.mark.parametrize("name", ACT_TASKS)
def test_reward_equals_gym_aloha_on_same_states(name, demos):
    """For the same physics states, our staged reward equals gym-aloha's task classes' reward.

    States: every replay state of a scripted episode, plus random perturbations of the object
    positions (+-1 cm) that create contact configurations the rollout never visits.
    """
    ep = demos[name]
    ours = sim.make_task(name)
    peer_phys, peer = _dm_physics(name), _gym_task(name)
    table = ours.model.body("table").id
    table_z = ours.model.body_pos[table, 2]
    rng = np.random.default_rng(0)
    seen = set()
    n_obj = 1 if name == "transfer_cube" else 2
    for t in range(len(ep.qpos)):
        for k in range(4 if t % 4 == 0 else 1):
            poses = ep.object_poses[t].copy()
            z = table_z
            if k in (1, 2):  # jitter the objects
                for j in range(n_obj):
                    poses[7 * j:7 * j + 3] += rng.uniform(-0.01, 0.01, 3)
            if k == 3:  # raise the table until it touches the cube / peg (1 mm overlap)
                z = poses[2] - (0.02 if name == "transfer_cube" else 0.01) + 0.001
            for m in (ours.model, peer_phys.model):
                m.body_pos[table, 2] = z
            ours.set_kinematic_state(ep.qpos[t], poses)
            peer_phys.data.qpos[:] = ours.data.qpos
            peer_phys.data.qvel[:] = 0
            peer_phys.forward()
            r_ours, r_peer = ours.reward(), peer.get_reward(peer_phys)
            assert r_ours == r_peer, (t, k, ours.contacts())
            seen.add(r_ours)
    assert seen == {0, 1, 2, 3, 4}, f"the states should cover every reward level, got {sorted(seen)}"


@pytest.mark.parametrize("name", ACT_TASKS)
def test_joint_task_matches_gym_aloha_dynamics(name, demos):
    """Replaying the same actions through gym-aloha's task on dm_control gives the same qpos and rewards."""
    from gym_aloha.tasks import sim as gsim

    ep = demos[name]
    phys, peer = _dm_physics(name), _gym_task(name)
    gsim.BOX_POSE[0] = ep.object_poses[0]
    with phys.reset_context():
        peer.initialize_episode(phys)
    qpos, rewards = [], []
    for a in ep.action:
        qpos.append(peer.get_qpos(phys))
        peer.before_step(a, phys)
        phys.step(sim.N_SUBSTEPS)
        rewards.append(peer.get_reward(phys))
    np.testing.assert_allclose(np.array(qpos), ep.qpos, atol=1e-9)
    np.testing.assert_array_equal(np.array(rewards), ep.rewards)


def test_mocap_task_matches_gym_aloha_dynamics():
    """The EE variant steps like gym-aloha's EE task class on dm_control (weld fix applied to both)."""
    from dm_control.mujoco import Physics
    from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask

    ours = sim.make_task("insertion", mocap=True)
    obs = ours.reset(5)
    sched = scripted.make_schedule("insertion", obs)
    phys = Physics.from_xml_path(str(sim.asset_dir() / "bimanual_viperx_end_effector_insertion.xml"))
    phys.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    phys.model.eq_data[:, 10] = sim.tasks.WELD_TORQUESCALE
    with phys.reset_context():
        phys.data.qpos[:] = ours.data.qpos
        phys.data.mocap_pos[:] = ours.data.mocap_pos
        phys.data.mocap_quat[:] = ours.data.mocap_quat
        phys.data.ctrl[:] = ours.data.ctrl
    peer = InsertionEndEffectorTask()
    for t in range(120):
        a = sched.action(t)
        obs, _ = ours.step(a)
        peer.before_step(a, phys)
        phys.step(sim.N_SUBSTEPS)
        np.testing.assert_allclose(peer.get_qpos(phys), obs["qpos"], atol=1e-9)


# ----------------------------------------------------------------------------- model facts
def test_mujoco_fixes_applied():
    for name in sim.task_names():
        for mocap in (False, True):
            m = sim.load_model(name, mocap)
            assert m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
            assert m.opt.timestep * sim.N_SUBSTEPS == pytest.approx(sim.DT)
            if mocap:
                np.testing.assert_array_equal(m.eq_data[:, 10], 5.0)
    stock = mujoco.MjModel.from_xml_path(str(sim.asset_dir() / "bimanual_viperx_end_effector_transfer_cube.xml"))
    assert stock.eq_data[0, 10] == 1.0  # load_model copies; the fix is not in the XML


def test_table_height_and_resting_cube():
    m = sim.load_model("transfer_cube")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    g = m.geom("table").id
    mesh = m.geom_dataid[g]
    verts = m.mesh_vert[m.mesh_vertadr[mesh]: m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
    world_z = verts @ d.geom_xmat[g].reshape(3, 3)[2] + d.geom_xpos[g][2]
    assert world_z.max() == pytest.approx(sim.TABLE_HEIGHT, abs=1e-6)
    task = sim.make_task("transfer_cube")
    task.reset(0)
    hold = np.delete(sim.START_ARM_POSE, [7, 15])
    hold[[6, 13]] = sim.normalize_gripper_position(hold[[6, 13]])
    for _ in range(50):
        obs, r = task.step(hold)
    assert obs["object_poses"][2] == pytest.approx(sim.TABLE_HEIGHT + 0.02, abs=1e-3)  # cube half size 0.02
    assert r == 0 and task.contacts()["cube_table"]


def test_ee_positions_follow_mocap_targets_and_mirror():
    """FK of the recorded joints lands on the mocap target the weld pulls toward (after it settles)."""
    demo = scripted.Demonstrator("transfer_cube")
    first, sched, ee_qpos, _, _ = demo.ee_rollout(4)
    targets = sched.action(np.arange(1, 401))  # mocap target in force while reaching state t
    xyz = sim.ee_positions(ee_qpos[1:], "transfer_cube")
    assert xyz.shape == (400, 2, 3)
    err = np.linalg.norm(xyz - np.stack([targets[:, 0:3], targets[:, 8:11]], axis=1), axis=-1)
    # the weld is soft, so the gripper lags a moving target; where a target has been still
    # for 25 steps the gripper must have arrived
    for arm, sl in ((0, slice(0, 8)), (1, slice(8, 16))):
        still = np.array([t >= 25 and np.allclose(targets[t - 25:t + 1, sl], targets[t, sl])
                          for t in range(400)])
        assert still.sum() >= 15
        assert err[still, arm].max() < 0.01, (arm, err[still, arm].max())
    assert np.median(err) < 0.03
    # start pose: the two arms are mirror images through the plane x = 0
    start = sim.qpos14_from_raw(sim.START_ARM_POSE)
    p = sim.ee_positions(start)
    assert p.shape == (2, 3)
    np.testing.assert_allclose(p[0] * [-1, 1, 1], p[1], atol=1e-4)
    assert p[0, 0] < 0 < p[1, 0]


def test_render_shape_and_content():
    task = sim.make_task("insertion", cameras=("top",), image_size=(48, 64))
    obs = task.reset(0)
    img = obs["images"]["top"]
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert img.std() > 5  # not a blank frame
    assert task.render("angle", 30, 40).shape == (30, 40, 3)
    assert "images" not in task.step(np.zeros(14), images=False)[0]
    task.close()


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown task 'cube'"):
        sim.make_task("cube")
    with pytest.raises(ValueError, match="unknown camera 'side'"):
        sim.make_task("transfer_cube", cameras=("side",))
    task = sim.make_task("transfer_cube")
    with pytest.raises(ValueError, match="non-negative integer"):
        task.reset(-1)
    task.reset(0)
    with pytest.raises(ValueError, match=r"action must have shape \(14,\)"):
        task.step(np.zeros(16))
    with pytest.raises(ValueError, match="NaN"):
        task.step(np.full(14, np.nan))
    with pytest.raises(ValueError, match=r"\(T, 14\)"):
        sim.ee_positions(np.zeros((3, 13)))
    with pytest.raises(ValueError, match="image size"):
        task.render("top", 2, 2)


def test_headless_default_backend_is_egl():
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", "import os, bikc_lite.sim; print(os.environ.get('MUJOCO_GL'))"],
                         env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "egl"


def test_rendering_failure_says_what_to_install(monkeypatch):
    from bikc_lite.gl import RenderingUnavailable

    def broken(*args, **kwargs):
        raise RuntimeError("cannot initialize EGL display")

    monkeypatch.setattr(mujoco, "Renderer", broken)
    task = sim.make_task("transfer_cube")
    task.reset(0)
    with pytest.raises(RenderingUnavailable, match="libegl1") as info:
        task.render("top", 16, 16)
    assert "MUJOCO_GL=" in str(info.value) and "cannot initialize EGL display" in str(info.value)
