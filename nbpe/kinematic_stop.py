"""The stop of an action at many hypotheses in the executor's own geometry, without dynamics:
the robot posed kinematically at each planned waypoint, MuJoCo's collision test per waypoint.

The planner's fast model (``nbpe.gain``) tests cell centres against spheres inscribed in the
hand, which is what lets it score thousands of candidates at once, and costs it agreement
with physics' stops, most for the spring and grasp, whose palm box its spheres cover least.
The physics check replays the executed action in full physics, 0.1-0.3 s a hypothesis, so only at
the heaviest few. Between the two: for one action, put the robot at each waypoint's planned
configuration (the arm's planned joints, the synergy model's contact-free hand posture,
``nbpe.robot.hand_posture``), the object at the hypothesis, and ask MuJoCo's collision
detection whether a robot geom penetrates an object geom; the first waypoint at which one does
is the *kinematic stop*. It uses the executor's exact geoms (the robot's capsules and boxes,
the object's convex parts) and no dynamics (the arm's tracking, the fingers' deflection and
the object's push before the wrench rule trips are what it leaves out); its agreement with
physics is measured by ``experiments/kinematic_stops.py`` (results in
``experiments/results/stopmodel/README.md``).

The robot's joints at each waypoint are, by default, those the executor measures when it runs
the action with the objects out of reach (``motion="contact_free"``, one run of the robot
alone per action): the arm's tracking, the fingers' closing and the table's hold on the arm
are then physics' own, up to the first touch of the object. With ``motion="planned"`` (no
physics at all) they are the planned arm joints and the synergy model's hand posture; where
that plan drives a link of the arm above the wrist's force sensor into the table (or any other
geom that is neither the robot's nor an object's), physics cannot follow it (the table holds
the arm back, the sensor does not feel it), and the poses not yet touched stop ``T`` (never).

Cost: per waypoint one forward kinematics of the robot, then per hypothesis a bounding-sphere
test (vectorised) and, where the bounds overlap, MuJoCo's narrow phase; a hypothesis leaves
the loop at its first contact. About a millisecond a hypothesis on a CPU core.

Shapes: ``T`` waypoints, ``N`` poses (position + wxyz quaternion, world frame).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import mujoco
import numpy as np

from nbpe.execute import ExecConfig, execute_action
from nbpe.execute.model import TWIN_SHIFT, model_addresses
from nbpe.robot import PREFIX, RobotGeometry, SynergyParams, describe, hand_posture
from nbpe.types import Actions

__all__ = ["MOTIONS", "contact_free_motion", "kinematic_stops"]


def _object_bound(model: mujoco.MjModel, lay: Any) -> float:
    """Radius (m) about the object body's origin of a ball holding every object geom."""
    body = model.jnt_bodyid[np.flatnonzero(model.jnt_qposadr == lay.obj_qpos)[0]]
    geoms = np.flatnonzero(model.geom_bodyid == body)
    if geoms.size == 0:
        raise ValueError("the object body has no geoms")
    return float(np.max(np.linalg.norm(model.geom_pos[geoms], axis=1) + model.geom_rbound[geoms]))


def _arm_geoms(model: mujoco.MjModel, lay: Any) -> np.ndarray:
    """``[ngeom]`` bool: the robot's geoms above the wrist's force sensor (the arm's links),
    whose contacts the sensor does not feel."""
    sensor = model.body(PREFIX + describe(model).sensor_body).id
    below = np.zeros(model.nbody, bool)
    for b in range(model.nbody):
        below[b] = b == sensor or (b > sensor and below[model.body_parentid[b]])
    return lay.robot_geom & ~below[model.geom_bodyid]


def _penetrating(data: mujoco.MjData, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether a contact in ``data`` between a geom of mask ``a`` and one of mask ``b``
    penetrates (signed distance < 0)."""
    nc = data.ncon
    if nc == 0:
        return False
    g1, g2 = data.contact.geom1[:nc], data.contact.geom2[:nc]
    pair = (a[g1] & b[g2]) | (b[g1] & a[g2])
    return bool(np.any(pair & (data.contact.dist[:nc] < 0)))


MOTIONS = ("contact_free", "planned")
"""Where :func:`kinematic_stops` poses the robot at each waypoint (``motion``)."""


def contact_free_motion(model: mujoco.MjModel, geom: RobotGeometry, params: SynergyParams,
                        action_one: Actions, *, exec_config: ExecConfig = ExecConfig()
                        ) -> tuple[np.ndarray, np.ndarray, int]:
    """``(q_arm [T, n_arm], q_hand [T, NJ], stop)``: the executor's measured joints at each
    waypoint of ``action_one`` run with every object moved out of reach
    (``nbpe.execute.execute_action`` without measurement noise, the objects shifted by the twin
    reference's offset): the motion physics makes of the plan where nothing is touched, with
    the arm's tracking and the fingers' closing as they are, not as planned. ``stop``: where
    that run stopped (``T``: completed; earlier where the hand met the table hard enough for
    the stopping rule); the joints after it are NaN."""
    lay = model_addresses(model, exec_config)
    quiet = dataclasses.replace(exec_config, ft_noise_force=0.0, ft_noise_torque=0.0,
                                joint_noise=0.0)
    data = mujoco.MjData(model)
    for qa in lay.objects_qpos:
        data.qpos[qa:qa + 3] += TWIN_SHIFT
    mujoco.mj_forward(model, data)
    res = execute_action(model, data, geom, params, action_one, config=quiet)
    return (np.asarray(res.q_arm, np.float64), np.asarray(res.q_hand, np.float64),
            int(res.stop_time))


def kinematic_stops(model: mujoco.MjModel, params: SynergyParams, action_one: Actions,
                    poses: Any, *, exec_config: ExecConfig = ExecConfig(),
                    motion: str = "contact_free", geom: RobotGeometry | None = None,
                    data: mujoco.MjData | None = None) -> np.ndarray:
    """``[N]`` int: the first waypoint in ``[0, T)`` at which the kinematically posed robot
    penetrates the object at each of ``poses [N, 7]``; ``T`` where it never does (module
    docstring).

    Args:
      model: the executor's MuJoCo model (scene + robot, the object the free body
        ``"object"``; ``nbpe.execute.build_execution_model``).
      params: the synergy parameters read from ``model`` (the hand's posture per waypoint).
      action_one: one unbatched action (``q_arm [T, n_arm]``, ``sigma [T]``, ``primitive []``).
      poses: ``[N, 7]`` object poses to test (position m + wxyz).
      exec_config: the executor's settings (the model's addresses, the controller).
      motion: ``"contact_free"`` (default): the robot at the executor's measured joints of the
        action run with the objects out of reach (:func:`contact_free_motion`: one run of the
        robot alone per call); ``"planned"``: at the planned arm joints and the synergy
        model's contact-free hand posture (``nbpe.robot.hand_posture``), no physics at all.
      geom: the robot geometry of ``model`` (``"contact_free"``; read from ``model`` if
        ``None``).
      data: scratch ``MjData`` of ``model`` to reuse (its state is overwritten).
    Returns:
      ``[N]`` int64 kinematic stop waypoints.
    """
    lay = model_addresses(model, exec_config)
    q_arm = np.asarray(action_one.q_arm, np.float64)
    if q_arm.ndim != 2 or q_arm.shape[1] != len(lay.idx.arm_qpos):
        raise ValueError(f"action_one.q_arm must be [T, {len(lay.idx.arm_qpos)}] (one action), "
                         f"got {q_arm.shape}")
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 7 or not np.all(np.isfinite(poses)):
        raise ValueError(f"poses must be finite [N, 7], got {poses.shape}")
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    t_n = q_arm.shape[0]
    free_stop = t_n  # where the robot alone stops (the table): every pose stops there at last
    if motion == "planned":
        hand = np.asarray(hand_posture(params, np.asarray(action_one.primitive),
                                       np.asarray(action_one.sigma)), np.float64)  # [T, NJ]
    else:
        geom = RobotGeometry.from_mjmodel(model) if geom is None else geom
        q_arm, hand, free_stop = contact_free_motion(model, geom, params, action_one,
                                                     exec_config=exec_config)
    data = mujoco.MjData(model) if data is None else data
    arm_q, hand_q = list(lay.idx.arm_qpos), list(lay.idx.hand_qpos)
    robot_geoms = np.flatnonzero(lay.robot_geom)
    arm_geom = _arm_geoms(model, lay)
    env_geom = ~lay.robot_geom & ~lay.object_geom
    obj_r = _object_bound(model, lay)
    out = np.full(poses.shape[0], t_n, np.int64)
    alive = np.arange(poses.shape[0])
    data.qpos[:] = model.qpos0
    data.qvel[:] = 0.0
    for t in range(min(t_n, free_stop + 1)):
        if alive.size == 0:
            break
        data.qpos[arm_q] = q_arm[t]
        data.qpos[hand_q] = hand[t]
        data.qpos[lay.obj_qpos:lay.obj_qpos + 7] = model.qpos0[lay.obj_qpos:lay.obj_qpos + 7]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
        if motion == "planned" and _penetrating(data, arm_geom, env_geom):
            break  # the arm is held back here: the rest never reach the object
        # Broad phase for all poses at once: the robot's geoms' balls against the object's.
        gap = (np.linalg.norm(data.geom_xpos[robot_geoms][None] - poses[alive, None, :3], axis=2)
               - model.geom_rbound[robot_geoms][None] - obj_r)  # [n, G]
        near = alive[np.any(gap < 0, axis=1)]
        hit = []
        for n in near:
            data.qpos[lay.obj_qpos:lay.obj_qpos + 7] = poses[n]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_collision(model, data)
            if _penetrating(data, lay.robot_geom, lay.object_geom):
                hit.append(n)
        if hit:
            out[hit] = t
            alive = np.setdiff1d(alive, hit, assume_unique=True)
    else:
        out[alive] = free_stop
    return out
