"""Which arm went first: the grasp order of a bimanual episode, and the mode histogram.

The paper's Cup Insertion (Sec. 5.3) is demonstrated in two ways, left arm first or right
arm first, and asks whether a policy keeps both (mode coverage), collapses to one, or
mixes them (both arms move out at once). In simulation the same question is asked of
Insertion, where each arm takes its own object (the left the socket, the right the peg;
:attr:`bikc_lite.aloha.TaskSpec.arm_objects`) and the demonstrations can take them one at
a time (:meth:`bikc_lite.tasks.insertion.Insertion.order_schedule`).

The mode is read from the episode alone: its object poses ``(T, D)`` and joints ``(T, 14)``.
An arm *takes* its object at the first step ``t`` where the object's height is more than
``lift`` metres above its height at step 0 (a grasp and lift; see below). With ``t_L`` and
``t_R`` the steps at which the left and the right object are taken (a push that tips an
object over can raise its centre too, so a rollout's video is the final word) and the lag
``t_R - t_L``:

- both taken, ``lag > within``: **A** (left first); ``lag < -within``: **B** (right first);
  ``|lag| <= within``: **mixed** (both together);
- one taken: the order of the arm that took its object (the other never did);
- none taken: **neither**.

The same rule applied to when each gripper first opens past ``open_at`` (normalized 0.5)
gives the **reach order**: every script opens a gripper on the way to its object (ACT's script
both at about step 70; the one-arm-first script the first arm at about 45 and the second at
about 130), so it says which arm *set out* first even in an episode where no grasp succeeds. A
policy that moves both arms out at once (the paper's description of BiKC on its two-order task)
is "mixed" in reach order whatever happens to its grasps.

The arm joints themselves are not used: every episode begins with both arms swinging from the
robot's rest pose to the scripted start pose (about 1 rad in the first 20 steps), and a waiting
arm sags slowly under gravity, so "an arm has left" has no clean threshold in joint space.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from .aloha import GRIPPER_INDEX, POSE_DIM, QPOS_DIM, task_spec

MODES = ("A", "B", "mixed", "neither")
"""Mode labels: A = left arm's object taken first, B = right arm's first, mixed = both within
``within`` steps, neither = no object taken."""
LIFT_M = 0.02
"""Height gain (m) over the start at which an object counts as taken."""
OPEN_AT = 0.5
"""Normalized gripper position (0 closed, 1 open) past which a gripper counts as opened."""
WITHIN_STEPS = 30
"""Largest gap (steps, 0.6 s) between the two grasps of a 'mixed' episode. The one-arm-first
demonstrations take their objects 80 steps apart; ACT's script takes both within a few steps."""


@dataclass(frozen=True)
class Mode:
    """The mode of one episode (steps are control steps from 0; None when it never happened)."""

    mode: str
    """One of :data:`MODES`."""
    left_take: int | None
    """First step the left arm's object is more than ``lift`` above its start height."""
    right_take: int | None
    """Same for the right arm's object."""
    reach: str = "neither"
    """The reach order (one of :data:`MODES`): the same rule on the gripper-opening steps."""
    left_open: int | None = None
    """First step the left gripper is more than ``OPEN_AT`` open (None if never)."""
    right_open: int | None = None
    """Same for the right gripper."""

    @property
    def reach_lag(self) -> int | None:
        """``right_open - left_open`` (positive: the left gripper opened first) when both opened."""
        if self.left_open is None or self.right_open is None:
            return None
        return self.right_open - self.left_open

    @property
    def lag(self) -> int | None:
        """``right_take - left_take`` (positive: left first) when both objects were taken."""
        if self.left_take is None or self.right_take is None:
            return None
        return self.right_take - self.left_take

    def to_dict(self) -> dict:
        return {**asdict(self), "lag": self.lag, "reach_lag": self.reach_lag}


def first_step(mask: np.ndarray) -> int | None:
    """Index of the first True in a boolean ``(T,)`` array, or None."""
    mask = np.asarray(mask, dtype=bool)
    return int(np.argmax(mask)) if mask.any() else None


def _object_column(task: str, arm: int) -> int:
    spec = task_spec(task)
    if spec.arm_objects is None:
        raise ValueError(f"task {task!r} has no per-arm objects (arm_objects is None); modes are defined "
                         f"for tasks where each arm takes its own object, e.g. insertion")
    return spec.objects.index(spec.arm_objects[arm]) * POSE_DIM + 2


def order_from_heights(left_z: np.ndarray, right_z: np.ndarray, lift: float = LIFT_M,
                       within: int = WITHIN_STEPS) -> tuple[str, int | None, int | None]:
    """The grasp-order rule on two height traces: ``(mode, t_L, t_R)``.

    ``left_z``, ``right_z``: ``(T,)`` heights (m) of the left and the right arm's objects.
    ``t_L`` is the first step with ``left_z[t] - left_z[0] > lift`` (None if never), ``t_R``
    likewise; the mode follows the module docstring's rule.
    """
    left_z, right_z = np.asarray(left_z, dtype=np.float64), np.asarray(right_z, dtype=np.float64)
    if left_z.ndim != 1 or left_z.shape != right_z.shape or len(left_z) < 1:
        raise ValueError(f"expected two height traces (T,) of the same length, got {left_z.shape} and {right_z.shape}")
    if not lift > 0 or within < 0:
        raise ValueError(f"need lift > 0 and within >= 0; got lift={lift}, within={within}")
    t_l = first_step(left_z - left_z[0] > lift)
    t_r = first_step(right_z - right_z[0] > lift)
    return order_from_times(t_l, t_r, within), t_l, t_r


def order_from_times(t_l: int | None, t_r: int | None, within: int = WITHIN_STEPS) -> str:
    """The mode of two event steps (left, right; None = never) by the module docstring's rule."""
    if t_l is None and t_r is None:
        mode = "neither"
    elif t_r is None:
        mode = "A"
    elif t_l is None:
        mode = "B"
    elif abs(t_r - t_l) <= within:
        mode = "mixed"
    else:
        mode = "A" if t_r > t_l else "B"
    return mode


def classify_mode(qpos: np.ndarray, object_poses: np.ndarray, task: str = "insertion", *,
                  lift: float = LIFT_M, within: int = WITHIN_STEPS) -> Mode:
    """The :class:`Mode` of one episode from its joints ``(T, 14)`` and object poses ``(T, D)``.

    The rules are the module docstring's: the grasp order from the object heights, the reach
    order from the gripper columns of ``qpos``. Raises ValueError on arrays of the wrong shape or a task without per-arm objects.
    """
    # NOTE(bikc): the paper judges the executed mode of Cup Insertion by eye; here it is measured from the objects' heights.
    spec = task_spec(task)
    qpos = np.asarray(qpos, dtype=np.float64)
    poses = np.asarray(object_poses, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != QPOS_DIM or len(qpos) < 1:
        raise ValueError(f"qpos must be (T, {QPOS_DIM}) with T >= 1, got {qpos.shape}")
    if poses.shape != (len(qpos), spec.object_dim):
        raise ValueError(f"object_poses must be (T, {spec.object_dim}) = ({len(qpos)}, {spec.object_dim}) "
                         f"for {task}, got {poses.shape}")
    mode, t_l, t_r = order_from_heights(poses[:, _object_column(task, 0)], poses[:, _object_column(task, 1)],
                                        lift, within)
    o_l, o_r = (first_step(qpos[:, GRIPPER_INDEX[arm]] > OPEN_AT) for arm in ("left", "right"))
    return Mode(mode, t_l, t_r, order_from_times(o_l, o_r, within), o_l, o_r)


def histogram(modes: Sequence[Mode | str]) -> dict[str, int]:
    """Count of each label of :data:`MODES` (all present, zeros included)."""
    labels = [m.mode if isinstance(m, Mode) else m for m in modes]
    bad = sorted(set(labels) - set(MODES))
    if bad:
        raise ValueError(f"unknown mode labels {bad}; expected {', '.join(MODES)}")
    return {m: labels.count(m) for m in MODES}


def mode_report(modes: Sequence[Mode], successes: Sequence[bool]) -> dict:
    """The ``modes`` section of an ``eval --json`` report.

    ``histogram`` (grasp order: counts per label), ``success_by_mode`` (successes per label),
    ``reach_histogram`` (reach order), ``per_episode`` (both labels, the take and opening steps
    and lags of each episode) and the rule's settings.
    """
    if len(modes) != len(successes):
        raise ValueError(f"{len(modes)} modes but {len(successes)} success flags")
    hist = histogram(modes)
    won = {m: sum(bool(s) for x, s in zip(modes, successes) if x.mode == m) for m in MODES}
    reach = histogram([m.reach for m in modes])
    return {"histogram": hist, "success_by_mode": won, "reach_histogram": reach,
            "per_episode": [m.to_dict() for m in modes],
            "rule": {"lift_m": LIFT_M, "within_steps": WITHIN_STEPS, "open_at": OPEN_AT}}
