"""A task is one module and one registry entry, and so is a policy kind: a toy task (a spec, a staged
reward, a schedule) and a toy kind (its network builder), defined and registered inside this test,
run through demos, keyposes, train and eval without any other module knowing their names."""

from __future__ import annotations

import numpy as np
import pytest

from bikc_lite import aloha
from bikc_lite.aloha import TaskSpec, register_task, task_spec, unregister_task
from bikc_lite.evaluate import evaluate_policy
from bikc_lite.keyposes import KeyposeConfig
from bikc_lite.sim import make_task
from bikc_lite.sim.demos import generate_demos
from bikc_lite.train import train_policy
from bikc_lite.waypoints import Schedule, axis_angle_quat, quat_mul


class LiftCube(TaskSpec):
    """The right arm grasps Transfer Cube's cube and lifts it 15 cm; the left arm stays home."""

    def staged_reward(self, c) -> int:
        if c["right_finger_cube"]:
            return 1 if c["cube_table"] else 4
        return 0

    def schedule(self, first_obs, order=None) -> Schedule:
        init_l, init_r = np.asarray(first_obs["mocap_pose"], dtype=np.float64)
        cube = np.asarray(first_obs["object_poses"], dtype=np.float64)[:3]
        q = quat_mul(init_r[3:], axis_angle_quat([0, 1, 0], -60))
        left = [(0, init_l[:3], init_l[3:], 0), (400, init_l[:3], init_l[3:], 0)]
        right = [(0, init_r[:3], init_r[3:], 0), (90, cube + [0, 0, 0.08], q, 1), (130, cube + [0, 0, -0.015], q, 1),
                 (170, cube + [0, 0, -0.015], q, 0), (250, cube + [0, 0, 0.15], q, 0), (400, cube + [0, 0, 0.15], q, 0)]
        return Schedule.from_points(left, right)


def _lift_cube() -> LiftCube:
    return LiftCube(
        name="lift_cube", title="Lift", objects=("cube",), episode_len=400, eval_steps=300,
        stage_names=("To grasp", "Lifting"), stage_rewards=(1, 4),
        reward_labels=("nothing", "right finger touches cube", "-", "-", "cube lifted by the right gripper"),
        keypose_names=("start", "grasp", "end"),
        scene_xml=("bimanual_viperx_transfer_cube.xml", "bimanual_viperx_end_effector_transfer_cube.xml"),
        object_ranges=(((0.05, 0.45, 0.05), (0.15, 0.55, 0.05)),),
        contact_geoms={"cube": ("red_box",)},
        contact_pairs={"right_finger_cube": ("right_finger", "cube"), "cube_table": ("cube", "table")},
        keypose_settings={"merge_gap": 50}, objects_text="cube xyz + quat wxyz")


@pytest.fixture
def toy_task():
    spec = register_task(_lift_cube())
    try:
        yield spec
    finally:
        unregister_task(spec.name)


@pytest.mark.slow
def test_a_toy_task_registered_in_a_test_runs_through_demos_train_and_eval(toy_task, tmp_path):
    assert "lift_cube" in aloha.task_names() and task_spec("lift_cube") is toy_task
    sim = make_task("lift_cube")
    obs = sim.reset(4)
    lo, hi = np.array(toy_task.object_ranges[0])
    assert np.all((obs["object_poses"][:3] >= lo) & (obs["object_poses"][:3] <= hi))
    assert sim.reward() == 0 and set(sim.contacts()) == {"right_finger_cube", "cube_table"}

    summary = generate_demos("lift_cube", 3, 0, tmp_path / "demos", progress=False)
    assert summary["successes"] == 3, summary  # the scripted lift works in the joint-space replay
    assert summary["stage_success_counts"] == {"To grasp": 3, "Lifting": 3}
    assert KeyposeConfig.for_task("lift_cube").merge_gap == 50  # the task's own keypose settings

    policy, report = train_policy("lift_cube", "bikc", tmp_path / "demos", tmp_path / "run", progress=False)
    assert report["task"] == "lift_cube"
    ev, rollouts = evaluate_policy(policy, "lift_cube", 1, seed=1000, progress=False)
    assert ev["stage_names"] == ["To grasp", "Lifting"] and len(rollouts[0].rewards) == toy_task.eval_steps


def test_registry_refuses_a_taken_name_and_a_malformed_spec(toy_task):
    with pytest.raises(ValueError, match="already registered"):
        register_task(_lift_cube())
    bad = LiftCube(name="Lift Cube", title="x", objects=("cube",), episode_len=10, eval_steps=10,
                   stage_names=("a",), stage_rewards=(4,), reward_labels=("",) * 5, keypose_names=())
    with pytest.raises(ValueError, match="lower-case identifier"):
        register_task(bad)
    with pytest.raises(ValueError, match="2 stage names but 1 stage rewards"):
        register_task(LiftCube(name="lift_two", title="x", objects=("cube",), episode_len=10, eval_steps=10,
                               stage_names=("a", "b"), stage_rewards=(4,), reward_labels=("",) * 5, keypose_names=()))
    with pytest.raises(ValueError, match="unknown task 'no_such_task'"):
        make_task("no_such_task")


def test_a_toy_policy_kind_registered_in_a_test_trains_and_evaluates(tmp_path):
    """DP sampled with 2 DDIM calls per chunk, as a kind of its own: one builder and one registry entry."""
    from bikc_lite.config import get_preset
    from bikc_lite.eval_cli import apply_settings
    from bikc_lite.policies import PolicyKind, policy_kinds, register_kind
    from bikc_lite.policies.generator import build_generator
    from bikc_lite.policies.objectives import DiffusionObjective
    from bikc_lite.policies.registry import unregister_kind

    def build(spec, preset):
        return build_generator(spec, preset.policy, DiffusionObjective(preset.diffusion, 2), with_keypose=False), None

    register_kind(PolicyKind("dp_two", "DP-2", build, paper_latency_ms=None))
    try:
        assert "dp_two" in policy_kinds()
        generate_demos("transfer_cube", 2, 0, tmp_path / "demos", progress=False)
        policy, report = train_policy("transfer_cube", "dp_two", tmp_path / "demos", tmp_path / "run",
                                      preset=get_preset("smoke"), progress=False)
        assert policy.kind == "dp_two" and policy.predictor is None
        apply_settings(policy, sampling_steps=3)  # a sampled kind takes the number of calls per chunk
        ev, rollouts = evaluate_policy(policy, "transfer_cube", 1, seed=1000, steps=40, progress=False)
        assert policy.generator.calls > 0 and len(rollouts[0].rewards) == 40
        with pytest.raises(ValueError, match="already registered"):
            register_kind(PolicyKind("dp_two", "DP-2", build))
    finally:
        unregister_kind("dp_two")
    assert "dp_two" not in policy_kinds()
