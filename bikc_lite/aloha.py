"""The ALOHA robot and its tasks as plain data: one home for every task fact (no MuJoCo import).

The robot (ACT/ALOHA joint layout): two ViperX arms of 6 joints and a gripper each. A
joint vector is ``(14,)``: ``[0:6]`` left arm joints, ``[6]`` left gripper, ``[7:13]`` right
arm joints, ``[13]`` right gripper; gripper values are normalized (0 closed, 1 open).
Actions have the same layout with the commanded gripper value. Control runs at 50 Hz.

A task is one :class:`TaskSpec` in :data:`TASKS`: object pose size, episode and evaluation
lengths, the staged reward and the paper's sub-stages, the names of its keyposes and its
title in Table 1. The simulation (:mod:`bikc_lite.sim`), the keypose extraction,
the datasets, the policies, the evaluation and the report read it from here. Adding a
task is one entry here plus its MuJoCo scene and scripted demonstrator in
:mod:`bikc_lite.sim`.
"""

from __future__ import annotations

from dataclasses import dataclass

QPOS_DIM = 14
"""Width of the bimanual joint vector: 2 arms x (6 joints + 1 gripper)."""
ARMS = ("left", "right")
"""The two arms, in joint-vector order."""
GRIPPER_INDEX = {"left": 6, "right": 13}
"""Column of each arm's gripper in the 14-D joint and action vectors."""
ARM_JOINT_NAMES = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
"""Names of the 7 entries of one arm (ViperX joints, then the gripper)."""
JOINT_LABELS_14 = tuple([f"L{i}" for i in range(6)] + ["L grip"] + [f"R{i}" for i in range(6)] + ["R grip"])
"""Short labels of the 14 joint-vector entries (left arm joints 0..5, left gripper, then the right arm)."""
DT = 0.02
"""Control period in seconds (50 Hz)."""
POSE_DIM = 7
"""Size of one object pose: xyz + quaternion wxyz."""
TABLE_HEIGHT = 0.0
"""World z of the table top (m), the same in both scenes."""
MAX_REWARD = 4
"""Highest staged reward; success means reaching it at some step."""
MAX_JOINT_ABS = 10.0
"""Largest |angle| (rad) an arm joint may show before a state counts as exploded physics (ranges are within +-pi)."""
ARM_JOINTS = tuple(range(0, 6)) + tuple(range(7, 13))
"""Columns of the 12 arm joints in the 14-D joint vector (the rest are the grippers)."""


@dataclass(frozen=True)
class TaskSpec:
    """Everything about one task that is not physics."""

    name: str
    """Task name used on the command line and in files ('transfer_cube', 'insertion', 'conveyor')."""
    title: str
    """Row title in the paper's Table 1."""
    objects: tuple[str, ...]
    """Objects whose poses (7 numbers each) are observed, in order."""
    episode_len: int
    """Control steps of one scripted demonstration."""
    eval_steps: int
    """Control steps of one closed-loop evaluation rollout (ACT's evaluation lengths)."""
    stage_names: tuple[str, ...]
    """The paper's sub-stages (Table 1)."""
    stage_rewards: tuple[int, ...]
    """Minimum staged reward at which each sub-stage counts as reached."""
    reward_labels: tuple[str, ...]
    """What each staged reward level 0..4 means."""
    keypose_names: tuple[str, ...]
    """Names of the merged keyposes on the scripted demos, k_0 first."""
    arm_objects: tuple[str, str] | None = None
    """The object each arm (left, right) takes, when each takes its own (Insertion); None when
    the arms share one object (Transfer). :mod:`bikc_lite.modes` reads the grasp order from it."""
    belt_speed: float = 0.0
    """Default speed (m/s, toward the right arm, +x) of the task's conveyor belt; 0 = the task has no belt."""

    @property
    def object_dim(self) -> int:
        """Size of the object-pose observation (7 per object)."""
        return POSE_DIM * len(self.objects)

    @property
    def state_dim(self) -> int:
        """Size of the state observation: the 14 joints plus the object poses."""
        return QPOS_DIM + self.object_dim

    def stage_label(self, stage: int) -> str:
        """'stage j -> <name of k_{j+1}>' (falls back to the keypose number)."""
        names = self.keypose_names
        target = names[stage + 1] if stage + 1 < len(names) else f"k{stage + 1}"
        return f"stage {stage} -> {target}"


TASKS: dict[str, TaskSpec] = {
    "transfer_cube": TaskSpec(
        name="transfer_cube", title="Transfer", objects=("cube",), episode_len=400, eval_steps=400,
        stage_names=("To grasp", "Lifting", "Transferring"),
        # NOTE(bikc): the paper (Table 1) gives no reward mapping for its 3 sub-stages; here a stage is reached when max reward >= stage_rewards[i].
        stage_rewards=(1, 2, 4),
        reward_labels=("nothing", "right finger touches cube", "cube lifted by right gripper",
                       "left finger touches cube", "cube held by left gripper, off the table"),
        keypose_names=("start", "grasp", "hand-over", "end")),
    "insertion": TaskSpec(
        name="insertion", title="Insertion", objects=("peg", "socket"), episode_len=400, eval_steps=500,
        stage_names=("To grasp", "To contact", "To insert"),
        stage_rewards=(2, 3, 4),
        reward_labels=("nothing", "both grippers touch their objects", "both objects lifted",
                       "peg touches socket (both off the table)", "peg touches pin (inserted)"),
        keypose_names=("start", "grasp", "contact", "insert"), arm_objects=("socket", "peg")),
    "conveyor": TaskSpec(
        # NOTE(bikc): the paper's conveyor task is real-world only (its Table 2, a bag on a 74 mm/s belt); here it is simulated on the ALOHA scene with ACT's red box and a driven belt.
        name="conveyor", title="Placing and Picking on Conveyor", objects=("box",), episode_len=400, eval_steps=400,
        stage_names=("Put", "Pick"),
        stage_rewards=(3, 4),
        reward_labels=("nothing", "left finger touches box", "box lifted by left gripper",
                       "box rests on the belt, released", "box lifted off the belt by right gripper"),
        keypose_names=("start", "put", "pick", "end"), belt_speed=0.074),
}
"""The tasks, by name."""
TASK_NAMES = tuple(TASKS)
"""Valid task names, in order."""


def check_choice(what: str, value, valid) -> str:
    """``value`` when it is one of ``valid``; else a ValueError naming the valid choices."""
    if value not in valid:
        raise ValueError(f"unknown {what} {value!r}; valid: {', '.join(valid)}")
    return value


def task_spec(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``name``; a ValueError naming the valid tasks otherwise."""
    return TASKS[check_choice("task", name, TASK_NAMES)]


def canonical_task(task: str) -> str:
    """Map a task name (ours, ACT's 'sim_transfer_cube_scripted', a folder name) to ours.

    'generic' (no task) is kept; anything else raises a ValueError naming the valid tasks.
    """
    t = str(task).lower()
    if t == "generic":
        return t
    for name in TASK_NAMES:
        if name in t or name.split("_")[0] in t:
            return name
    raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASK_NAMES)} or 'generic'")
