"""A simulated version of the paper's real-world conveyor task (Sec. 5.2, Table 2): the left arm
puts ACT's red box on a driven belt, the right arm picks it off while it moves.

The scene is Transfer Cube's plus a belt along x (:meth:`Conveyor.edit_scene`), moving at
74 mm/s toward the right arm.
"""

from __future__ import annotations

import numpy as np

from ..aloha import DT, TaskSpec, register_task
from ..waypoints import Schedule, axis_angle_quat, quat_mul, schedule_rows

BELT_Y = 0.62
"""World y of the conveyor belt's centre line (m); it runs along x, from the left arm toward the right."""
BELT_HALF_WIDTH = 0.04
"""Half the belt's width in y (m)."""
BELT_TOP = 0.02
"""World z of the belt's top surface (m): a 2 cm slab lying on the table."""
BELT_HALF_LENGTH = 1.5
"""Half the length (m) of the belt's first slab, centred under the table at the reset."""
BELT_UPSTREAM_LENGTH = 6.0
"""Length (m) of the belt's second slab, which follows the first one upstream (-x): with it the belt
covers the put point for 6 m of travel after the reset (20 s at the demonstrator's fastest 0.30 m/s),
so a slow blocking loop still finds belt under the left arm. A separate geom, on a body of fixed mass
and inertia, colliding with nothing before it arrives, so the first slab's episodes are unchanged."""
BELT_STRIPE_SPACING = 0.1
"""Spacing (m) of the painted stripes that make the belt's motion visible in pictures."""
BELT_DAMPING = 1000.0
"""Damping (N s/m) of the belt's slide joint; the drive pushes with ``BELT_DAMPING * speed``, so the
belt settles at the set speed within milliseconds and loads of a few newtons slow it by mm/s."""

TIMES = {"above": 60, "down": 100, "close": 120, "lift": 150, "over_belt": 190, "lower": 210,
         "release": 220, "retreat": 250, "home": 320}
"""Steps of the left arm: above the box, down, closed, lifted, over the belt, lowered, open, up, back."""
PICK_TIMES = {"ready": 170, "plan": 235, "above": 265, "down": 290, "close": 305, "lift": 335}
"""Steps of the right arm: waiting over the belt (ready), reading the box (plan), above it,
down on it, closed, lifted; from ``plan`` on every waypoint follows the box's predicted motion."""
READY = np.array([0.1, 0.0, 0.16])
"""Where the right arm waits for the box (world x, offset from the belt line in y, z; m)."""


class Conveyor(TaskSpec):
    """The conveyor task: its belt, its reward with a memory, its demonstrator that plans from the moving box."""

    edits_scene = True

    def edit_scene(self, spec, mujoco) -> None:
        """Add the conveyor belt to a Transfer Cube ``mujoco.MjSpec`` (in place).

        The belt is a long slab on a slide joint along +x, driven by a motor against the joint's
        damping: at steady state the joint moves at ``ctrl / BELT_DAMPING`` m/s (the damping is
        integrated implicitly by MuJoCo's Euler integrator, so any stiffness is stable). The slab
        collides with the box only (contact bits 2), not with the table or the arms, so the belt
        carries the box by friction and nothing else drags it. Its body comes after the box, so
        ``qpos[23]`` and ``qvel[22]`` are the belt's position and speed.
        """
        for key in list(spec.keys):  # Transfer Cube's keyframe has no entry for the new joint
            spec.delete(key)
        box = spec.geom("red_box")
        box.contype, box.conaffinity = 3, 3  # bit 1: table and arms, bit 2: the belt
        belt = spec.worldbody.add_body(name="belt", pos=[0.0, BELT_Y, BELT_TOP - 0.01], mass=1.0,
                                       inertia=[0.1, 0.1, 0.1])
        belt.add_joint(name="belt_joint", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], damping=BELT_DAMPING)
        belt.add_geom(name="belt", type=mujoco.mjtGeom.mjGEOM_BOX, size=[BELT_HALF_LENGTH, BELT_HALF_WIDTH, 0.01],
                      rgba=[0.12, 0.12, 0.14, 1], contype=2, conaffinity=2, friction=[1.0, 0.005, 0.0001])
        # the cameras' near plane scales with the scene's size (MuJoCo's extent): keep the size without the
        # second slab, or its 6 m would push the near plane past the cameras and every picture is black
        size = spec.compile().stat
        extent, center = float(size.extent), [float(c) for c in size.center]
        # NOTE(bikc): the belt is a slab that moves along, not a loop: a second slab upstream keeps it under the put point for 6 m of travel.
        belt.add_geom(name="belt_upstream", type=mujoco.mjtGeom.mjGEOM_BOX,
                      pos=[-BELT_HALF_LENGTH - BELT_UPSTREAM_LENGTH / 2, 0, 0],
                      size=[BELT_UPSTREAM_LENGTH / 2, BELT_HALF_WIDTH, 0.01],
                      rgba=[0.12, 0.12, 0.14, 1], contype=2, conaffinity=2, friction=[1.0, 0.005, 0.0001])
        n, up = int(BELT_HALF_LENGTH / BELT_STRIPE_SPACING), int(BELT_UPSTREAM_LENGTH / BELT_STRIPE_SPACING)
        for i in range(-n - up, n + 1):
            belt.add_geom(name=f"belt_stripe_{i + n + up}", type=mujoco.mjtGeom.mjGEOM_BOX,
                          pos=[i * BELT_STRIPE_SPACING, 0, 0.0101], size=[0.006, BELT_HALF_WIDTH, 0.0001],
                          rgba=[0.75, 0.75, 0.7, 1], contype=0, conaffinity=0)
        spec.add_actuator(name="belt_drive", target="belt_joint", trntype=mujoco.mjtTrn.mjTRN_JOINT,
                          gainprm=[1.0] + [0.0] * 9, ctrllimited=False)
        spec.stat.extent, spec.stat.center = extent, center

    def on_reset(self, sim) -> None:
        """The belt runs at its speed from the first step."""
        sim.data.qvel[sim.joint_dof("belt_joint")] = sim.belt_speed
        sim.data.ctrl[sim.actuator("belt_drive")] = BELT_DAMPING * sim.belt_speed

    def belt_position(self, sim) -> float:
        """How far (m) the belt has moved along +x since the reset."""
        return float(sim.data.qpos[sim.joint_qpos("belt_joint")])

    def belt_velocity(self, sim) -> float:
        """The belt's current speed (m/s) along +x."""
        return float(sim.data.qvel[sim.joint_dof("belt_joint")])

    def staged_reward(self, c) -> int:
        """1 left finger-box; 2 that and the box off the table and the belt; 3 the box on the belt,
        touching neither the table nor a finger; 4 right finger-box with the box off the table and the
        belt, the left finger away, after a level 3 earlier in the episode (``c['was_on_belt']``)."""
        r = 0
        free = not c["box_table"] and not c["box_belt"]
        if c["left_finger_box"]:
            r = 2 if free else 1
        if c["box_belt"] and not c["box_table"] and not c["left_finger_box"] and not c["right_finger_box"]:
            r = 3
        if c["right_finger_box"] and free and not c["left_finger_box"] and c.get("was_on_belt", False):
            r = 4
        return r

    def reward(self, c, memory) -> int:
        """The staged reward remembering whether the box has rested on the belt since the reset
        (level 3 reached): the pick counts only for a box taken off the belt."""
        c = dict(c, was_on_belt=memory.get("belt_seen", False))
        r = self.staged_reward(c)
        memory["belt_seen"] = c["was_on_belt"] or r == 3
        return r

    def schedule(self, first_obs, order=None) -> Schedule:
        """The left arm in full, and the right arm up to the moment it reads the box.

        Left arm: above the box (step 60), down (100), closed (120), lifted 10 cm (150), carried
        straight back in y over the belt (190), lowered until the box's bottom is 5 mm above the
        belt (210), opened (220), raised (250) and brought back to its start pose (320). The
        right arm waits over the belt at :data:`READY` with its gripper open (170 to 235); the
        rest of its schedule depends on where the box is then and is made by :meth:`replan`.
        Grasp offsets and orientations are Transfer Cube's (mirrored for the left arm, as
        Insertion's socket grasp).
        """
        init_l, init_r = np.asarray(first_obs["mocap_pose"], dtype=np.float64)
        box = np.asarray(first_obs["object_poses"], dtype=np.float64)[:3]
        q_left = quat_mul(init_r[3:], axis_angle_quat([0, 1, 0], 60))
        q_right = quat_mul(init_r[3:], axis_angle_quat([0, 1, 0], -60))
        c = TIMES
        grasp = box + [0, 0, -0.015]  # the box spawns 3 cm above the table; the end-effector point sits 1.5 cm above its centre
        over = np.array([box[0], BELT_Y, grasp[2] + 0.10])
        lower = np.array([box[0], BELT_Y, BELT_TOP + 0.02 + 0.005 + 0.015])
        left = [(0, init_l[:3], init_l[3:], 0), (c["above"], box + [0, 0, 0.08], q_left, 1),
                (c["down"], grasp, q_left, 1), (c["close"], grasp, q_left, 0),
                (c["lift"], grasp + [0, 0, 0.10], q_left, 0), (c["over_belt"], over, q_left, 0),
                (c["lower"], lower, q_left, 0), (c["release"], lower, q_left, 1),
                (c["retreat"], lower + [0, 0, 0.10], q_left, 1), (c["home"], init_l[:3], init_l[3:], 1),
                (400, init_l[:3], init_l[3:], 1)]
        ready = READY + [0, BELT_Y, 0]
        p = PICK_TIMES
        right = [(0, init_r[:3], init_r[3:], 0), (p["ready"], ready, q_right, 1), (p["plan"], ready, q_right, 1)]
        return Schedule.from_points(left, right)

    def replan(self, schedule, obs, step, sim) -> Schedule:
        """The right arm's pick of the moving box, planned at ``step`` from where the box is then."""
        return pick(schedule, obs["object_poses"], step, sim.belt_speed)


def pick(sched: Schedule, box_pose: np.ndarray, t_now: int, belt_speed: float) -> Schedule:
    """The right arm's pick of the moving box, planned at step ``t_now`` from the box's pose then.

    box_pose: ``(7,)`` the box's pose at ``t_now``. The box rides the belt at ``belt_speed``
    m/s along +x, so at step t it will be at x(t) = x_now + belt_speed * (t - t_now) * DT;
    every waypoint of the pick (above, down, closed, lifted: :data:`PICK_TIMES`) is placed at
    the predicted position of its own step, and because the schedule interpolates linearly
    between waypoints the gripper moves with the box in between. After the lift it holds.
    Returns a new schedule: the left arm and the right arm's rows before ``t_now`` are kept.
    """
    box = np.asarray(box_pose, dtype=np.float64)[:3]
    q = sched.right_rows[-1, 3:7]
    p = PICK_TIMES

    def at(step, dz):
        return box + [belt_speed * (step - t_now) * DT, 0, dz]

    keep = sched.right_times <= t_now
    rows = [(t, r[:3], r[3:7], r[7]) for t, r in zip(sched.right_times[keep], sched.right_rows[keep])]
    rows += [(p["above"], at(p["above"], 0.07), q, 1), (p["down"], at(p["down"], 0.015), q, 1),
             (p["close"], at(p["close"], 0.015), q, 0), (p["lift"], at(p["lift"], 0.12), q, 0),
             (400, at(p["lift"], 0.12), q, 0)]
    rt, rr = schedule_rows(rows)
    return Schedule(sched.left_times, sched.left_rows, rt, rr)


SPEC = register_task(Conveyor(
    # NOTE(bikc): the paper's conveyor task is real-world only (its Table 2, a bag on a 74 mm/s belt); here it is simulated on the ALOHA scene with ACT's red box and a driven belt.
    name="conveyor", title="Placing and Picking on Conveyor", objects=("box",), episode_len=400, eval_steps=400,
    stage_names=("Put", "Pick"),
    stage_rewards=(3, 4),
    reward_labels=("nothing", "left finger touches box", "box lifted by left gripper",
                   "box rests on the belt, released", "box lifted off the belt by right gripper"),
    keypose_names=("start", "put", "pick", "end"), belt_speed=0.074,
    # the scene is Transfer Cube's (same box) plus the belt of edit_scene
    scene_xml=("bimanual_viperx_transfer_cube.xml", "bimanual_viperx_end_effector_transfer_cube.xml"),
    # the box starts in front of the left arm (the socket's x range, nearer the robot in y)
    object_ranges=(((-0.2, 0.38, 0.05), (-0.1, 0.48, 0.05)),),
    contact_geoms={"box": ("red_box",), "belt": ("belt",)},
    contact_pairs={"left_finger_box": ("left_finger", "box"), "right_finger_box": ("right_finger", "box"),
                   "box_table": ("box", "table"), "box_belt": ("box", "belt")},
    # the merge gap of 50 steps as in transfer_cube.py; and the events:
    # NOTE(bikc): conveyor keyposes use only the left gripper's opening onsets and the right gripper's closing ends, so the left grasp of the box is not a boundary and the keyposes are the paper's start, put, pick, end.
    keypose_settings={"merge_gap": 50, "contact_events": (("left", "open_onset"), ("right", "close_end"))},
    objects_text="box xyz + quat wxyz",
    replan_step=PICK_TIMES["plan"],
))
