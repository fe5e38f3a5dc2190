"""The ALOHA robot and its tasks as plain data: one home for every task fact (no MuJoCo import).

The robot (ACT/ALOHA joint layout): two ViperX arms of 6 joints and a gripper each. A
joint vector is ``(14,)``: ``[0:6]`` left arm joints, ``[6]`` left gripper, ``[7:13]`` right
arm joints, ``[13]`` right gripper; gripper values are normalized (0 closed, 1 open).
Actions have the same layout with the commanded gripper value. Control runs at 50 Hz.

A task is one :class:`TaskSpec` registered in :data:`TASKS`: its facts (object pose size,
episode and evaluation lengths, the staged reward and the paper's sub-stages, the names of
its keyposes, its title and numbers in Table 1, keypose settings) and its behaviour (scene,
object ranges, contacts, reward, scripted schedule) as fields and methods. Each task is one
module of :mod:`bikc_lite.tasks` that builds its spec and calls :func:`register_task`; the
simulation (:mod:`bikc_lite.sim`), the keypose extraction, the datasets, the policies, the
evaluation and the report read it from here and never test a task's name. Adding a task is
one such module and one import line in :mod:`bikc_lite.tasks`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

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
    scene_xml: tuple[str, str] = ("", "")
    """gym-aloha MJCF files of the (joint-space, mocap) variants of the scene."""
    object_ranges: tuple = ()
    """Per object, the (low xyz, high xyz) of its uniformly drawn start position (orientation: identity)."""
    contact_geoms: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    """Geom groups of the task's objects, by name (the robot's 'left_finger', 'right_finger' and the
    'table' exist in every scene)."""
    contact_pairs: Mapping[str, tuple[str, str]] = field(default_factory=dict)
    """The contact predicates the staged reward reads: name -> (geom group, geom group)."""
    orders: tuple[str, ...] = ()
    """Demonstration orders the scripted demonstrator knows besides its default (Insertion: 'A', 'B')."""
    keypose_settings: Mapping[str, Any] = field(default_factory=dict)
    """This task's keypose-extraction settings (fields of :class:`bikc_lite.keyposes.KeyposeConfig`)."""
    keypose_official: Mapping[str, Any] = field(default_factory=dict)
    """The official BiKC code's keypose settings for this task, where they differ from its generic ones."""
    objects_text: str = ""
    """What the object-pose observation holds, in words (for the spaces table)."""
    paper_table1: Mapping[str, tuple[int, ...]] | None = None
    """The paper's Table 1 success (%) per sub-stage, by method title; None when the paper has no such row."""
    replan_step: int | None = None
    """Step at which the demonstrator revises its schedule from what it sees (:meth:`replan`); None: never."""
    edits_scene = False
    """Whether :meth:`edit_scene` changes the MJCF scene (then it is compiled through ``mujoco.MjSpec``)."""

    # -- behaviour (each task module overrides what its task needs) -------------------------------
    def edit_scene(self, spec, mujoco) -> None:
        """Change the scene's ``mujoco.MjSpec`` in place (with :attr:`edits_scene` set)."""

    def staged_reward(self, c: Mapping[str, bool]) -> int:
        """The staged reward 0..4 from the contact predicates ``c`` (:attr:`contact_pairs`)."""
        raise NotImplementedError(f"task {self.name!r} defines no staged reward")

    def reward(self, c: Mapping[str, bool], memory: dict) -> int:
        """The reward of one step; ``memory`` is a dict the task may keep between the steps of an
        episode (emptied at each reset). Default: :meth:`staged_reward`."""
        return self.staged_reward(c)

    def on_reset(self, sim) -> None:
        """Set the task's own parts of the simulator state at a reset (``sim`` is the
        :class:`~bikc_lite.sim.tasks.AlohaTask`, its arms and objects already placed)."""

    def schedule(self, first_obs: Mapping, order: str | None = None):
        """The scripted demonstrator's :class:`~bikc_lite.waypoints.Schedule` from the mocap task's
        first observation (``mocap_pose`` (2, 7), ``object_poses``), in ``order`` (one of :attr:`orders`)."""
        raise NotImplementedError(f"task {self.name!r} has no scripted demonstrator")

    def outcome(self, rewards, object_poses) -> dict:
        """How an evaluation episode ended, for ``diagnose``: ``{"category": ...}`` and what else the task
        measures, from its rewards ``(T,)`` and object poses ``(T, object_dim)`` (or None). Default: 'success',
        or the label of the highest reward level reached."""
        best = int(max(rewards)) if len(rewards) else 0
        return {"category": "success" if best == MAX_REWARD else f"reached: {self.reward_labels[best]}"}

    def replan(self, schedule, obs: Mapping, step: int, sim):
        """A revised schedule at :attr:`replan_step`, from the observation then (default: unchanged)."""
        return schedule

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


TASKS: dict[str, TaskSpec] = {}
"""The registered tasks, by name (the built-in ones register when :mod:`bikc_lite.tasks` is imported)."""
TASK_NAMES: tuple[str, ...] = ()
"""Valid task names, in registration order (:func:`task_names` is always current)."""


def register_task(spec: TaskSpec, *, replace: bool = False) -> TaskSpec:
    """Add ``spec`` to :data:`TASKS` under ``spec.name``; a ValueError when the name is taken
    (unless ``replace``) or not a plain lower-case identifier."""
    global TASK_NAMES
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"register_task expects a TaskSpec, got {type(spec).__name__}")
    if not spec.name.isidentifier() or spec.name != spec.name.lower() or spec.name == "generic":
        raise ValueError(f"a task name must be a lower-case identifier other than 'generic', got {spec.name!r}")
    if spec.name in TASKS and not replace:
        raise ValueError(f"task {spec.name!r} is already registered")
    if len(spec.stage_names) != len(spec.stage_rewards):
        raise ValueError(f"task {spec.name!r}: {len(spec.stage_names)} stage names but {len(spec.stage_rewards)} stage rewards")
    if len(spec.object_ranges) not in (0, len(spec.objects)):
        raise ValueError(f"task {spec.name!r}: {len(spec.object_ranges)} object ranges for {len(spec.objects)} objects")
    TASKS[spec.name] = spec
    TASK_NAMES = tuple(TASKS)
    return spec


def unregister_task(name: str) -> None:
    """Remove a registered task (for tests that register a toy task)."""
    global TASK_NAMES
    TASKS.pop(name, None)
    TASK_NAMES = tuple(TASKS)


def task_names() -> tuple[str, ...]:
    """The registered task names, in order."""
    return tuple(TASKS)


def check_choice(what: str, value, valid) -> str:
    """``value`` when it is one of ``valid``; else a ValueError naming the valid choices."""
    if value not in valid:
        raise ValueError(f"unknown {what} {value!r}; valid: {', '.join(valid)}")
    return value


def task_spec(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``name``; a ValueError naming the valid tasks otherwise."""
    return TASKS[check_choice("task", name, task_names())]


def canonical_task(task: str) -> str:
    """Map a task name (ours, ACT's 'sim_transfer_cube_scripted', a folder name) to ours.

    'generic' (no task) is kept; anything else raises a ValueError naming the valid tasks.
    """
    t = str(task).lower()
    if t == "generic":
        return t
    for name in task_names():
        if name in t or name.split("_")[0] in t:
            return name
    raise ValueError(f"unknown task {task!r}; expected one of {', '.join(task_names())} or 'generic'")


from . import tasks as _builtin_tasks  # noqa: E402,F401  (registers Transfer, Insertion and the conveyor)
