"""The ALOHA simulation tasks: ACT's Transfer Cube and Insertion (paper Sec. 5.1, Fig. 4) and a
simulated version of the paper's real-world conveyor task (Sec. 5.2, Table 2).

Everything task-specific (scene file and edits, object ranges, contact groups, staged reward,
belt) comes from the task's :class:`~bikc_lite.aloha.TaskSpec` (:mod:`bikc_lite.tasks`); this
module is the task-agnostic simulator.

The physics comes from the MJCF assets shipped by the installed ``gym-aloha`` package
(loaded from the package folder, never copied). Each task exists in two variants:

- joint space (``mocap=False``): what policies control. Action ``(14,)`` =
  ``[left 6 joint angles, left gripper, right 6 joint angles, right gripper]``, gripper
  values normalized (0 closed, 1 open), absolute position targets of the position
  actuators, 50 Hz (10 physics substeps of 2 ms);
- end effector (``mocap=True``): what the scripted demonstrator controls. Action
  ``(16,)`` = ``[left xyz, left quat wxyz, left gripper, right xyz, right quat wxyz,
  right gripper]``; each gripper body is welded to a mocap body that follows the pose.

The staged reward 0..4 has ACT's meaning (contacts of one finger per gripper, the object
and the table); success = reward 4 at some step. Observations are ``qpos (14,)``,
``qvel (14,)``, ``object_poses (7,)`` or ``(14,)`` and, only when asked, camera images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from ..gl import configure_default_backend, import_mujoco

configure_default_backend()
mujoco = import_mujoco()  # after the GL backend is chosen; a clear error when that backend is missing
import numpy as np  # noqa: E402

from ..aloha import DT, MAX_REWARD, TABLE_HEIGHT, check_choice, task_names, task_spec  # noqa: E402,F401  (re-exported)
from .scene import (  # noqa: E402,F401  (the robot and its scenes; re-exported)
    CAMERAS, EPISODE_LEN, N_SUBSTEPS, spaces_table, GRIPPER_POSITION_CLOSE, GRIPPER_POSITION_OPEN, START_ARM_POSE, WELD_TORQUESCALE, _check_task, _compiled,
    asset_dir, ee_point_in_gripper_frame, ee_positions, load_model, normalize_gripper_position,
    normalize_gripper_velocity, qpos14_from_raw, qpos_raw_from14, unnormalize_gripper_position,
)
_IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])
_ROBOT_GEOMS = {"left_finger": ("vx300s_left/10_left_gripper_finger",),
                "right_finger": ("vx300s_right/10_right_gripper_finger",), "table": ("table",)}
"""Geom groups every scene has (a task adds its objects' in ``TaskSpec.contact_geoms``)."""
_BAD_STATE_WARNINGS = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC", "mjWARN_BADCTRL")
from ..aloha import MAX_JOINT_ABS  # noqa: E402


def sample_object_poses(name: str, seed: int) -> np.ndarray:
    """Object pose(s) of an episode, drawn from ``seed`` alone in the task's ranges (ACT's for its tasks).

    Returns ``(7 * objects,)``: per object xyz drawn uniformly from its range
    (``TaskSpec.object_ranges``, in order), then the identity quaternion wxyz; for example
    ``(7,)`` (cube) for transfer_cube and ``(14,)`` (peg, then socket) for insertion.
    """
    # NOTE(bikc): seeded reset (ACT draws from the global RNG): RandomState(seed).uniform in gym-aloha's order, so seeds match LeRobot's envs.
    _check_task(name)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.RandomState(int(seed))
    parts = []
    for low, high in task_spec(name).object_ranges:
        parts += [rng.uniform(np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)), _IDENTITY_QUAT]
    return np.concatenate(parts)


@dataclass(frozen=True)
class Physics:
    """The raw MuJoCo objects behind a task."""

    model: mujoco.MjModel
    data: mujoco.MjData


# ----------------------------------------------------------------------------- the task
class AlohaTask:
    """One ALOHA task (joint-space or mocap variant) on plain ``mujoco`` bindings.

    Use :func:`make_task`. Attributes: ``name``, ``mocap``, ``model``, ``data``,
    ``physics``, ``stage_names``, ``stage_rewards``, ``max_reward`` (4), ``episode_len``
    (400), ``dt`` (0.02 s), ``n_substeps`` (10), ``action_dim`` (14 or 16),
    ``object_dim`` (7 or 14), ``cameras`` (images put into every observation),
    ``image_size`` ((H, W) of those images) and ``belt_speed`` (m/s; 0 without a belt).
    """

    def __init__(self, name: str, *, mocap: bool = False, cameras: Sequence[str] = (),
                 image_size: tuple[int, int] = (240, 320), shadows: bool = False,
                 multisample: bool = False, belt_speed: float | None = None):
        self.name = _check_task(name)
        self.spec = task_spec(name)
        self.belt_speed = check_belt_speed(name, belt_speed)
        self.mocap = bool(mocap)
        self.model = load_model(name, self.mocap)
        self.data = mujoco.MjData(self.model)
        self.physics = Physics(self.model, self.data)
        self.stage_names = self.spec.stage_names
        self.stage_rewards = self.spec.stage_rewards
        self.reward_labels = self.spec.reward_labels
        self.max_reward = MAX_REWARD
        self.episode_len = self.spec.episode_len
        self.dt = DT
        self.n_substeps = N_SUBSTEPS
        self.action_dim = 16 if self.mocap else 14
        self.object_dim = self.spec.object_dim
        self.cameras = tuple(self._check_camera(c) for c in cameras)
        self.image_size = _check_size(image_size)
        if not shadows:
            # NOTE(bikc): shadows and 4x MSAA off by default (ACT has both): ~8x faster CPU rendering, ~2/255 mean pixel change; switchable.
            self.model.vis.quality.shadowsize = 0
        if not multisample:
            self.model.vis.quality.offsamples = 0
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._seed: int | None = None
        self.steps = 0
        self.memory: dict = {}
        """What the task's reward keeps between the steps of an episode (emptied at each reset)."""
        m = self.model
        self._geoms = {group: np.array([self._id(mujoco.mjtObj.mjOBJ_GEOM, g) for g in names])
                       for group, names in {**_ROBOT_GEOMS, **self.spec.contact_geoms}.items()}
        self._gripper_links = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"vx300s_{s}/gripper_link")
                               for s in ("left", "right")]

    # -- helpers ------------------------------------------------------------------
    def _id(self, kind, name: str) -> int:
        i = mujoco.mj_name2id(self.model, kind, name)
        if i < 0:
            raise ValueError(f"task {self.name!r}: the scene has no {kind.name[6:].lower()} named {name!r}")
        return int(i)

    def joint_qpos(self, joint: str) -> int:
        """Index in ``data.qpos`` of a (1-D) joint of the scene, by name."""
        return int(self.model.jnt_qposadr[self._id(mujoco.mjtObj.mjOBJ_JOINT, joint)])

    def joint_dof(self, joint: str) -> int:
        """Index in ``data.qvel`` of a (1-D) joint of the scene, by name."""
        return int(self.model.jnt_dofadr[self._id(mujoco.mjtObj.mjOBJ_JOINT, joint)])

    def actuator(self, name: str) -> int:
        """Index in ``data.ctrl`` of an actuator of the scene, by name."""
        return self._id(mujoco.mjtObj.mjOBJ_ACTUATOR, name)

    def _check_camera(self, camera: str) -> str:
        if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise ValueError(f"unknown camera {camera!r}; expected one of {', '.join(CAMERAS)}")
        return camera

    @property
    def seed(self) -> int | None:
        """Seed of the current episode (None before the first reset or after set_state)."""
        return self._seed

    @property
    def object_poses(self) -> np.ndarray:
        """Current object pose(s) ``(7,)`` or ``(14,)``: xyz + quat wxyz per object."""
        return self.data.qpos[16:16 + self.object_dim].copy()

    # -- reset / step -------------------------------------------------------------
    def reset(self, seed: int, *, object_poses: np.ndarray | None = None) -> dict:
        """Start an episode: arms at the start pose, objects drawn from ``seed``; return the observation.

        ``object_poses`` ``(7,)``/``(14,)`` overrides the sampled poses (e.g. to replay an
        episode recorded elsewhere). The same seed always gives the same episode.
        """
        poses = sample_object_poses(self.name, seed) if object_poses is None else \
            _check_array("object_poses", object_poses, (self.object_dim,))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:16] = START_ARM_POSE
        d.qpos[16:16 + self.object_dim] = poses
        if self.mocap:
            # ACT's convention: each mocap body starts at its gripper_link's position in the
            # start pose with identity orientation; the weld then settles in the first steps.
            mujoco.mj_kinematics(m, d)
            d.mocap_pos[:] = d.xpos[self._gripper_links]
            d.mocap_quat[:] = _IDENTITY_QUAT
            d.ctrl[:4] = [GRIPPER_POSITION_CLOSE, -GRIPPER_POSITION_CLOSE] * 2
        else:
            d.ctrl[:16] = START_ARM_POSE
        self.spec.on_reset(self)
        self.memory = {}
        mujoco.mj_forward(m, d)
        self._seed = int(seed)
        self.steps = 0
        return self.observation()

    def apply_action(self, action: np.ndarray) -> None:
        """Write ``action`` ((14,) joint or (16,) mocap, see the module doc) into ctrl / mocap."""
        a = _check_array("action", action, (self.action_dim,))
        d = self.data
        if self.mocap:
            for arm, off in ((0, 0), (1, 8)):
                d.mocap_pos[arm] = a[off:off + 3]
                d.mocap_quat[arm] = a[off + 3:off + 7]
            gl, gr = unnormalize_gripper_position(a[7]), unnormalize_gripper_position(a[15])
            d.ctrl[:4] = [gl, -gl, gr, -gr]
        else:
            d.ctrl[:16] = qpos_raw_from14(a)

    def step(self, action: np.ndarray, *, images: bool = True) -> tuple[dict, int]:
        """Apply ``action`` for one control step (10 substeps); return ``(obs, reward)``.

        Stepping matches dm_control's ``Physics.step``: ``mj_step2``, ``n-1`` full steps,
        then ``mj_step1`` so that contacts and positions describe the new state when the
        reward and observation are read. ``images=False`` skips the task's cameras.
        """
        self.apply_action(action)
        m, d = self.model, self.data
        mujoco.mj_step2(m, d)
        mujoco.mj_step(m, d, self.n_substeps - 1)
        mujoco.mj_step1(m, d)
        self.steps += 1
        return self.observation(cameras=None if images else ()), self.reward()

    def unstable(self) -> str | None:
        """Why the physics has blown up since the last reset, or None when it has not.

        Unstable means MuJoCo warned about a NaN/inf/huge position, velocity, acceleration or
        control, or the state is not finite, or an arm joint left +-``MAX_JOINT_ABS`` rad.
        """
        d = self.data
        for name in _BAD_STATE_WARNINGS:
            n = int(d.warning[int(getattr(mujoco.mjtWarning, name))].number)
            if n:
                return f"MuJoCo warned {n} time(s): {name[len('mjWARN_'):]} (NaN, inf or huge value)"
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return "the state holds NaN or inf"
        arm = np.abs(np.concatenate([d.qpos[0:6], d.qpos[8:14]]))
        if arm.max() > MAX_JOINT_ABS:
            return f"an arm joint reached {arm.max():.3g} rad (more than {MAX_JOINT_ABS:g})"
        return None

    # -- state --------------------------------------------------------------------
    def get_state(self) -> dict:
        """Full simulator state (copies): ``qpos``, ``qvel``, ``act``, ``ctrl``, ``mocap_pos``, ``mocap_quat``, ``time``."""
        d = self.data
        return {"qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "act": d.act.copy(), "ctrl": d.ctrl.copy(),
                "mocap_pos": d.mocap_pos.copy(), "mocap_quat": d.mocap_quat.copy(), "time": float(d.time)}

    def set_state(self, state: dict) -> None:
        """Restore a state from :meth:`get_state` (missing keys keep their values) and recompute derived quantities."""
        d = self.data
        for key in ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat"):
            if key in state:
                target = getattr(d, key)
                target[...] = _check_array(key, state[key], target.shape)
        if "time" in state:
            d.time = float(state["time"])
        mujoco.mj_forward(self.model, d)
        self._seed = None

    def set_kinematic_state(self, qpos14: np.ndarray, object_poses: np.ndarray | None = None) -> None:
        """Pose the robot from a recorded ``(14,)`` joint vector (and objects from ``(D,)``), for rendering.

        Velocities are zeroed; only positions (and therefore pictures and contacts) are meaningful.
        """
        d = self.data
        d.qpos[:16] = qpos_raw_from14(_check_array("qpos", qpos14, (14,)))
        if object_poses is not None:
            d.qpos[16:16 + self.object_dim] = _check_array("object_poses", object_poses, (self.object_dim,))
        d.qvel[:] = 0
        mujoco.mj_forward(self.model, d)

    # -- observation / reward -----------------------------------------------------
    def observation(self, cameras: Sequence[str] | None = None) -> dict:
        """Observation dict: ``qpos (14,)``, ``qvel (14,)``, ``object_poses (D,)``, and
        ``images`` {camera: (H, W, 3) uint8} for ``cameras`` (default: the task's cameras;
        no ``images`` key when empty). The mocap variant adds ``mocap_pose (2, 7)`` and
        ``gripper_ctrl (4,)`` (the commanded finger positions)."""
        d = self.data
        q, v = d.qpos[:16], d.qvel[:16]
        obs = {
            "qpos": qpos14_from_raw(q),
            "qvel": np.concatenate([v[0:6], normalize_gripper_velocity(v[6:7]),
                                    v[8:14], normalize_gripper_velocity(v[14:15])]),
            "object_poses": self.object_poses,
        }
        if self.mocap:
            obs["mocap_pose"] = np.concatenate([d.mocap_pos, d.mocap_quat], axis=1)
            obs["gripper_ctrl"] = d.ctrl[:4].copy()
        cams = self.cameras if cameras is None else tuple(cameras)
        if cams:
            h, w = self.image_size
            obs["images"] = {c: self.render(c, h, w) for c in cams}
        return obs

    def contacts(self) -> dict[str, bool]:
        """The contact predicates the staged reward is built from, for the current state."""
        # the geom pairs in contact, each as (smaller id, larger id); a handful per step, so a set
        # lookup per candidate pair is several times cheaper than array membership tests
        pairs = set(map(tuple, np.sort(self.data.contact.geom[: self.data.ncon], axis=1).tolist()))

        def touch(a, b):
            return any(((x, y) if x < y else (y, x)) in pairs for x in a.tolist() for y in b.tolist())

        g = self._geoms
        return {name: touch(g[a], g[b]) for name, (a, b) in self.spec.contact_pairs.items()}

    def reward(self) -> int:
        """Staged reward 0..4 of the current state (the task's ``reward``: ACT's definition for its
        tasks, see ``reward_labels``); a task may remember earlier steps of the episode (the conveyor:
        whether the box has rested on the belt)."""
        return self.spec.reward(self.contacts(), self.memory)

    @property
    def belt_position(self) -> float:
        """How far (m) the belt has moved along +x since the reset (a task with a belt only)."""
        return self._belt("belt_position")

    @property
    def belt_velocity(self) -> float:
        """The belt's current speed (m/s) along +x (a task with a belt only)."""
        return self._belt("belt_velocity")

    def _belt(self, what: str) -> float:
        fn = getattr(self.spec, what, None)
        if fn is None:
            raise ValueError(f"task {self.name!r} has no conveyor belt")
        return fn(self)

    # -- rendering ----------------------------------------------------------------
    def render(self, camera: str = "top", height: int | None = None, width: int | None = None) -> np.ndarray:
        """Picture of the current state from ``camera``: ``(height, width, 3)`` uint8.

        Defaults to the task's ``image_size``. Needs OpenGL (see :mod:`bikc_lite.gl`).
        """
        self._check_camera(camera)
        h, w = _check_size((height or self.image_size[0], width or self.image_size[1]))
        r = self._renderers.get((h, w))
        if r is None:
            glob = self.model.vis.global_
            glob.offwidth, glob.offheight = max(glob.offwidth, w), max(glob.offheight, h)
            from ..gl import make_renderer
            r = self._renderers[(h, w)] = make_renderer(self.model, h, w)
        r.update_scene(self.data, camera=camera)
        return r.render()

    def render_segmentation(self, camera: str = "top", height: int | None = None, width: int | None = None) -> np.ndarray:
        """Which geom each pixel of :meth:`render` shows: ``(height, width)`` int geom ids, -1 where no geom."""
        self._check_camera(camera)
        h, w = _check_size((height or self.image_size[0], width or self.image_size[1]))
        r = self._renderers.get((h, w, "seg"))
        if r is None:
            glob = self.model.vis.global_
            glob.offwidth, glob.offheight = max(glob.offwidth, w), max(glob.offheight, h)
            from ..gl import make_renderer
            r = self._renderers[(h, w, "seg")] = make_renderer(self.model, h, w)
            r.enable_segmentation_rendering()
        r.update_scene(self.data, camera=camera)
        seg = r.render()
        ids = seg[..., 0].astype(np.int64)
        ids[seg[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
        return ids

    def arm_geoms(self) -> dict[str, np.ndarray]:
        """``{'left': geom ids, 'right': geom ids}``: every geom of each arm's bodies (links and fingers)."""
        m = self.model
        out = {}
        for side in ("left", "right"):
            bodies = [b for b in range(m.nbody)
                      if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(f"vx300s_{side}/")]
            out[side] = np.flatnonzero(np.isin(m.geom_bodyid, bodies))
        return out

    def close(self) -> None:
        """Free the OpenGL renderers (the task stays usable; renderers are recreated on demand)."""
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        return f"AlohaTask({self.name!r}, mocap={self.mocap}, cameras={self.cameras}, image_size={self.image_size})"


def staged_reward(name: str, c: dict[str, bool]) -> int:
    """The staged reward of task ``name`` from the contact predicates ``c`` of :meth:`AlohaTask.contacts`
    (the task's ``TaskSpec.staged_reward``)."""
    return task_spec(name).staged_reward(c)


def stage_success(name: str, max_reward: int) -> dict[str, bool]:
    """Which sub-stages of the paper's Table 1 an episode with ``max_reward`` reached."""
    spec = task_spec(name)
    return {s: int(max_reward) >= t for s, t in zip(spec.stage_names, spec.stage_rewards)}


def make_task(name: str, *, mocap: bool = False, cameras: Sequence[str] = (),
              image_size: tuple[int, int] = (240, 320), shadows: bool = False,
              multisample: bool = False, belt_speed: float | None = None) -> AlohaTask:
    """Build task ``name`` (one of :func:`~bikc_lite.aloha.task_names`: 'transfer_cube', 'insertion', 'conveyor').

    ``mocap=True`` gives the end-effector variant. ``cameras`` are rendered into every
    observation at ``image_size`` (H, W); none by default (state only, fast).
    ``shadows``/``multisample`` restore ACT's render quality at a large CPU cost.
    ``belt_speed`` (m/s, conveyor only): the belt's speed; None = the task's default (0.074).
    """
    return AlohaTask(name, mocap=mocap, cameras=cameras, image_size=image_size,
                     shadows=shadows, multisample=multisample, belt_speed=belt_speed)


MAX_BELT_SPEED = 0.5
"""Fastest belt (m/s) a conveyor task accepts; beyond it the box leaves the table within a second."""


def check_belt_speed(name: str, speed) -> float:
    """``speed`` (m/s) as a float for task ``name``, or the task's default when None; a ValueError for a
    task without a belt or a speed outside [0, MAX_BELT_SPEED]."""
    default = task_spec(name).belt_speed
    if speed is None:
        return float(default)
    if not default:
        raise ValueError(f"task {name!r} has no conveyor belt; belt_speed applies to a task with a belt (conveyor)")
    try:
        v = float(speed)
    except (TypeError, ValueError):
        raise ValueError(f"belt_speed must be a number of m/s, got {speed!r}") from None
    if not (math.isfinite(v) and 0 <= v <= MAX_BELT_SPEED):
        raise ValueError(f"belt_speed must be between 0 and {MAX_BELT_SPEED} m/s, got {speed!r}")
    return v


# ----------------------------------------------------------------------------- validation
def _check_array(what: str, value, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != tuple(shape):
        raise ValueError(f"{what} must have shape {tuple(shape)}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains NaN or inf: {a}")
    return a


def _check_size(size) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"image size must be (height, width) integers, got {size!r}") from None
    if h < 8 or w < 8 or h > 4096 or w > 4096:
        raise ValueError(f"image size must be between 8 and 4096 pixels per side, got {h}x{w}")
    return h, w
