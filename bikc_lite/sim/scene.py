"""The ALOHA robot in MuJoCo: gym-aloha's MJCF scenes compiled with this project's fixes, the gripper
and joint-vector conversions, and the end effectors' forward kinematics (task-agnostic; a task's
scene file and edits come from its :class:`~bikc_lite.aloha.TaskSpec`)."""

from __future__ import annotations

import copy
import functools
import importlib.resources
from pathlib import Path

from ..gl import configure_default_backend, import_mujoco

configure_default_backend()
mujoco = import_mujoco()  # after the GL backend is chosen; a clear error when that backend is missing
import numpy as np  # noqa: E402

from ..aloha import DT, check_choice, task_names, task_spec  # noqa: E402

N_SUBSTEPS = 10
"""Physics steps of 2 ms per control step."""
EPISODE_LEN = 400
"""Control steps of one scripted episode of the built-in tasks (a task's own is ``task_spec(name).episode_len``)."""
CAMERAS = ("top", "angle", "front_close", "left_pillar", "right_pillar", "left_wrist", "right_wrist")

GRIPPER_POSITION_CLOSE = 0.01844
"""Finger slide position (m) that normalizes to 0 (ACT's PUPPET_GRIPPER_POSITION_CLOSE)."""
GRIPPER_POSITION_OPEN = 0.05800
"""Finger slide position (m) that normalizes to 1 (ACT's PUPPET_GRIPPER_POSITION_OPEN)."""

START_ARM_POSE = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.02239, -0.02239] * 2)
"""(16,) start configuration: per arm 6 joint angles and the two finger slides."""

def _mujoco_warning(message: str) -> None:
    """MuJoCo's warnings as Python warnings (instead of MuJoCo's default, which also writes
    MUJOCO_LOG.TXT into the working directory)."""
    import warnings

    warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


mujoco.set_mju_user_warning(_mujoco_warning)

WELD_TORQUESCALE = 5.0
"""Torque scale of the mocap welds (see the NOTE in :func:`load_model`)."""

# ----------------------------------------------------------------------------- gripper
def normalize_gripper_position(x):
    """Finger slide position (m) -> normalized gripper value (0 closed, 1 open); any shape."""
    return (np.asarray(x, dtype=np.float64) - GRIPPER_POSITION_CLOSE) / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)


def unnormalize_gripper_position(g):
    """Normalized gripper value -> finger slide position (m); inverse of :func:`normalize_gripper_position`."""
    return np.asarray(g, dtype=np.float64) * (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE) + GRIPPER_POSITION_CLOSE


def normalize_gripper_velocity(v):
    """Finger slide velocity (m/s) -> normalized gripper velocity (1/s); positive = opening."""
    return np.asarray(v, dtype=np.float64) / (GRIPPER_POSITION_OPEN - GRIPPER_POSITION_CLOSE)


def qpos14_from_raw(qpos_raw: np.ndarray) -> np.ndarray:
    """MuJoCo robot qpos ``(..., 16)`` (two finger slides per arm) -> ``(..., 14)`` with normalized grippers."""
    q = np.asarray(qpos_raw, dtype=np.float64)
    return np.concatenate([q[..., 0:6], normalize_gripper_position(q[..., 6:7]),
                           q[..., 8:14], normalize_gripper_position(q[..., 14:15])], axis=-1)


def qpos_raw_from14(qpos14: np.ndarray) -> np.ndarray:
    """``(..., 14)`` joint vector with normalized grippers -> MuJoCo robot qpos ``(..., 16)``.

    Each gripper value becomes the left-finger slide ``x`` and the right-finger slide ``-x``.
    """
    q = np.asarray(qpos14, dtype=np.float64)
    gl, gr = unnormalize_gripper_position(q[..., 6:7]), unnormalize_gripper_position(q[..., 13:14])
    return np.concatenate([q[..., 0:6], gl, -gl, q[..., 7:13], gr, -gr], axis=-1)


def _check_task(name: str) -> str:
    return check_choice("task", name, task_names())


# ----------------------------------------------------------------------------- models
def asset_dir() -> Path:
    """Folder of gym-aloha's MJCF assets inside the installed package."""
    try:
        root = importlib.resources.files("gym_aloha") / "assets"
    except ModuleNotFoundError as exc:
        raise FileNotFoundError("the gym-aloha package is not installed; it provides the ALOHA "
                                "MJCF assets (pip install -r environment.txt)") from exc
    path = Path(str(root))
    if not (path / "scene.xml").is_file():
        raise FileNotFoundError(f"gym-aloha's assets are not at {path} (expected scene.xml there)")
    return path


@functools.lru_cache(maxsize=None)
def _compiled(name: str, mocap: bool) -> mujoco.MjModel:
    task = task_spec(name)
    path = str(asset_dir() / task.scene_xml[int(bool(mocap))])
    if task.edits_scene:
        spec = mujoco.MjSpec.from_file(path)
        task.edit_scene(spec, mujoco)
        model = spec.compile()
    else:
        model = mujoco.MjModel.from_xml_path(path)
    # NOTE(bikc): multi-CCD (on by default from MuJoCo 3.8) is disabled: with it, ACT's joint-space insertion replay fails about half the time.
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    if mocap:
        # NOTE(bikc): weld torquescale 1 -> 5 on the mocap model: MuJoCo >= 3.0 weakened the weld's rotation (mujoco#1483) and ACT's EE rollouts fail.
        model.eq_data[:, 10] = WELD_TORQUESCALE
    return model


def load_model(name: str, mocap: bool = False) -> mujoco.MjModel:
    """A fresh ``MjModel`` of task ``name`` (joint-space or mocap variant) with the fixes applied.

    Fixes for MuJoCo 3/4 (docs/facts.md Sec. 1): multi-CCD collision off on both variants, weld
    torquescale 5 on the mocap variant. Each call returns an independent copy.
    """
    return copy.deepcopy(_compiled(_check_task(name), bool(mocap)))


# ----------------------------------------------------------------------------- kinematics
@functools.lru_cache(maxsize=None)
def ee_point_in_gripper_frame() -> np.ndarray:
    """``(3,)`` the end-effector point in the gripper_link frame (the point the mocap weld holds).

    Computed from the weld's relative pose in the mocap model: about 0.135 m ahead of
    gripper_link along its x axis, i.e. between the fingers about 2 cm short of the tips.
    """
    m = _compiled("transfer_cube", True)
    pts = []
    for i in range(m.neq):
        relpos, relquat = m.eq_data[i, 3:6], m.eq_data[i, 6:10]
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, relquat / np.linalg.norm(relquat))
        pts.append(-rot.reshape(3, 3).T @ relpos)  # mocap origin seen from gripper_link
    return np.mean(pts, axis=0)


@functools.lru_cache(maxsize=None)
def _fk_model(name: str):
    m = _compiled(name, False)
    return m, mujoco.MjData(m)


def ee_positions(qpos: np.ndarray, task: str = "transfer_cube") -> np.ndarray:
    """World positions of the left and right end-effector point for recorded joint positions.

    qpos: ``(T, 14)`` (or ``(14,)``) with normalized grippers, as stored in episodes.
    Returns ``(T, 2, 3)`` (or ``(2, 3)``): [left, right] xyz of the point
    :func:`ee_point_in_gripper_frame` (between the fingers, near the tips), by forward
    kinematics in MuJoCo (the gripper values are mapped back to finger slides).
    """
    q = np.asarray(qpos, dtype=np.float64)
    single = q.ndim == 1
    q2 = q[None] if single else q
    if q2.ndim != 2 or q2.shape[1] != 14:
        raise ValueError(f"qpos must have shape (T, 14) or (14,), got {q.shape}")
    if not np.all(np.isfinite(q2)):
        raise ValueError("qpos contains NaN or inf")
    m, d = _fk_model(_check_task(task))
    links = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"vx300s_{s}/gripper_link") for s in ("left", "right")]
    off = ee_point_in_gripper_frame()
    raw = qpos_raw_from14(q2)
    out = np.empty((len(q2), 2, 3))
    for t in range(len(q2)):
        d.qpos[:16] = raw[t]
        mujoco.mj_kinematics(m, d)
        for k, b in enumerate(links):
            out[t, k] = d.xpos[b] + d.xmat[b].reshape(3, 3) @ off
    return out[0] if single else out


def spaces_table(name: str = "transfer_cube") -> str:
    """A Markdown table of the action and observation spaces of task ``name`` (for notebooks)."""
    spec = task_spec(name)
    objs, dim = spec.objects_text, spec.object_dim
    rows = [
        ("action (joint space)", "(14,)", "[left 6 joint angles (rad), left gripper, right 6, right gripper]; "
         "absolute position targets, gripper 0 = closed .. 1 = open", "policies"),
        ("action (mocap, EE)", "(16,)", "[left xyz (m), quat wxyz, gripper, right xyz, quat, gripper]", "scripted demonstrator"),
        ("obs `qpos`", "(14,)", "joint angles, normalized gripper positions (finger slide 0.021..0.057 m "
         "-> about 0.065..0.974)", "both"),
        ("obs `qvel`", "(14,)", "joint velocities (rad/s), normalized gripper velocities (1/s)", "both"),
        ("obs `object_poses`", f"({dim},)", objs, "both (state mode)"),
        ("obs `images[cam]`", "(H, W, 3) uint8", f"only when asked; cameras: {', '.join(CAMERAS)}", "both (image mode)"),
        ("reward", "int 0..4", "; ".join(f"{i} {s}" for i, s in enumerate(spec.reward_labels)), "both"),
    ]
    lines = ["| what | shape | meaning | used by |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines.append(f"\nControl at {1 / DT:.0f} Hz ({N_SUBSTEPS} physics steps of "
                 f"{DT / N_SUBSTEPS * 1000:.0f} ms), {EPISODE_LEN} steps per scripted episode.")
    return "\n".join(lines)
