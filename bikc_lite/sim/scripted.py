"""Scripted bimanual demonstrations (ACT's recipe): waypoint schedules and the demonstrator.

How one demonstration is made (paper Sec. 5.1 uses ACT's 50 scripted episodes per task):

1. Reset the end-effector (mocap) task with the episode's seed; from the first
   observation (mocap poses, object poses) build one waypoint schedule per arm:
   ``(time step, xyz, quaternion wxyz, gripper)`` rows.
2. Follow the schedule for 400 steps, linearly interpolating position, quaternion
   (component-wise) and gripper between waypoints (:func:`interpolate_waypoints`),
   optionally with uniform position noise.
3. The EE rollout's joint positions, with each gripper entry replaced by the *commanded*
   normalized gripper value, become the joint-space action sequence ``(400, 14)``.
4. Replay those actions in the joint-space task from the same initial state; the
   replay's observations and actions are the dataset, and its staged reward decides
   success (reward 4 at some step). Every episode is kept, successful or not (as ACT).

Demo folders on disk and the ``demos`` command line are :mod:`bikc_lite.sim.demos`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import tasks as T

from ..aloha import task_spec
from ..waypoints import Schedule, axis_angle_quat, interpolate_waypoints, quat_mul  # noqa: F401  (part of the API)


def check_order(task: str, order: str | None) -> str | None:
    """``order`` when valid for ``task``: None (the task's default schedule; Insertion: ACT's, both
    arms together), or one of the task's ``orders`` (Insertion: 'A', 'B'); a ValueError otherwise."""
    if order is None:
        return None
    orders = task_spec(task).orders
    if not orders:
        known = [n for n in _names_with_orders()]
        raise ValueError(f"demonstration orders exist for {', '.join(known) or 'no task'} only, not {task!r}")
    if order not in orders:
        raise ValueError(f"unknown demonstration order {order!r}; expected one of {', '.join(orders)} "
                         f"(or none for both arms together)")
    return order


def _names_with_orders() -> list[str]:
    from ..aloha import TASKS
    return [n for n, s in TASKS.items() if s.orders]


def make_schedule(task: str, first_obs: dict, order: str | None = None) -> Schedule:
    """The scripted waypoint schedule of ``task`` from the mocap task's first observation
    (the task's ``TaskSpec.schedule``; ACT's for Transfer and Insertion).

    Uses ``first_obs['mocap_pose']`` ``(2, 7)`` (start poses of the two mocap bodies) and
    ``first_obs['object_poses']``. Gripper 0 = closed, 1 = open. ``order`` (one of the task's
    ``orders``; Insertion: 'A' or 'B') gives a schedule where one arm takes its object before the
    other moves.
    """
    return task_spec(task).schedule(first_obs, check_order(task, order))


# ----------------------------------------------------------------------------- one episode
@dataclass
class RecordedEpisode:
    """One scripted demonstration (the joint-space replay), ``T = 400`` steps.

    ``qpos``/``qvel`` ``(T, 14)`` observations before each action, ``action`` ``(T, 14)``,
    ``object_poses`` ``(T, D)``, ``rewards`` ``(T,)`` (reward after action t), ``images``
    {camera: (T, H, W, 3) uint8}, ``ee_rewards`` ``(T,)`` of the EE rollout, and the
    mocap schedule that produced it.
    """

    task: str
    seed: int
    qpos: np.ndarray
    qvel: np.ndarray
    action: np.ndarray
    object_poses: np.ndarray
    rewards: np.ndarray
    ee_rewards: np.ndarray
    schedule: Schedule
    noise: float = 0.0
    images: dict = field(default_factory=dict)
    order: str | None = None
    """Insertion's demonstrated order ('A' left first, 'B' right first), None for both arms together."""
    belt_speed: float | None = None
    """The belt's speed (m/s) on a task with a belt (conveyor), None on the others."""

    @property
    def max_reward(self) -> int:
        return int(self.rewards.max())

    @property
    def success(self) -> bool:
        return self.max_reward == T.MAX_REWARD

    @property
    def ee_success(self) -> bool:
        return int(self.ee_rewards.max()) == T.MAX_REWARD


MAX_NOISE = 0.05
"""Largest scripted-position noise (m): ACT's option is about 0.01; beyond a few cm the grasps miss."""


class UnstableSimulation(ValueError):
    """The physics blew up while recording; the episode is not stored."""


class Demonstrator:
    """Records scripted episodes of one task, reusing its two simulators between episodes."""

    def __init__(self, task: str, *, camera: str | None = None, image_size: tuple[int, int] = (240, 320),
                 noise: float = 0.0, order: str | None = None, belt_speed: float | None = None):
        if not np.isfinite(noise) or not 0 <= noise <= MAX_NOISE:
            raise ValueError(f"noise must be a number of metres in [0, {MAX_NOISE}], got {noise!r}")
        self.task = task
        self.order = check_order(task, order)
        self.noise = float(noise)
        self.ee = T.make_task(task, mocap=True, belt_speed=belt_speed)
        self.joint = T.make_task(task, cameras=(camera,) if camera else (), image_size=image_size,
                                 belt_speed=belt_speed)
        self.camera = camera

    def ee_rollout(self, seed: int, order: str | None = None) -> tuple[dict, Schedule, np.ndarray, np.ndarray, np.ndarray]:
        """Steps 1-3: the mocap rollout; returns (first obs, schedule, qpos (T+1,14), ctrl (T+1,4), rewards (T,)).

        ``order`` overrides the demonstrator's order for this episode (see :func:`make_schedule`).
        """
        n = self.ee.episode_len
        obs = self.ee.reset(seed)
        first = obs
        sched = make_schedule(self.task, obs, check_order(self.task, order) or self.order)
        noise = np.zeros((n, 16))
        if self.noise > 0:
            # ACT's option: uniform position noise on both mocap targets at every step.
            rng = np.random.default_rng([int(seed), 7])
            for off in (0, 8):
                noise[:, off:off + 3] = rng.uniform(-self.noise, self.noise, size=(n, 3))
        plan = sched.action(np.arange(n)) + noise
        spec = task_spec(self.task)
        replan = spec.replan_step
        qpos, ctrl, rewards = [obs["qpos"]], [obs["gripper_ctrl"]], np.zeros(n, dtype=np.int64)
        for t in range(n):
            if t == replan:  # e.g. the conveyor's right arm plans its pick from where the box is now
                sched = spec.replan(sched, obs, t, self.ee)
                plan[t:] = sched.action(np.arange(t, n)) + noise[t:]
            obs, rewards[t] = self.ee.step(plan[t])
            qpos.append(obs["qpos"])
            ctrl.append(obs["gripper_ctrl"])
        self._check_stable(self.ee, seed, "end-effector rollout")
        return first, sched, np.array(qpos), np.array(ctrl), rewards

    @staticmethod
    def _check_stable(sim, seed: int, what: str) -> None:
        why = sim.unstable()
        if why:
            raise UnstableSimulation(f"{sim.name} seed {seed}: the physics became unstable in the {what} ({why}); "
                                     f"the episode is not stored (lower --noise?)")

    def record(self, seed: int, order: str | None = None) -> RecordedEpisode:
        """Make one demonstration with ``seed`` (steps 1-4 of the module doc), in ``order``
        ('A'/'B', Insertion only; default: the demonstrator's)."""
        order = check_order(self.task, order) or self.order
        first, sched, ee_qpos, ee_ctrl, ee_rewards = self.ee_rollout(seed, order)
        # NOTE(bikc): ACT replays all 401 EE states as actions and keeps 400; here exactly the 400 stored actions are replayed and scored.
        actions = ee_actions_to_joint(ee_qpos, ee_ctrl)[: self.joint.episode_len]
        ep = self.replay(seed, actions, first["object_poses"], ee_rewards, sched)
        ep.order = order
        ep.belt_speed = self.joint.belt_speed if task_spec(self.task).belt_speed else None
        return ep

    def replay(self, seed, actions, object_poses, ee_rewards, sched) -> RecordedEpisode:
        """Step 4: replay ``actions`` ``(T, 14)`` in the joint-space task from the same start."""
        n = len(actions)
        obs = self.joint.reset(seed, object_poses=object_poses)
        qpos, qvel, poses = np.empty((n, 14)), np.empty((n, 14)), np.empty((n, self.joint.object_dim))
        images = {c: None for c in self.joint.cameras}
        rewards = np.zeros(n, dtype=np.int64)
        for t in range(n):
            qpos[t], qvel[t], poses[t] = obs["qpos"], obs["qvel"], obs["object_poses"]
            for c, img in obs.get("images", {}).items():
                if images[c] is None:
                    images[c] = np.empty((n, *img.shape), dtype=np.uint8)
                images[c][t] = img
            obs, rewards[t] = self.joint.step(actions[t], images=t < n - 1)
        self._check_stable(self.joint, seed, "joint-space replay")
        return RecordedEpisode(self.task, int(seed), qpos, qvel, np.asarray(actions, dtype=np.float64), poses,
                           rewards, ee_rewards, sched, self.noise, {c: v for c, v in images.items()})

    def close(self):
        self.ee.close()
        self.joint.close()


def ee_actions_to_joint(ee_qpos: np.ndarray, ee_ctrl: np.ndarray) -> np.ndarray:
    """Joint-space actions from an EE rollout (step 3).

    ee_qpos: ``(N, 14)`` observed joint positions; ee_ctrl: ``(N, 4)`` the finger commands
    ``[left+, left-, right+, right-]`` in force at each of those observations. Returns
    ``(N, 14)``: the joint positions with the gripper entries replaced by the commanded,
    normalized gripper values.
    """
    a = np.array(ee_qpos, dtype=np.float64)
    ctrl = np.asarray(ee_ctrl, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 14 or ctrl.shape != (len(a), 4):
        raise ValueError(f"expected ee_qpos (N, 14) and ee_ctrl (N, 4), got {a.shape} and {ctrl.shape}")
    a[:, 6] = T.normalize_gripper_position(ctrl[:, 0])
    a[:, 13] = T.normalize_gripper_position(ctrl[:, 2])
    return a


def record_episode(task: str, seed: int, *, camera: str | None = None,
                   image_size: tuple[int, int] = (240, 320), noise: float = 0.0) -> RecordedEpisode:
    """One scripted demonstration of ``task`` with ``seed`` (builds fresh simulators)."""
    demo = Demonstrator(task, camera=camera, image_size=image_size, noise=noise)
    try:
        return demo.record(seed)
    finally:
        demo.close()
