"""Scripted bimanual demonstrations (ACT's recipe) and the ``demos`` command line.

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

Command line: ``python -m bikc_lite demos --task transfer_cube --episodes 50 --seed 0
--out data/demos/transfer_cube [--camera top --image-size 240x320] [--noise 0.01]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from . import tasks as T
from ..utils import check_free_space, data_root

MEET_TRANSFER = np.array([0.0, 0.5, 0.25])
"""Hand-over point of Transfer Cube (world xyz, m)."""
MEET_INSERTION = np.array([0.0, 0.5, 0.15])
"""Meeting point of Insertion (world xyz, m)."""
PEG_LIFT = 0.00715
"""Extra height of the peg arm's meeting waypoints in Insertion (m)."""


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


def make_schedule(task: str, first_obs: dict) -> Schedule:
    """ACT's waypoint schedule for ``task`` from the mocap task's first observation.

    Uses ``first_obs['mocap_pose']`` ``(2, 7)`` (start poses of the two mocap bodies) and
    ``first_obs['object_poses']``. Gripper 0 = closed, 1 = open. Time steps of docs/facts.md Sec. 1.
    """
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
                 noise: float = 0.0):
        if not np.isfinite(noise) or not 0 <= noise <= MAX_NOISE:
            raise ValueError(f"noise must be a number of metres in [0, {MAX_NOISE}], got {noise!r}")
        self.task = task
        self.noise = float(noise)
        self.ee = T.make_task(task, mocap=True)
        self.joint = T.make_task(task, cameras=(camera,) if camera else (), image_size=image_size)
        self.camera = camera

    def ee_rollout(self, seed: int) -> tuple[dict, Schedule, np.ndarray, np.ndarray, np.ndarray]:
        """Steps 1-3: the mocap rollout; returns (first obs, schedule, qpos (T+1,14), ctrl (T+1,4), rewards (T,))."""
        n = self.ee.episode_len
        obs = self.ee.reset(seed)
        first = obs
        sched = make_schedule(self.task, obs)
        plan = sched.action(np.arange(n))
        if self.noise > 0:
            # ACT's option: uniform position noise on both mocap targets at every step.
            rng = np.random.default_rng([int(seed), 7])
            for off in (0, 8):
                plan[:, off:off + 3] += rng.uniform(-self.noise, self.noise, size=(n, 3))
        qpos, ctrl, rewards = [obs["qpos"]], [obs["gripper_ctrl"]], np.zeros(n, dtype=np.int64)
        for t in range(n):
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

    def record(self, seed: int) -> RecordedEpisode:
        """Make one demonstration with ``seed`` (steps 1-4 of the module doc)."""
        first, sched, ee_qpos, ee_ctrl, ee_rewards = self.ee_rollout(seed)
        # NOTE(bikc): ACT replays all 401 EE states as actions and keeps 400; here exactly the 400 stored actions are replayed and scored.
        actions = ee_actions_to_joint(ee_qpos, ee_ctrl)[: self.joint.episode_len]
        return self.replay(seed, actions, first["object_poses"], ee_rewards, sched)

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


# ----------------------------------------------------------------------------- folders
def default_demo_dir(task: str, camera: str | None = None, image_size: tuple[int, int] | None = None) -> Path:
    """``data/demos/<task>`` for state-only demos, ``data/demos/<task>_<camera>_<H>x<W>`` with images."""
    T._check_task(task)
    if camera is None:
        return data_root() / "demos" / task
    h, w = image_size or (240, 320)
    return data_root() / "demos" / f"{task}_{camera}_{h}x{w}"


def parse_image_size(text: str) -> tuple[int, int]:
    """``'240x320'`` -> ``(240, 320)`` (height x width); ValueError otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", str(text))
    if not m:
        raise ValueError(f"image size must look like HEIGHTxWIDTH, e.g. 240x320; got {text!r}")
    return T._check_size((int(m.group(1)), int(m.group(2))))


def _episode_attrs(ep: RecordedEpisode) -> dict:
    return {"task": ep.task, "success": bool(ep.success), "max_reward": ep.max_reward,
            "ee_success": bool(ep.ee_success), "ee_max_reward": int(ep.ee_rewards.max()),
            "noise": ep.noise, "episode_len": len(ep.action)}


def _write(ep: RecordedEpisode, path: Path, overwrite: bool) -> None:
    from ..data import write_episode

    write_episode(path, qpos=ep.qpos, qvel=ep.qvel, action=ep.action, images=ep.images or None,
                  object_poses=ep.object_poses, rewards=ep.rewards, seed=ep.seed, sim=True,
                  extra=_episode_attrs(ep), overwrite=overwrite)


def _settings(task, seed, camera, image_size, noise) -> dict:
    return {"task": task, "seed": int(seed), "camera": camera,
            "image_size": list(image_size) if camera else None, "noise": float(noise)}


def generate_demos(task: str, episodes: int, seed: int, out_dir, *, camera: str | None = None,
                   image_size: tuple[int, int] = (240, 320), noise: float = 0.0, overwrite: bool = False,
                   progress: bool = True, start: int = 0, previous: dict | None = None) -> dict:
    """Record episodes ``start..episodes-1`` (episode i uses seed ``seed + i``) into ``out_dir``.

    Writes ``episode_<i>.hdf5`` files and then ``summary.json``; returns the summary dict.
    ``previous`` is an earlier summary of the same settings whose per-episode lists cover
    episodes ``0..start-1`` (used when extending a folder).
    """
    from ..gl import import_mujoco

    mujoco = import_mujoco()

    from ..utils import write_json
    from .. import __version__

    T._check_task(task)
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    succ = list(previous["success_per_episode"]) if previous else []
    maxr = list(previous["max_reward_per_episode"]) if previous else []
    ee_succ = list(previous.get("ee_success_per_episode", [])) if previous else []
    t0 = time.perf_counter()
    demo = Demonstrator(task, camera=camera, image_size=image_size, noise=noise)
    try:
        from tqdm.auto import tqdm

        bar = tqdm(range(start, episodes), desc=f"demos {task}", unit="ep", disable=not progress)
        for i in bar:
            ep = demo.record(seed + i)
            _write(ep, out / f"episode_{i}.hdf5", overwrite)
            succ.append(bool(ep.success))
            maxr.append(ep.max_reward)
            ee_succ.append(bool(ep.ee_success))
            bar.set_postfix(success=f"{sum(succ)}/{len(succ)}")
    finally:
        demo.close()
    seconds = time.perf_counter() - t0 + (float(previous["seconds"]) if previous else 0.0)
    summary = {
        "task": task, "episodes": int(episodes), "seed": int(seed), "successes": int(sum(succ)),
        "success_per_episode": succ, "max_reward_per_episode": maxr,
        "mujoco_version": mujoco.__version__, "seconds": round(seconds, 3),
        "camera": camera, "image_size": list(image_size) if camera else None, "noise": float(noise),
        "ee_successes": int(sum(ee_succ)), "ee_success_per_episode": ee_succ,
        "stage_success_counts": {s: int(sum(r >= thr for r in maxr))
                                 for s, thr in zip(T.STAGE_NAMES[task], T.STAGE_REWARDS[task])},
        "bikc_lite_version": __version__,
    }
    write_json(out / "summary.json", summary)
    return summary


def read_summary(out_dir) -> dict | None:
    """The folder's ``summary.json`` as a dict, or None when there is none."""
    p = Path(out_dir) / "summary.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p} is not valid JSON ({exc}); delete it or regenerate the folder") from exc


def ensure_demos(task: str, episodes: int, seed: int, out_dir, *, camera: str | None = None,
                 image_size: tuple[int, int] | None = None, noise: float = 0.0,
                 progress: bool = True) -> list[Path]:
    """Paths of ``episodes`` scripted demos in ``out_dir``, generating them only when needed.

    A folder whose ``summary.json`` has the same task, seed, camera, image size and noise is
    reused: its first ``episodes`` files are returned when it holds at least that many,
    otherwise the missing ones (seeds ``seed + i``) are added. A missing or empty folder
    is filled. Any other content (different settings, no summary) is never overwritten:
    FileExistsError says what is there.
    """
    image_size = tuple(image_size) if image_size is not None else (240, 320)
    out = Path(out_dir)
    want = _settings(task, seed, camera, image_size, noise)
    have = read_summary(out)
    if have is None:
        if out.exists() and any(out.iterdir()):
            raise FileExistsError(f"{out} is not empty but has no summary.json (an interrupted run?); "
                                  f"delete it or rerun `python -m bikc_lite demos ... --out {out} --overwrite`")
        generate_demos(task, episodes, seed, out, camera=camera, image_size=image_size, noise=noise,
                       progress=progress)
    else:
        got = {k: have.get(k) for k in want}
        if got.get("image_size") is not None:
            got["image_size"] = list(got["image_size"])
        if got != want:
            raise FileExistsError(f"{out} holds demos made with {got}, but {want} were asked for; "
                                  f"use another folder or regenerate it with --overwrite")
        n_have = int(have["episodes"])
        missing = [i for i in range(min(n_have, episodes)) if not (out / f"episode_{i}.hdf5").is_file()]
        if missing:
            raise FileNotFoundError(f"{out}/summary.json lists {n_have} episodes but episode files "
                                    f"{missing[:5]} are missing; regenerate the folder with --overwrite")
        if n_have < episodes:
            generate_demos(task, episodes, seed, out, camera=camera, image_size=image_size, noise=noise,
                           progress=progress, start=n_have, previous=have)
    return [out / f"episode_{i}.hdf5" for i in range(episodes)]



# ----------------------------------------------------------------------------- replacing a folder
_OURS = re.compile(r"(episode_\d+\.hdf5|summary\.json|\.(episode_\d+\.hdf5|summary\.json)\..*\.tmp)")
"""Files of a demo folder that ``demos --overwrite`` replaces (episodes, the summary, their stale temporaries)."""


def _regenerate(task: str, episodes: int, seed: int, out: Path, **kw) -> dict:
    """``demos --overwrite``: record into a new folder beside ``out``, then swap it in.

    The old episodes and summary stay untouched until every new episode is recorded and
    written; a failure or Ctrl-C before that leaves ``out`` exactly as it was (and removes
    the staging folder). Files in ``out`` that are not demo files are kept.
    """
    import shutil
    import tempfile

    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.new-", dir=out.parent))
    try:
        summary = generate_demos(task, episodes, seed, stage, **kw)
        backup = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        old = [p for p in out.iterdir() if _OURS.fullmatch(p.name)]
        for p in old:
            os.replace(p, backup / p.name)
        try:
            for p in stage.iterdir():
                os.replace(p, out / p.name)
        except BaseException:  # put the old dataset back before reporting the failure
            for p in out.iterdir():
                if _OURS.fullmatch(p.name):
                    p.unlink()
            for p in backup.iterdir():
                os.replace(p, out / p.name)
            raise
        shutil.rmtree(backup, ignore_errors=True)
        return summary
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _episode_bytes(task: str, camera: str | None, size: tuple[int, int]) -> int:
    """A generous estimate of one episode file's size: 4 float64 arrays of 400 x 14, and gzip'd images."""
    n = T.EPISODE_LEN
    low = n * 8 * (14 * 3 + 14 + 1)
    return low + (n * size[0] * size[1] * 3 // 8 if camera else 0)  # images compress about 30x; 8x is safe


# ----------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``python -m bikc_lite demos``."""
    parser.add_argument("--task", required=True, choices=T.TASKS, help="which ALOHA task")
    parser.add_argument("--episodes", type=int, default=None,
                        help="number of episodes (default: the preset's demos.episodes, 50 in lesson and paper)")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of episode 0; episode i uses seed+i (default: the preset's demos.seed, 0)")
    parser.add_argument("--out", default=None,
                        help="output folder (default data/demos/<task>, or <task>_<camera>_<H>x<W> with images)")
    parser.add_argument("--camera", default=None, choices=T.CAMERAS,
                        help="also store images from this camera (default: state only)")
    parser.add_argument("--image-size", default=None,
                        help="HEIGHTxWIDTH of stored images (default: the preset's demos.image_size, 240x320 in lesson)")
    parser.add_argument("--noise", type=float, default=0.0,
                        help=f"uniform +-M metres of noise on the scripted EE positions, at most {MAX_NOISE} (default 0: off)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace episode files and summary.json already in --out")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def main(args: argparse.Namespace) -> int:
    """Run ``demos``: record, write, print ``successes/episodes``; 0 on success.

    Unset options take the ``demos`` section of the preset named by ``$BIKC_LITE_PRESET``
    (:class:`bikc_lite.config.DemoConfig`).
    """
    from ..config import get_preset

    dc = get_preset().demos
    args.episodes = dc.episodes if args.episodes is None else args.episodes
    args.seed = dc.seed if args.seed is None else args.seed
    size = tuple(dc.image_size) if args.image_size is None else parse_image_size(args.image_size)
    if args.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {args.episodes}")
    if args.seed < 0:
        raise ValueError(f"--seed must be non-negative, got {args.seed}")
    if not np.isfinite(args.noise) or not 0 <= args.noise <= MAX_NOISE:
        raise ValueError(f"--noise must be a number of metres in [0, {MAX_NOISE}], got {args.noise}")
    out = Path(args.out) if args.out else default_demo_dir(args.task, args.camera, size)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a folder")
    parent = next(p for p in (out, *out.parents) if p.exists())
    if not parent.is_dir():
        raise NotADirectoryError(f"--out {out}: {parent} is a file, not a folder")
    if args.seed + args.episodes - 1 > 2**32 - 1:
        raise ValueError(f"--seed {args.seed} + {args.episodes} episodes passes the largest seed 2**32 - 1")
    check_free_space(parent, _episode_bytes(args.task, args.camera, size) * args.episodes, f"--out {out}")
    kw = dict(camera=args.camera, image_size=size, noise=args.noise, progress=not args.no_progress)
    if out.is_dir() and any(out.iterdir()):
        if not args.overwrite:
            raise FileExistsError(f"{out} is not empty; pass --overwrite to replace its episodes "
                                  f"and summary.json, or choose another --out")
        s = _regenerate(args.task, args.episodes, args.seed, out, **kw)
    else:
        s = generate_demos(args.task, args.episodes, args.seed, out, **kw)
    stages = ", ".join(f"{k} {v}/{s['episodes']}" for k, v in s["stage_success_counts"].items())
    print(f"{args.task}: {s['successes']}/{s['episodes']} successful replays "
          f"(EE rollouts {s['ee_successes']}/{s['episodes']}; stages: {stages}) "
          f"in {s['seconds']:.1f} s, mujoco {s['mujoco_version']} -> {out}")
    print(f"{s['successes']}/{s['episodes']}")
    return 0
