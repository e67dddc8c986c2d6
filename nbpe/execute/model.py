"""The execution model: the scene with the robot, set up for both engines, and its addresses."""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from nbpe import robot
from nbpe.execute.config import ExecConfig
from nbpe.scene import (
    OBJECT_BODY,
    OBJECT_JOINT,
    TABLE_GEOM,
    Scene,
    build_spec,
    object_body,
    object_joint,
)

__all__ = ["ModelAddresses", "TWIN_SHIFT", "build_execution_model", "model_addresses"]

TWIN_SHIFT = np.array([100.0, 0.0, 0.0])
"""(m) The twin run (contact-free references) shifts every object this far along x: resting on
the table plane, out of the robot's reach."""


def _mjx_numerics(config: ExecConfig) -> Callable[[mujoco.MjSpec], None]:
    def add(spec: mujoco.MjSpec) -> None:
        for name in ("max_geom_pairs", "max_contact_points"):
            value = getattr(config, name)
            if value > 0:
                spec.add_numeric(name=name, data=[float(value)])
    return add


def build_execution_model(scene: Scene, *, config: ExecConfig = ExecConfig(),
                          extras: Sequence[Callable[[mujoco.MjSpec], None]] = (),
                          table_plane: bool = True,
                          robot_xml: str | pathlib.Path | None = None) -> mujoco.MjModel:
    """The scene with the robot attached at ``scene.robot_base``, set up for execution.

    ``robot_xml``: the robot's MJCF (default: the built-in arm + SoftHand; another one follows
    :mod:`nbpe.robot.description`).

    Uses the ``implicitfast`` integrator the robot's stiff position actuators are tuned for
    (the scene alone defaults to Euler), the solver limits of ``config`` and its MJX collision
    budgets (MuJoCo numerics that the C engine ignores). ``extras`` are applied after the robot.

    ``table_plane``: collide with the table top as a plane (``z = 0``, the table's x/y extent
    for rendering and ray casts) instead of the box. MJX's box-mesh collision (the SAT of
    ``convex_convex``) returns bogus half-metre penetrations for a mesh part whose face lies
    flat on the box top - a yawed mug's base - and launches the object; plane-mesh collision
    (``plane_convex``) is exact for a flat top. The C engine gets the same plane, so both
    engines simulate the same model.
    """
    spec = build_spec(scene, extras=[functools.partial(robot.attach, base_pose=scene.robot_base,
                                                       robot_xml=robot_xml),
                                     _mjx_numerics(config), *extras])
    if table_plane:
        table = spec.geom(TABLE_GEOM)
        if table is None:
            raise ValueError(f"scene spec has no geom {TABLE_GEOM!r} to turn into a plane")
        hx, hy = scene.table.half_extents
        table.type = mujoco.mjtGeom.mjGEOM_PLANE
        table.size = [hx, hy, 0.01]
        table.pos = [0.0, 0.0, 0.0]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.ls_iterations
    return spec.compile()


@dataclasses.dataclass(frozen=True, eq=False)
class ModelAddresses:
    """Where the robot and the objects live in one compiled model (``MjData`` / ``mjx.Data``
    indices), and the arm servo constants the controller needs.

    Attributes:
      idx: the robot's joints, actuators and sensors (``nbpe.robot.robot_index``).
      obj_qpos, obj_dof: ``qpos`` / ``qvel`` address of the object's free joint (7 / 6 wide).
      robot_dofs: ``qvel`` addresses of the arm then the hand joints.
      lead: ``[n_arm]`` (s) velocity lead ``(kv + damping) / kp`` of the arm's position servos
        (zeros with ``ExecConfig.velocity_lead = False``).
      ctrl_lo, ctrl_hi: ``[n_arm]`` arm actuator control range (rad).
      robot_geom, object_geom: ``[ngeom]`` bool, geoms of the robot / of any object.
      timestep: physics step (s).
      rest_pose: ``[7]`` the object's pose in the model (``qpos0``, position + wxyz).
      objects_qpos, objects_dof: free-joint addresses of every object, the object first
        (multi-object scenes: ``nbpe.scene.object_joint`` order).
    """

    idx: robot.RobotIndex
    obj_qpos: int
    obj_dof: int
    robot_dofs: tuple[int, ...]
    lead: np.ndarray
    ctrl_lo: np.ndarray
    ctrl_hi: np.ndarray
    robot_geom: np.ndarray
    object_geom: np.ndarray
    timestep: float
    rest_pose: np.ndarray
    objects_qpos: tuple[int, ...]
    objects_dof: tuple[int, ...]


def model_addresses(model: mujoco.MjModel, config: ExecConfig) -> ModelAddresses:
    """Look up :class:`ModelAddresses` in ``model`` (a scene with the robot attached); raises
    ``ValueError`` for a model without the arm or without the free object body."""
    idx = robot.robot_index(model)
    if not idx.arm_qpos:
        raise ValueError("model has no arm joints (a fixed-arm robot cannot execute actions)")
    jnt = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
    if jnt < 0 or body < 0 or model.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"model needs the free body {OBJECT_BODY!r} with free joint "
                         f"{OBJECT_JOINT!r} (nbpe.scene.build_spec)")
    act = np.asarray(idx.arm_actuators)
    kp = model.actuator_gainprm[act, 0]
    kv = -model.actuator_biasprm[act, 2]
    damping = model.dof_damping[np.asarray(idx.arm_dof)]
    lead = (kv + damping) / kp if config.velocity_lead else np.zeros(len(act))
    base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY,
                             robot.PREFIX + robot.describe(model).base_body)
    in_robot = np.zeros(model.nbody, bool)
    for b in range(model.nbody):
        in_robot[b] = b == base or (b > base and in_robot[model.body_parentid[b]])
    # Further objects of a multi-object scene: "object_1", "object_2", ... (nbpe.scene).
    joints, bodies = [jnt], [body]
    while True:
        k = len(joints)
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, object_joint(k))
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, object_body(k))
        if j < 0 or b < 0 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
            break
        joints.append(j)
        bodies.append(b)
    return ModelAddresses(
        idx=idx, obj_qpos=int(model.jnt_qposadr[jnt]), obj_dof=int(model.jnt_dofadr[jnt]),
        robot_dofs=tuple(idx.arm_dof) + tuple(idx.hand_dof), lead=lead.astype(np.float64),
        ctrl_lo=model.actuator_ctrlrange[act, 0].copy(),
        ctrl_hi=model.actuator_ctrlrange[act, 1].copy(),
        robot_geom=in_robot[model.geom_bodyid],
        object_geom=np.isin(model.geom_bodyid, np.asarray(bodies)),
        timestep=float(model.opt.timestep),
        rest_pose=model.qpos0[model.jnt_qposadr[jnt]:model.jnt_qposadr[jnt] + 7].copy(),
        objects_qpos=tuple(int(model.jnt_qposadr[j]) for j in joints),
        objects_dof=tuple(int(model.jnt_dofadr[j]) for j in joints))
