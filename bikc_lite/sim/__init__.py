"""The ALOHA bimanual simulation and its scripted demos, for every task of :mod:`bikc_lite.tasks`.

- :mod:`bikc_lite.sim.tasks`: the task-agnostic simulator on gym-aloha's MJCF assets, joint-space
  and mocap (end-effector) variants, seeded resets, the task's staged reward, fast rendering,
  forward kinematics of the end effectors.
- :mod:`bikc_lite.sim.scripted`: the waypoint demonstrators and episode recording;
- :mod:`bikc_lite.sim.demos`: demo folders, :func:`~bikc_lite.sim.demos.ensure_demos` and the
  ``demos`` command line.
- :mod:`bikc_lite.gl`: headless OpenGL backend selection (``MUJOCO_GL=egl`` by default
  on headless Linux) and the error raised when rendering is impossible.
"""

# The GL backend is chosen by bikc_lite/__init__.py (and again by .tasks) before mujoco is imported.
from .tasks import (
    CAMERAS, DT, EPISODE_LEN, GRIPPER_POSITION_CLOSE, GRIPPER_POSITION_OPEN, MAX_REWARD, N_SUBSTEPS,
    START_ARM_POSE, TABLE_HEIGHT, AlohaTask, Physics, task_names, task_spec,
    asset_dir, ee_point_in_gripper_frame, ee_positions, load_model, make_task, normalize_gripper_position, spaces_table,
    normalize_gripper_velocity, qpos14_from_raw, qpos_raw_from14, sample_object_poses, stage_success,
    staged_reward, unnormalize_gripper_position,
)

__all__ = [
    "CAMERAS", "DT", "EPISODE_LEN", "GRIPPER_POSITION_CLOSE", "GRIPPER_POSITION_OPEN", "MAX_REWARD",
    "N_SUBSTEPS", "START_ARM_POSE", "TABLE_HEIGHT", "task_names", "task_spec",
    "AlohaTask", "Physics", "asset_dir", "ee_point_in_gripper_frame", "ee_positions", "load_model",
    "make_task", "normalize_gripper_position", "normalize_gripper_velocity", "qpos14_from_raw",
    "qpos_raw_from14", "sample_object_poses", "spaces_table", "stage_success", "staged_reward",
    "unnormalize_gripper_position",
]
