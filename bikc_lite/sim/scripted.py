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
from typing import Sequence

import numpy as np

from . import tasks as T

MEET_TRANSFER = np.array([0.0, 0.5, 0.25])
"""Hand-over point of Transfer Cube (world xyz, m)."""
MEET_INSERTION = np.array([0.0, 0.5, 0.15])
"""Meeting point of Insertion (world xyz, m)."""
PEG_LIFT = 0.00715
"""Extra height of the peg arm's meeting waypoints in Insertion (m)."""
CONVEYOR_TIMES = {"above": 60, "down": 100, "close": 120, "lift": 150, "over_belt": 190, "lower": 210,
                  "release": 220, "retreat": 250, "home": 320}
"""Steps of the conveyor's left arm: above the box, down, closed, lifted, over the belt, lowered, open, up, back."""
CONVEYOR_PICK_TIMES = {"ready": 170, "plan": 235, "above": 265, "down": 290, "close": 305, "lift": 335}
"""Steps of the conveyor's right arm: waiting over the belt (ready), reading the box (plan), above it,
down on it, closed, lifted; from ``plan`` on every waypoint follows the box's predicted motion."""
CONVEYOR_READY = np.array([0.1, 0.0, 0.16])
"""Where the right arm waits for the box (world x, offset from the belt line in y, z; m)."""


# ----------------------------------------------------------------------------- quaternions
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of two quaternions ``(4,)`` in wxyz order."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def axis_angle_quat(axis: Sequence[float], degrees: float) -> np.ndarray:
    """Unit quaternion ``(4,)`` wxyz of a rotation by ``degrees`` about ``axis``."""
    ax = np.asarray(axis, dtype=np.float64)
    ax = ax / np.linalg.norm(ax)
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * ax])


# ----------------------------------------------------------------------------- waypoints
def interpolate_waypoints(times: np.ndarray, values: np.ndarray, t) -> np.ndarray:
    """Piecewise-linear interpolation of a waypoint schedule.

    times: ``(K,)`` strictly increasing time steps; values: ``(K, D)`` waypoint rows;
    t: a time step or an array ``(T,)``. Between ``times[k] <= t < times[k+1]`` the result
    is ``values[k] + (t - times[k]) / (times[k+1] - times[k]) * (values[k+1] - values[k])``;
    before the first / after the last waypoint it holds the first / last row.
    Returns ``(D,)`` for a scalar ``t``, ``(T, D)`` for an array.
    """
    times = np.asarray(times, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if times.ndim != 1 or values.ndim != 2 or len(times) != len(values) or len(times) < 1:
        raise ValueError(f"expected times (K,) and values (K, D) with the same K >= 1, "
                         f"got {times.shape} and {values.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError(f"waypoint times must be strictly increasing, got {times}")
    tt = np.asarray(t, dtype=np.float64)
    out = np.stack([np.interp(tt.ravel(), times, values[:, j]) for j in range(values.shape[1])], axis=-1)
    return out[0] if tt.ndim == 0 else out.reshape(*tt.shape, values.shape[1])


@dataclass
class Schedule:
    """Waypoints of both arms: ``times`` ``(K,)`` and ``rows`` ``(K, 8)`` = xyz, quat wxyz, gripper."""

    left_times: np.ndarray
    left_rows: np.ndarray
    right_times: np.ndarray
    right_rows: np.ndarray

    def action(self, t) -> np.ndarray:
        """Mocap action(s) at step(s) ``t``: ``(16,)`` or ``(T, 16)`` = [left 8, right 8]."""
        return np.concatenate([interpolate_waypoints(self.left_times, self.left_rows, t),
                               interpolate_waypoints(self.right_times, self.right_rows, t)], axis=-1)


def _rows(points):
    times = np.array([p[0] for p in points], dtype=np.float64)
    rows = np.array([np.concatenate([p[1], p[2], [p[3]]]) for p in points], dtype=np.float64)
    return times, rows


ORDERS = ("A", "B")
"""Insertion's one-arm-first orders: A = the left arm takes the socket first, B = the right arm the peg first."""


def check_order(task: str, order: str | None) -> str | None:
    """``order`` when valid for ``task``: None (ACT's schedule, both arms together), or for
    Insertion 'A' or 'B' (:func:`insertion_order_schedule`); a ValueError otherwise."""
    if order is None:
        return None
    if order not in ORDERS:
        raise ValueError(f"unknown demonstration order {order!r}; expected one of {', '.join(ORDERS)} "
                         f"(or none for both arms together)")
    if task != "insertion":
        raise ValueError(f"demonstration orders exist for insertion only, not {task!r}")
    return order


def make_schedule(task: str, first_obs: dict, order: str | None = None) -> Schedule:
    """ACT's waypoint schedule for ``task`` from the mocap task's first observation.

    Uses ``first_obs['mocap_pose']`` ``(2, 7)`` (start poses of the two mocap bodies) and
    ``first_obs['object_poses']``. Gripper 0 = closed, 1 = open. Time steps of docs/facts.md Sec. 1.
    ``order`` 'A' or 'B' (Insertion only) gives :func:`insertion_order_schedule` instead,
    where one arm takes its object before the other moves.
    """
    if check_order(task, order) is not None:
        return insertion_order_schedule(first_obs, order)
    if task == "conveyor":
        return conveyor_schedule(first_obs)
    init_l, init_r = np.asarray(first_obs["mocap_pose"], dtype=np.float64)
    obj = np.asarray(first_obs["object_poses"], dtype=np.float64)
    p_l, q_l, p_r, q_r = init_l[:3], init_l[3:], init_r[:3], init_r[3:]
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    if task == "transfer_cube":
        cube, meet = obj[:3], MEET_TRANSFER
        q_pick = quat_mul(q_r, axis_angle_quat([0, 1, 0], -60))
        q_meet_l = axis_angle_quat([1, 0, 0], 90)
        left = [(0, p_l, q_l, 0), (100, meet + [-0.1, 0, -0.02], q_meet_l, 1),
                (260, meet + [0.02, 0, -0.02], q_meet_l, 1), (310, meet + [0.02, 0, -0.02], q_meet_l, 0),
                (360, meet + [-0.1, 0, -0.02], ident, 0), (400, meet + [-0.1, 0, -0.02], ident, 0)]
        right = [(0, p_r, q_r, 0), (90, cube + [0, 0, 0.08], q_pick, 1),
                 (130, cube + [0, 0, -0.015], q_pick, 1), (170, cube + [0, 0, -0.015], q_pick, 0),
                 (200, meet + [0.05, 0, 0], q_pick, 0), (220, meet, q_pick, 0), (310, meet, q_pick, 1),
                 (360, meet + [0.1, 0, 0], q_pick, 1), (400, meet + [0.1, 0, 0], q_pick, 1)]
    elif task == "insertion":
        peg, socket, meet = obj[:3], obj[7:10], MEET_INSERTION
        q_peg = quat_mul(q_r, axis_angle_quat([0, 1, 0], -60))
        q_sock = quat_mul(q_r, axis_angle_quat([0, 1, 0], 60))  # ACT starts both from the right arm's quat
        lift = np.array([0, 0, PEG_LIFT])
        left = [(0, p_l, q_l, 0), (120, socket + [0, 0, 0.08], q_sock, 1),
                (170, socket + [0, 0, -0.03], q_sock, 1), (220, socket + [0, 0, -0.03], q_sock, 0),
                (285, meet + [-0.1, 0, 0], q_sock, 0), (340, meet + [-0.05, 0, 0], q_sock, 0),
                (400, meet + [-0.05, 0, 0], q_sock, 0)]
        right = [(0, p_r, q_r, 0), (120, peg + [0, 0, 0.08], q_peg, 1),
                 (170, peg + [0, 0, -0.03], q_peg, 1), (220, peg + [0, 0, -0.03], q_peg, 0),
                 (285, meet + [0.1, 0, 0] + lift, q_peg, 0), (340, meet + [0.05, 0, 0] + lift, q_peg, 0),
                 (400, meet + [0.05, 0, 0] + lift, q_peg, 0)]
    else:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(T.TASKS)}")
    lt, lr = _rows(left)
    rt, rr = _rows(right)
    return Schedule(lt, lr, rt, rr)


def conveyor_schedule(first_obs: dict) -> Schedule:
    """The conveyor's left arm in full, and the right arm up to the moment it reads the box.

    Left arm: above the box (step 60), down (100), closed (120), lifted 10 cm (150), carried
    straight back in y over the belt (190), lowered until the box's bottom is 5 mm above the
    belt (210), opened (220), raised (250) and brought back to its start pose (320). The
    right arm waits over the belt at :data:`CONVEYOR_READY` with its gripper open (170 to
    235); the rest of its schedule depends on where the box is then and is made by
    :func:`conveyor_pick`. Grasp offsets and orientations are Transfer Cube's (mirrored for
    the left arm, as Insertion's socket grasp).
    """
    from .tasks import BELT_TOP, BELT_Y
    init_l, init_r = np.asarray(first_obs["mocap_pose"], dtype=np.float64)
    box = np.asarray(first_obs["object_poses"], dtype=np.float64)[:3]
    q_left = quat_mul(init_r[3:], axis_angle_quat([0, 1, 0], 60))
    q_right = quat_mul(init_r[3:], axis_angle_quat([0, 1, 0], -60))
    c = CONVEYOR_TIMES
    grasp = box + [0, 0, -0.015]  # the box spawns 3 cm above the table; the end-effector point sits 1.5 cm above its centre
    over = np.array([box[0], BELT_Y, grasp[2] + 0.10])
    lower = np.array([box[0], BELT_Y, BELT_TOP + 0.02 + 0.005 + 0.015])
    left = [(0, init_l[:3], init_l[3:], 0), (c["above"], box + [0, 0, 0.08], q_left, 1),
            (c["down"], grasp, q_left, 1), (c["close"], grasp, q_left, 0),
            (c["lift"], grasp + [0, 0, 0.10], q_left, 0), (c["over_belt"], over, q_left, 0),
            (c["lower"], lower, q_left, 0), (c["release"], lower, q_left, 1),
            (c["retreat"], lower + [0, 0, 0.10], q_left, 1), (c["home"], init_l[:3], init_l[3:], 1),
            (400, init_l[:3], init_l[3:], 1)]
    ready = CONVEYOR_READY + [0, BELT_Y, 0]
    p = CONVEYOR_PICK_TIMES
    right = [(0, init_r[:3], init_r[3:], 0), (p["ready"], ready, q_right, 1), (p["plan"], ready, q_right, 1)]
    lt, lr = _rows(left)
    rt, rr = _rows(right)
    return Schedule(lt, lr, rt, rr)


def conveyor_pick(sched: Schedule, box_pose: np.ndarray, t_now: int, belt_speed: float) -> Schedule:
    """The right arm's pick of the moving box, planned at step ``t_now`` from the box's pose then.

    box_pose: ``(7,)`` the box's pose at ``t_now``. The box rides the belt at ``belt_speed``
    m/s along +x, so at step t it will be at x(t) = x_now + belt_speed * (t - t_now) * DT;
    every waypoint of the pick (above, down, closed, lifted: :data:`CONVEYOR_PICK_TIMES`) is
    placed at the predicted position of its own step, and because the schedule interpolates
    linearly between waypoints the gripper moves with the box in between. After the lift
    it holds. Returns a new schedule: the left arm and the right arm's rows before ``t_now``
    are kept.
    """
    from .tasks import DT
    box = np.asarray(box_pose, dtype=np.float64)[:3]
    q = sched.right_rows[-1, 3:7]
    p = CONVEYOR_PICK_TIMES

    def at(step, dz):
        return box + [belt_speed * (step - t_now) * DT, 0, dz]

    keep = sched.right_times <= t_now
    rows = [(t, r[:3], r[3:7], r[7]) for t, r in zip(sched.right_times[keep], sched.right_rows[keep])]
    rows += [(p["above"], at(p["above"], 0.07), q, 1), (p["down"], at(p["down"], 0.015), q, 1),
             (p["close"], at(p["close"], 0.015), q, 0), (p["lift"], at(p["lift"], 0.12), q, 0),
             (400, at(p["lift"], 0.12), q, 0)]
    rt, rr = _rows(rows)
    return Schedule(sched.left_times, sched.left_rows, rt, rr)


ORDER_TIMES = (245, 290, 340)
"""Steps at which both objects are held, meet and are inserted in :func:`insertion_order_schedule`."""
PICK_TIMES = (70, 120, 140, 165)
"""Steps after its start at which an arm is above its object, down, closed and lifted."""
SECOND_ARM_START = 80
"""Step from which the second arm of a one-arm-first Insertion may leave its start pose."""


def insertion_order_schedule(first_obs: dict, order: str) -> Schedule:
    """Insertion done one arm at a time, in ``order`` 'A' (left/socket first) or 'B' (right/peg first).

    The first arm approaches its object (above it at step 70), descends (120), closes
    (140) and lifts it 8 cm (165), then holds it there; the second arm leaves its start
    pose at step 90 and does the same 80 steps later (closed at 220, lifted at 245). From
    step 245 both carry their objects to the meeting point (290) and insert (340), as in
    ACT's schedule, holding until 400. The grasps are 80 steps (1.6 s) apart, so the
    order is plain in every demonstration. Same grasp offsets and orientations as
    :func:`make_schedule`'s Insertion.

    The timings were tuned on the replayed joint-space episodes: a faster descent tips the
    socket in the closing gripper, and a longer hold lets it slip. With these, 299 of 300
    replays succeed (both orders on seeds 0-49, 1000-1049 and 5000-5049).
    """
    # NOTE(bikc): the paper's two-order task is Cup Insertion on its real robot (teleoperated demos); here simulated Insertion is scripted one arm at a time, approaching faster than ACT's script so both grasps fit in 400 steps.
    check_order("insertion", order)
    init_l, init_r = np.asarray(first_obs["mocap_pose"], dtype=np.float64)
    obj = np.asarray(first_obs["object_poses"], dtype=np.float64)
    peg, socket, meet = obj[:3], obj[7:10], MEET_INSERTION
    q_peg = quat_mul(init_r[3:], axis_angle_quat([0, 1, 0], -60))
    q_sock = quat_mul(init_r[3:], axis_angle_quat([0, 1, 0], 60))
    lift = np.array([0, 0, PEG_LIFT])
    down, above, held = np.array([0, 0, -0.03]), np.array([0, 0, 0.08]), np.array([0, 0, 0.05])

    def pick(start, obj_xyz, q, t0):
        # (time, xyz, quat, gripper) rows of one arm's grasp and lift, beginning at t0
        ta, td, tc, tl = (t0 + t for t in PICK_TIMES)
        return [(ta, obj_xyz + above, q, 1), (td, obj_xyz + down, q, 1),
                (tc, obj_xyz + down, q, 0), (tl, obj_xyz + held, q, 0)]

    def finish(side, q, extra):
        sign = -1 if side == "left" else 1
        t_both, t_meet, t_in = ORDER_TIMES
        return [(t_both, None, q, 0), (t_meet, meet + [sign * 0.1, 0, 0] + extra, q, 0),
                (t_in, meet + [sign * 0.05, 0, 0] + extra, q, 0), (400, meet + [sign * 0.05, 0, 0] + extra, q, 0)]

    first_left = order == "A"
    t_l, t_r = (0, SECOND_ARM_START) if first_left else (SECOND_ARM_START, 0)
    left = [(0, init_l[:3], init_l[3:], 0)] + ([(t_l + 10, init_l[:3], init_l[3:], 0)] if t_l else [])
    left += pick(init_l[:3], socket, q_sock, t_l)
    right = [(0, init_r[:3], init_r[3:], 0)] + ([(t_r + 10, init_r[:3], init_r[3:], 0)] if t_r else [])
    right += pick(init_r[:3], peg, q_peg, t_r)
    for rows, side, q, extra in ((left, "left", q_sock, 0), (right, "right", q_peg, lift)):
        tail = finish(side, q, extra)
        tail[0] = (ORDER_TIMES[0], rows[-1][1], q, 0)  # hold the lifted object until the second arm has lifted its own
        rows.extend(p for p in tail if p[0] > rows[-1][0])
    lt, lr = _rows(left)
    rt, rr = _rows(right)
    return Schedule(lt, lr, rt, rr)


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
        replan = CONVEYOR_PICK_TIMES["plan"] if self.task == "conveyor" else None
        qpos, ctrl, rewards = [obs["qpos"]], [obs["gripper_ctrl"]], np.zeros(n, dtype=np.int64)
        for t in range(n):
            if t == replan:  # the conveyor's right arm plans its pick from where the box is now
                sched = conveyor_pick(sched, obs["object_poses"], t, self.ee.belt_speed)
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
