"""ACT's Transfer Cube: the right arm picks up the cube and hands it over to the left arm."""

from __future__ import annotations

import numpy as np

from ..aloha import TaskSpec, register_task
from ..waypoints import Schedule, axis_angle_quat, quat_mul

MEET = np.array([0.0, 0.5, 0.25])
"""Hand-over point (world xyz, m)."""


class TransferCube(TaskSpec):
    """ACT's Transfer Cube task (its scripted schedule and staged reward)."""

    def staged_reward(self, c) -> int:
        """1 right finger-cube; 2 that and the cube off the table; 3 left finger-cube; 4 that and
        the cube off the table (later conditions override earlier ones)."""
        r = 0
        if c["right_finger_cube"]:
            r = 1 if c["cube_table"] else 2
        if c["left_finger_cube"]:
            r = 3 if c["cube_table"] else 4
        return r

    def outcome(self, rewards, object_poses) -> dict:
        """The highest stage reached, or 'dropped' when the cube was lifted and ends with no finger on it."""
        r = np.asarray(rewards)
        best = int(r.max()) if r.size else 0
        names = {0: "no touch", 1: "no lift", 2: "no hand-over touch", 3: "touch, no transfer", 4: "success"}
        return {"category": "dropped" if 2 <= best < 4 and r[-1] == 0 else names[best]}

    def schedule(self, first_obs, order=None) -> Schedule:
        """ACT's waypoints (docs/facts.md Sec. 1): the right arm grasps the cube (closed by step
        170) and carries it to the meeting point (220); the left arm closes on it there (310) and the
        right arm lets go."""
        init_l, init_r = np.asarray(first_obs["mocap_pose"], dtype=np.float64)
        cube = np.asarray(first_obs["object_poses"], dtype=np.float64)[:3]
        p_l, q_l, p_r, q_r = init_l[:3], init_l[3:], init_r[:3], init_r[3:]
        ident = np.array([1.0, 0.0, 0.0, 0.0])
        q_pick = quat_mul(q_r, axis_angle_quat([0, 1, 0], -60))
        q_meet_l = axis_angle_quat([1, 0, 0], 90)
        left = [(0, p_l, q_l, 0), (100, MEET + [-0.1, 0, -0.02], q_meet_l, 1),
                (260, MEET + [0.02, 0, -0.02], q_meet_l, 1), (310, MEET + [0.02, 0, -0.02], q_meet_l, 0),
                (360, MEET + [-0.1, 0, -0.02], ident, 0), (400, MEET + [-0.1, 0, -0.02], ident, 0)]
        right = [(0, p_r, q_r, 0), (90, cube + [0, 0, 0.08], q_pick, 1),
                 (130, cube + [0, 0, -0.015], q_pick, 1), (170, cube + [0, 0, -0.015], q_pick, 0),
                 (200, MEET + [0.05, 0, 0], q_pick, 0), (220, MEET, q_pick, 0), (310, MEET, q_pick, 1),
                 (360, MEET + [0.1, 0, 0], q_pick, 1), (400, MEET + [0.1, 0, 0], q_pick, 1)]
        return Schedule.from_points(left, right)


SPEC = register_task(TransferCube(
    name="transfer_cube", title="Transfer", objects=("cube",), episode_len=400, eval_steps=400,
    stage_names=("To grasp", "Lifting", "Transferring"),
    # NOTE(bikc): the paper (Table 1) gives no reward mapping for its 3 sub-stages; here a stage is reached when max reward >= stage_rewards[i].
    stage_rewards=(1, 2, 4),
    reward_labels=("nothing", "right finger touches cube", "cube lifted by right gripper",
                   "left finger touches cube", "cube held by left gripper, off the table"),
    keypose_names=("start", "grasp", "hand-over", "end"),
    scene_xml=("bimanual_viperx_transfer_cube.xml", "bimanual_viperx_end_effector_transfer_cube.xml"),
    object_ranges=(((0.0, 0.4, 0.05), (0.2, 0.6, 0.05)),),  # ACT's cube range
    contact_geoms={"cube": ("red_box",)},
    contact_pairs={"left_finger_cube": ("left_finger", "cube"), "right_finger_cube": ("right_finger", "cube"),
                   "cube_table": ("cube", "table")},
    # NOTE(bikc): merge gap 50 steps (1 s) instead of the official 5: with 5 the grippers' first opening from the start pose (~step 16) and, in Transfer, the right gripper's release onset (~273, 33 steps before the left grasp ends) stay as extra keyposes (6 instead of the paper's 4).
    keypose_settings={"merge_gap": 50},
    objects_text="cube xyz + quat wxyz",
    paper_table1={"ACT": (97, 90, 86), "DP": (96, 96, 96), "CP": (96, 93, 93), "BiKC": (96, 95, 95)},
))
