"""Executing actions in physics with the paper's stopping rules (eqs. 10-11), and batched MJX
rollouts that validate the fast stop model of :mod:`nbpe.gain` and calibrate the thresholds.

One action (``nbpe.types.Actions`` without the leading axis: ``primitive []``, ``wrist [T, 7]``,
``sigma [T]``, ``q_arm [T, 7]``) is executed against the *true* object, a free body with its mass
on the table, in MuJoCo's C engine (:func:`execute_action`) or, for many (action, object pose)
pairs at once, in ``mujoco.mjx`` (:func:`make_mjx_rollout`). Both use the same plan, controller
and stopping rule:

**Free-space segment.** The paper (§III-E) delegates the motion from the current robot state to
the pre-action state to a generic planner. Here the arm is *placed* at the pre-action
configuration ``q_arm[0]`` directly (joint positions set, velocities zeroed) with the hand in
its contact-free posture q0(0) (``nbpe.robot.hand_posture``; for poke the posture equalities
are switched on); the candidate generator guarantees that this configuration is collision-free
with the table and with what the camera saw. The robot then holds still for
``settle_steps`` physics steps.

**Controller.** Joint position control of the arm: between waypoints ``t - 1`` and ``t`` the
arm's position targets are interpolated linearly over ``substeps`` physics steps (the first
segment eases in, ``alpha = 2 s^2 - s^3``, so the hand does not jerk at the start), plus a
velocity lead ``(kv + damping) / kp * qdot_ref`` that cancels the position servo's steady
following error (MuJoCo's ``position`` actuators have no velocity target). The hand's synergy
motor follows ``nbpe.robot.tendon_ctrl`` of the interpolated sigma (grasp: tendon held at
sigma; spring and poke: slack; poke locks the fist with its equalities).

**Stopping rule (eqs. 10-11).** At every physics step (``monitor="substep"``, a real F/T loop
runs at the control rate) or at the end of each segment (``monitor="waypoint"``) the executor
evaluates the wrench offset of eq. 11, ``||f - f0|| + ||tau - tau0|| / lambda`` from the wrist
F/T sensor, and the joint offset of eq. 10, ``||q_hand - q0||_M``, ``M = diag(1 / sigma_q^2)``
(both via the same formulas as ``nbpe.robot.wrench_offset_norm`` / ``joint_offset_norm``). The
contact-free references come from ``reference``:

- ``"twin"`` (default): the same plan is simulated once with the object removed (moved far away);
  its F/T readings and hand joints at the same step are ``(f0, tau0)(t)`` and ``q0(t)``. This
  cancels what the sensors show without contact - the hand's weight in the sensor frame, the
  inertial wrench of the moving hand, and the viscous lag of the closing fingers - which the
  static references below mistake for contact.
- ``"synergy"``: the brief's literal reading: ``(f0, tau0)`` recorded at the end of settling,
  ``q0(t)`` the synergy model's contact-free configuration of eq. 12 (``hand_posture``).

The action stops in the first segment ``t`` during which either offset passes its threshold:
``stop_time = t`` (the fast model's ``s(a, i)`` is the first waypoint whose configuration
overlaps the object, i.e. the end of the segment in which contact starts). Waypoint 0 (the
pre-action pose after settling) is evaluated too, so a configuration already in contact stops
at ``t = 0``. If both offsets pass in the same step, the reason is ``"wrench"``. Without a stop
the action completes: ``stop_time = T``.

**After the action.** The arm holds its measured configuration (``hold_steps``), which is when
the displacement *at the stop* is measured; then (``retract=True``) the hand is opened (tendon
slack) and the arm backs out along the executed waypoints to the pre-action pose and settles;
the object stays where it was pushed. Displacement = position (m) and rotation angle (rad)
between the object's pose before the arm was placed and at the end.

**Contact parameters.** The scene's defaults (MuJoCo's soft contacts, ``solref = (0.02, 1)``)
and the robot's compliance keep a 0.35 kg mug from being flung at the default speed
(``substeps = 25`` x 2 ms per waypoint, about 0.1 m/s along a 0.15 m, 32-waypoint path): with
the stopping rule on, the object moves well under a millimetre in the C-engine tests.

**What the physics shows about finger contacts.** The hand's finger joints carry an armature of
0.002 kg m^2 (``assets/robot``), about 5 kg of reflected mass at a 2 cm lever, so a finger that
meets the object at 0.1 m/s produces a wrist wrench spike of about 10 N within a step (2.5 N at
0.025 m/s, it scales with speed), long before the finger deflects by a few sigma_q. With the
default thresholds compliant contacts therefore mostly stop on the wrench rule, at first touch.

**Measurement noise** (optional, ``ft_noise_*``, ``joint_noise``) is white Gaussian noise on
what the stopping rule reads; the references (twin) are noise-free model predictions.

MJX notes: ``mujoco-mjx`` 3.17 collides, for the geom types used here, plane/box/capsule/sphere/
mesh pairs through ``collision_driver._COLLISION_FUNC``: capsule-mesh (``capsule_convex``),
box-mesh and mesh-mesh (``convex_convex``), box-box, capsule-box; every pair in the scene
(robot boxes and capsules, table box, object convex mesh parts) is supported. Mesh collision
functions are instantiated once per distinct mesh, so a 16-part object compiles 16 copies of
each; ``max_geom_pairs`` / ``max_contact_points`` (MuJoCo numerics that only MJX reads) bound
the work per step. On XLA's CPU backend (jaxlib 0.10) the new fusion emitters make MJX's
kinematics exponentially slow in the tree depth (an 8-link chain takes 1 s, 12 links never
finish); :func:`make_mjx_rollout` compiles with ``xla_cpu_use_fusion_emitters=False``. One
rollout is a single ``lax.scan`` over all physics steps (settle, segments, hold), so the program
holds one copy of ``mjx.step``. The contact diagnostic reads MJX's contact arrays
(``Data._impl.contact``, the JAX implementation's).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from nbpe import robot
from nbpe.robot import RobotGeometry, SynergyParams
from nbpe.scene import (
    OBJECT_BODY,
    OBJECT_JOINT,
    TABLE_GEOM,
    Scene,
    build_spec,
    object_body,
    object_joint,
)
from nbpe.types import Actions, Sweep, pytree_dataclass

Array = jax.Array

REASONS = ("completed", "wrench", "joint_offset")
"""Stop reasons, indexed by :attr:`MjxRolloutResult.reason`."""
COMPLETED, WRENCH, JOINT_OFFSET = 0, 1, 2

# The twin run shifts the object this far along x (m): resting on the table plane out of reach.
_FAR = np.array([100.0, 0.0, 0.0])
_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}  # see the module docstring


# --------------------------------------------------------------------------------------------
# Configuration and results
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExecConfig:
    """Execution, controller and stopping-rule settings (hashable, static).

    Attributes:
      substeps: physics steps per waypoint segment (2 ms each with the scene's timestep).
      settle_steps: steps holding the pre-action configuration before the action (and after the
        retract).
      hold_steps: steps holding the measured configuration after a stop (or the end) before the
        displacement at the stop is measured.
      wrench_threshold: threshold (N) on the wrench offset of eq. 11.
      lam: lambda (m) of eq. 11, trading torque for force (the paper's 0.2 m).
      q_thres: threshold on the joint offset of eq. 10 (dimensionless, in units of sigma_q).
      joint_sigma: sigma_q (rad): standard deviation of the hand's joint measurements, the same
        for every joint (``M = diag(1 / sigma_q^2)``); :meth:`sigma_q` gives the ``[NJ]``
        vector that ``nbpe.gain`` needs as ``q_weights = 1 / sigma_q^2``.
      ft_noise_force, ft_noise_torque: standard deviation (N, N*m) of white Gaussian noise on
        each F/T sensor axis per reading (0 = noise-free; an ATI Mini45 is about 0.05 N and
        0.0025 N*m); needs ``key=``.
      joint_noise: standard deviation (rad) of white Gaussian noise on each measured hand joint
        (0 = noise-free; the paper's sigma_q is this noise level, so calibrate with
        ``joint_noise = joint_sigma``); needs ``key=``.
      reference: ``"twin"`` or ``"synergy"`` contact-free references (module docstring).
      monitor: ``"substep"`` (check every physics step) or ``"waypoint"`` (end of segments).
      velocity_lead: add the servo's following-error compensation to the arm targets.
      retract: after the stop, open the hand and back out to the pre-action pose.
      solver_iterations, ls_iterations: constraint solver limits written into the model by
        :func:`build_execution_model` (the same in the C engine and MJX).
      max_geom_pairs, max_contact_points: MJX-only collision budgets (per collision function /
        per contact dimension) written by :func:`build_execution_model`; -1 = unlimited.
    """

    substeps: int = 25
    settle_steps: int = 100
    hold_steps: int = 50
    # Calibrated in MJX on the default scene (the mug) with F/T noise 0.05 N / 0.0025 N*m and
    # joint noise = joint_sigma: experiments/results/calibrate_thresholds_cpu.{json,md}. Below
    # q_thres = 8 the joint noise of 19 joints alone stops actions; wrench thresholds up to 5 N
    # stop every contact within 2 waypoints with the object moved < 5 mm / 3 deg.
    wrench_threshold: float = 3.0
    lam: float = 0.2
    q_thres: float = 8.0
    joint_sigma: float = 0.03
    ft_noise_force: float = 0.0
    ft_noise_torque: float = 0.0
    joint_noise: float = 0.0
    reference: Literal["twin", "synergy"] = "twin"
    monitor: Literal["substep", "waypoint"] = "substep"
    velocity_lead: bool = True
    retract: bool = True
    solver_iterations: int = 20
    ls_iterations: int = 10
    max_geom_pairs: int = 6
    max_contact_points: int = 96

    def __post_init__(self) -> None:
        for name in ("substeps", "solver_iterations", "ls_iterations"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"ExecConfig.{name} must be a positive int, got {v!r}")
        if not isinstance(self.settle_steps, int | np.integer) or self.settle_steps < 1:
            raise ValueError(f"ExecConfig.settle_steps must be an int >= 1, got "
                             f"{self.settle_steps!r}")
        if not isinstance(self.hold_steps, int | np.integer) or self.hold_steps < 0:
            raise ValueError(f"ExecConfig.hold_steps must be an int >= 0, got "
                             f"{self.hold_steps!r}")
        for name in ("max_geom_pairs", "max_contact_points"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or (v < 1 and v != -1):
                raise ValueError(f"ExecConfig.{name} must be a positive int or -1, got {v!r}")
        for name in ("wrench_threshold", "q_thres", "lam", "joint_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0 and math.isfinite(v)):
                raise ValueError(f"ExecConfig.{name} must be positive and finite, got {v!r}")
        for name in ("ft_noise_force", "ft_noise_torque", "joint_noise"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v >= 0 and math.isfinite(v)):
                raise ValueError(f"ExecConfig.{name} must be finite and >= 0, got {v!r}")
        if self.reference not in ("twin", "synergy"):
            raise ValueError(f"ExecConfig.reference must be 'twin' or 'synergy', got "
                             f"{self.reference!r}")
        if self.monitor not in ("substep", "waypoint"):
            raise ValueError(f"ExecConfig.monitor must be 'substep' or 'waypoint', got "
                             f"{self.monitor!r}")

    @property
    def noisy(self) -> bool:
        """Whether measurements carry noise (then the executors need ``key=``)."""
        return max(self.ft_noise_force, self.ft_noise_torque, self.joint_noise) > 0

    def noise_scale(self) -> np.ndarray:
        """``[3 + 3 + 19]`` per-channel noise std of one reading (force, torque, hand joints)."""
        return np.concatenate([np.full(3, self.ft_noise_force), np.full(3, self.ft_noise_torque),
                               np.full(robot.N_HAND, self.joint_noise)]).astype(np.float32)

    def sigma_q(self, params: SynergyParams | None = None) -> np.ndarray:
        """``[NJ]`` sigma_q (rad) of eq. 10 (``NJ`` from ``params``, default 19 hand joints)."""
        nj = robot.N_HAND if params is None else int(np.shape(params.E)[0])
        return np.full((nj,), self.joint_sigma, np.float32)

    def q_weights(self, params: SynergyParams | None = None) -> np.ndarray:
        """``[NJ]`` diagonal of eq. 10's ``M = diag(1 / sigma_q^2)`` (``nbpe.gain``'s
        ``q_weights``)."""
        return (1.0 / np.square(self.sigma_q(params))).astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class ExecutionResult:
    """Outcome of :func:`execute_action` (plain numpy values).

    Attributes:
      stop_time: waypoint index of the stop in ``[0, T]``; ``T`` = completed.
      reason: ``"wrench"``, ``"joint_offset"`` or ``"completed"``.
      wrench_offset: ``[T]`` eq. 11 (N): at waypoint 0 after settling, then the maximum over
        each segment's checked steps; NaN after the stop.
      joint_offset: ``[T]`` eq. 10 (dimensionless), same sampling; NaN after the stop.
      contact: ``[T]`` bool, a robot geom penetrated an object geom during the segment (ground
        truth for diagnostics; not used by the stopping rule).
      q_arm: ``[T, 7]`` measured arm joints (rad) at the end of each segment (at the stop for
        the stop waypoint); NaN after the stop.
      q_hand: ``[T, 19]`` measured hand joints (rad), same sampling.
      object_before, object_after: ``[7]`` object pose (position + wxyz) before the arm was
        placed and at the end (after retract).
      displacement_pos, displacement_angle: object motion (m, rad) between those poses.
      displacement_pos_at_stop, displacement_angle_at_stop: the same, ``hold_steps`` after the
        stop (before the retract; what the MJX rollouts measure).
      steps: physics steps simulated (without the twin run).
      data: the ``mujoco.MjData`` passed in, now in its final state.
      objects_before, objects_after: ``[K, 7]`` every object's pose (scenes with several
        objects: ``nbpe.scene.object_body`` order), before and at the end; row 0 is "the
        object" of the fields above.
      displacements_pos, displacements_angle: ``[K]`` each object's motion (m, rad) between
        those poses; ``displacements_pos_at_stop``, ``displacements_angle_at_stop`` the same at
        the stop. The stopping rule cannot tell which object the hand touched: these are ground
        truth from the simulator.
    """

    stop_time: int
    reason: str
    wrench_offset: np.ndarray
    joint_offset: np.ndarray
    contact: np.ndarray
    q_arm: np.ndarray
    q_hand: np.ndarray
    object_before: np.ndarray
    object_after: np.ndarray
    displacement_pos: float
    displacement_angle: float
    displacement_pos_at_stop: float
    displacement_angle_at_stop: float
    steps: int
    data: mujoco.MjData
    objects_before: np.ndarray | None = None
    objects_after: np.ndarray | None = None
    displacements_pos: np.ndarray | None = None
    displacements_angle: np.ndarray | None = None
    displacements_pos_at_stop: np.ndarray | None = None
    displacements_angle_at_stop: np.ndarray | None = None

    @property
    def stopped(self) -> bool:
        """Whether the action stopped before completing."""
        return self.reason != "completed"


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


def _mjx_numerics(config: ExecConfig) -> Callable[[mujoco.MjSpec], None]:
    def add(spec: mujoco.MjSpec) -> None:
        for name in ("max_geom_pairs", "max_contact_points"):
            value = getattr(config, name)
            if value > 0:
                spec.add_numeric(name=name, data=[float(value)])
    return add


def build_execution_model(scene: Scene, *, config: ExecConfig = ExecConfig(),
                          extras: Sequence[Callable[[mujoco.MjSpec], None]] = (),
                          table_plane: bool = True) -> mujoco.MjModel:
    """The scene with the robot attached at ``scene.robot_base``, set up for execution.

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
    spec = build_spec(scene, extras=[functools.partial(robot.attach, base_pose=scene.robot_base),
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


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Addresses of the robot and the object in one model."""

    idx: robot.RobotIndex
    obj_qpos: int
    obj_dof: int
    robot_dofs: tuple[int, ...]
    lead: np.ndarray  # [7] s, velocity lead of the arm servos
    ctrl_lo: np.ndarray  # [7]
    ctrl_hi: np.ndarray  # [7]
    robot_geom: np.ndarray  # [ngeom] bool
    object_geom: np.ndarray  # [ngeom] bool
    timestep: float
    rest_pose: np.ndarray  # [7] the object's pose in the model (qpos0)
    objects_qpos: tuple[int, ...] = ()  # qpos address of every object's free joint (0 first)
    objects_dof: tuple[int, ...] = ()


def _layout(model: mujoco.MjModel, config: ExecConfig) -> _Layout:
    idx = robot.robot_index(model)
    if len(idx.arm_qpos) != robot.N_ARM:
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
    lead = (kv + damping) / kp if config.velocity_lead else np.zeros(robot.N_ARM)
    base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, robot.PREFIX + robot.BASE_BODY)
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
    return _Layout(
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


# --------------------------------------------------------------------------------------------
# Plan: controls and synergy references per physics step (shared by both engines)
# --------------------------------------------------------------------------------------------


@pytree_dataclass
class _Plan:
    """Controls of one action, per segment ``t = 1..T-1`` and substep ``k = 1..n``.

    Attributes:
      arm0: ``[7]`` pre-action arm configuration (targets while settling).
      motor0: ``[]`` synergy motor ctrl while settling.
      hand0: ``[19]`` contact-free hand posture q0(0).
      arm: ``[T-1, n, 7]`` arm position targets (with the velocity lead, clipped).
      motor: ``[T-1, n]`` motor ctrl.
      q_ref: ``[T-1, n, 19]`` synergy model's contact-free hand posture at each step.
      poke: ``[]`` bool, lock the poke posture.
    """

    arm0: Array
    motor0: Array
    hand0: Array
    arm: Array
    motor: Array
    q_ref: Array
    poke: Array


def _plan(params: SynergyParams, action: Actions, lead: Array, lo: Array, hi: Array,
          substeps: int, dt: float) -> _Plan:
    q = jnp.asarray(action.q_arm, jnp.float32)
    sigma = jnp.asarray(action.sigma, jnp.float32)
    prim = jnp.asarray(action.primitive, jnp.int32)
    t_n = q.shape[0]
    s = jnp.arange(1, substeps + 1, dtype=jnp.float32) / substeps
    first = jnp.arange(1, t_n) == 1  # [T-1]
    # Ease in over the first segment (alpha' = 0 at the start, 1 at its end).
    alpha = jnp.where(first[:, None], 2 * s**2 - s**3, s[None])  # [T-1, n]
    rate = jnp.where(first[:, None], 4 * s - 3 * s**2, 1.0) / (substeps * dt)  # d alpha / dt
    dq = q[1:] - q[:-1]  # [T-1, 7]
    arm = q[:-1, None] + alpha[..., None] * dq[:, None]
    arm = jnp.clip(arm + jnp.asarray(lead, jnp.float32) * rate[..., None] * dq[:, None],
                   jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32))
    sig = sigma[:-1, None] + alpha * (sigma[1:] - sigma[:-1])[:, None]  # [T-1, n]
    return _Plan(
        arm0=q[0], motor0=robot.tendon_ctrl(params, prim, sigma[0]),
        hand0=robot.hand_posture(params, prim, sigma[0]), arm=arm,
        motor=robot.tendon_ctrl(params, prim, sig), q_ref=robot.hand_posture(params, prim, sig),
        poke=prim == robot.POKE)


_plan_jit = jax.jit(_plan, static_argnames=("substeps", "dt"))


def _check_action(action: Actions) -> int:
    if not isinstance(action, Actions):
        raise ValueError(f"action must be an nbpe.types.Actions, got {type(action).__name__}")
    q = np.shape(action.q_arm)
    if len(q) != 2 or q[1] != robot.N_ARM:
        raise ValueError(f"action.q_arm must be [T, {robot.N_ARM}] (one action, unbatched), got "
                         f"{q}")
    t_n = q[0]
    if t_n < 2:
        raise ValueError(f"action needs at least 2 waypoints, got T = {t_n}")
    if np.shape(action.sigma) != (t_n,) or np.shape(action.primitive) != ():
        raise ValueError(f"action.sigma must be [T] = [{t_n}] and action.primitive a scalar, got "
                         f"{np.shape(action.sigma)}, {np.shape(action.primitive)}")
    if not np.all(np.isfinite(np.asarray(action.q_arm))):
        raise ValueError("action.q_arm has non-finite joint angles")
    return t_n


# --------------------------------------------------------------------------------------------
# Offsets (eqs. 10-11) in numpy, the same formulas as nbpe.robot's
# --------------------------------------------------------------------------------------------


def _wrench_offset_np(f, tau, f0, tau0, lam: float) -> float:
    return float(np.linalg.norm(f - f0) + np.linalg.norm(tau - tau0) / lam)


def _joint_offset_np(dq, sigma_q) -> float:
    return float(np.sqrt(np.sum(np.square(dq / sigma_q))))


# --------------------------------------------------------------------------------------------
# C engine
# --------------------------------------------------------------------------------------------


def _object_pose(data: mujoco.MjData, lay: _Layout) -> np.ndarray:
    return data.qpos[lay.obj_qpos:lay.obj_qpos + 7].copy()


def _object_poses(data: mujoco.MjData, lay: _Layout) -> np.ndarray:
    """``[K, 7]`` every object's pose (the first is :func:`_object_pose`)."""
    adr = lay.objects_qpos or (lay.obj_qpos,)
    return np.stack([data.qpos[a:a + 7].copy() for a in adr])


def _pose_change(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    dot = abs(float(np.dot(a[3:] / np.linalg.norm(a[3:]), b[3:] / np.linalg.norm(b[3:]))))
    return float(np.linalg.norm(b[:3] - a[:3])), 2.0 * math.acos(min(1.0, dot))


def _sensors(data: mujoco.MjData, lay: _Layout) -> tuple[np.ndarray, np.ndarray]:
    i, j = lay.idx.force_adr, lay.idx.torque_adr
    return data.sensordata[i:i + 3].copy(), data.sensordata[j:j + 3].copy()


def _robot_object_contact(model: mujoco.MjModel, data: mujoco.MjData, lay: _Layout) -> bool:
    if data.ncon == 0:
        return False
    g1, g2 = data.contact.geom1[:data.ncon], data.contact.geom2[:data.ncon]
    pen = data.contact.dist[:data.ncon] < 0
    ro = (lay.robot_geom[g1] & lay.object_geom[g2]) | (lay.object_geom[g1] & lay.robot_geom[g2])
    return bool(np.any(ro & pen))


def _place(model: mujoco.MjModel, data: mujoco.MjData, lay: _Layout, plan: dict) -> None:
    """The free-space segment: put the robot at the pre-action configuration, at rest."""
    idx = lay.idx
    data.qpos[list(idx.arm_qpos)] = plan["arm0"]
    data.qpos[list(idx.hand_qpos)] = plan["hand0"]
    data.qvel[list(lay.robot_dofs)] = 0.0
    data.qacc_warmstart[list(lay.robot_dofs)] = 0.0
    data.ctrl[list(idx.arm_actuators)] = plan["arm0"]
    data.ctrl[idx.motor] = plan["motor0"]
    data.eq_active[list(idx.poke_eq)] = bool(plan["poke"])
    mujoco.mj_forward(model, data)


def _step(model, data, lay: _Layout, arm, motor) -> None:
    data.ctrl[list(lay.idx.arm_actuators)] = arm
    data.ctrl[lay.idx.motor] = motor
    mujoco.mj_step(model, data)


def _twin_reference(model: mujoco.MjModel, data: mujoco.MjData, lay: _Layout,
                    plan: dict, config: ExecConfig) -> dict:
    """Run the plan with the object moved far away: contact-free sensor and hand references."""
    twin = mujoco.MjData(model)
    mujoco.mj_copyData(twin, model, data)
    # Every object goes, by the same offset: their arrangement (and resting contacts) is kept.
    for qa, da in zip(lay.objects_qpos or (lay.obj_qpos,), lay.objects_dof or (lay.obj_dof,),
                      strict=True):
        twin.qpos[qa:qa + 3] += _FAR
        twin.qvel[da:da + 6] = 0.0
    mujoco.mj_forward(model, twin)
    for _ in range(config.settle_steps):
        _step(model, twin, lay, plan["arm0"], plan["motor0"])
    n_seg, n_sub = plan["motor"].shape
    f = np.zeros((n_seg, n_sub, 3))
    tau = np.zeros((n_seg, n_sub, 3))
    q = np.zeros((n_seg, n_sub, robot.N_HAND))
    f0, tau0 = _sensors(twin, lay)
    q0 = twin.qpos[list(lay.idx.hand_qpos)].copy()
    hand = list(lay.idx.hand_qpos)
    for t in range(n_seg):
        for k in range(n_sub):
            _step(model, twin, lay, plan["arm"][t, k], plan["motor"][t, k])
            f[t, k], tau[t, k] = _sensors(twin, lay)
            q[t, k] = twin.qpos[hand]
    return dict(f0=f0, tau0=tau0, q0=q0, f=f, tau=tau, q=q)


def execute_action(model: mujoco.MjModel, data: mujoco.MjData, geom: RobotGeometry,
                   params: SynergyParams, action_one: Actions, *,
                   config: ExecConfig = ExecConfig(), key: Array | None = None
                   ) -> ExecutionResult:
    """Execute one action in MuJoCo's C engine with the stopping rules of eqs. 10-11.

    Args:
      model: a scene with the robot attached; :func:`build_execution_model` sets the
        ``implicitfast`` integrator the robot is tuned for and the solver limits the MJX
        rollouts use (a plain ``scene.build_model`` + ``robot.attach`` model integrates with
        Euler; it runs, with slightly different contact timing).
      data: its state; the object (free body ``"object"``) is wherever earlier actions left it.
        Modified in place and returned as ``result.data``.
      geom: the robot geometry (used to check the action's joint count; the sphere model of the
        executed configurations is :func:`executed_sweep`).
      params: synergy parameters of the same model.
      action_one: one action (``primitive []``, ``wrist [T, 7]``, ``sigma [T]``,
        ``q_arm [T, 7]``).
      config: controller, thresholds and references.
      key: PRNG key for the measurement noise (required iff ``config.noisy``).
    Returns: :class:`ExecutionResult`.
    """
    t_n = _check_action(action_one)
    if config.noisy and key is None:
        raise ValueError("config has measurement noise (ft_noise_*/joint_noise > 0): pass key=")
    if int(np.shape(geom.arm_lower)[0]) != robot.N_ARM:
        raise ValueError("geom does not describe the 7-joint arm")
    lay = _layout(model, config)
    planned = _plan_jit(params, action_one, lay.lead, lay.ctrl_lo, lay.ctrl_hi,
                        substeps=config.substeps, dt=lay.timestep)
    plan = {f.name: np.asarray(getattr(planned, f.name), np.float64)
            for f in dataclasses.fields(planned)}
    plan["poke"] = bool(planned.poke)
    sigma_q = config.sigma_q(params).astype(np.float64)
    hand, arm_q = list(lay.idx.hand_qpos), list(lay.idx.arm_qpos)
    n_sub = config.substeps
    check = np.ones(n_sub, bool) if config.monitor == "substep" else np.arange(n_sub) == n_sub - 1

    # Measurement noise of every reading the stopping rule sees: waypoint 0, then each step.
    noise = np.zeros((1 + (t_n - 1) * n_sub, 6 + robot.N_HAND))
    if config.noisy:
        noise = np.asarray(jax.random.normal(key, noise.shape)) * config.noise_scale()

    def measured(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f, tau = _sensors(data, lay)
        e = noise[i]
        return f + e[:3], tau + e[3:6], data.qpos[hand] + e[6:]

    before = _object_pose(data, lay)
    all_before = _object_poses(data, lay)
    _place(model, data, lay, plan)
    ref = _twin_reference(model, data, lay, plan, config) if config.reference == "twin" else None
    steps = 0
    for _ in range(config.settle_steps):
        _step(model, data, lay, plan["arm0"], plan["motor0"])
        steps += 1

    nan = np.full(t_n, np.nan)
    w_off, q_off, contact = nan.copy(), nan.copy(), np.zeros(t_n, bool)
    q_arm_m, q_hand_m = np.full((t_n, robot.N_ARM), np.nan), np.full((t_n, robot.N_HAND), np.nan)
    f, tau, qh = measured(0)
    if ref is None:
        f0, tau0 = f.copy(), tau.copy()
        ref_f0, ref_t0, ref_q0 = f0, tau0, plan["hand0"]
    else:
        ref_f0, ref_t0, ref_q0 = ref["f0"], ref["tau0"], ref["q0"]
    w_off[0] = _wrench_offset_np(f, tau, ref_f0, ref_t0, config.lam)
    q_off[0] = _joint_offset_np(qh - ref_q0, sigma_q)
    contact[0] = _robot_object_contact(model, data, lay)
    q_arm_m[0], q_hand_m[0] = data.qpos[arm_q], data.qpos[hand]
    stop, reason = t_n, "completed"
    if w_off[0] > config.wrench_threshold:
        stop, reason = 0, "wrench"
    elif q_off[0] > config.q_thres:
        stop, reason = 0, "joint_offset"

    t = 1
    while stop == t_n and t < t_n:
        w_max = q_max = -np.inf
        for k in range(n_sub):
            _step(model, data, lay, plan["arm"][t - 1, k], plan["motor"][t - 1, k])
            steps += 1
            contact[t] |= _robot_object_contact(model, data, lay)
            if not check[k]:
                continue
            f, tau, qh = measured(1 + (t - 1) * n_sub + k)
            if ref is None:
                fr, tr, qr = f0, tau0, plan["q_ref"][t - 1, k]
            else:
                fr, tr, qr = ref["f"][t - 1, k], ref["tau"][t - 1, k], ref["q"][t - 1, k]
            w = _wrench_offset_np(f, tau, fr, tr, config.lam)
            dq = _joint_offset_np(qh - qr, sigma_q)
            w_max, q_max = max(w_max, w), max(q_max, dq)
            if w > config.wrench_threshold:
                stop, reason = t, "wrench"
            elif dq > config.q_thres:
                stop, reason = t, "joint_offset"
            if stop < t_n:
                break
        w_off[t], q_off[t] = w_max, q_max
        q_arm_m[t], q_hand_m[t] = data.qpos[arm_q], data.qpos[hand]
        t += 1

    # Hold the measured configuration (the servo stops where the arm is), then measure.
    hold_arm = data.qpos[arm_q].copy()
    hold_motor = float(data.ctrl[lay.idx.motor])
    for _ in range(config.hold_steps):
        _step(model, data, lay, hold_arm, hold_motor)
        steps += 1
    at_stop = _object_pose(data, lay)
    all_at_stop = _object_poses(data, lay)

    if config.retract:
        # Open the hand (tendon slack; poke stays locked) and back out along the executed path.
        slack = float(params.ctrl_slack)
        last = min(stop, t_n - 1)
        path = np.concatenate([hold_arm[None], plan["arm0"][None] if last == 0 else
                               np.asarray(action_one.q_arm, np.float64)[last - 1::-1]])
        for a, b in zip(path[:-1], path[1:], strict=True):
            for s in np.arange(1, n_sub + 1) / n_sub:
                _step(model, data, lay, a + s * (b - a), slack)
                steps += 1
        for _ in range(config.settle_steps):
            _step(model, data, lay, plan["arm0"], slack)
            steps += 1
    after = _object_pose(data, lay)
    all_after = _object_poses(data, lay)
    d_pos, d_ang = _pose_change(before, after)
    s_pos, s_ang = _pose_change(before, at_stop)
    d_all = np.asarray([_pose_change(a, b) for a, b in zip(all_before, all_after, strict=True)])
    s_all = np.asarray([_pose_change(a, b) for a, b in zip(all_before, all_at_stop,
                                                             strict=True)])
    return ExecutionResult(
        stop_time=int(stop), reason=reason, wrench_offset=w_off, joint_offset=q_off,
        contact=contact, q_arm=q_arm_m, q_hand=q_hand_m, object_before=before,
        object_after=after, displacement_pos=d_pos, displacement_angle=d_ang,
        displacement_pos_at_stop=s_pos, displacement_angle_at_stop=s_ang, steps=steps,
        data=data, objects_before=all_before, objects_after=all_after,
        displacements_pos=d_all[:, 0], displacements_angle=d_all[:, 1],
        displacements_pos_at_stop=s_all[:, 0], displacements_angle_at_stop=s_all[:, 1])


def executed_sweep(geom: RobotGeometry, params: SynergyParams, action_one: Actions,
                   result: ExecutionResult) -> Sweep:
    """The action's :class:`nbpe.types.Sweep` with the *measured* configurations: sphere centres
    at waypoints ``t <= stop_time`` come from the executed arm and hand joints, later ones are the
    nominal path's (never swept; ``gain.swept_cells(sweep, spec, until=stop_time)`` reads only
    ``t < stop_time``). Labels, contact Jacobians and compliance are the nominal sweep's."""
    nominal = robot.sweep(geom, params, action_one)
    t_n = int(np.shape(action_one.q_arm)[0])
    done = np.arange(t_n) <= min(result.stop_time, t_n - 1)
    q_arm = np.where(done[:, None], np.nan_to_num(result.q_arm), np.asarray(action_one.q_arm))
    q0 = np.asarray(robot.hand_posture(params, action_one.primitive, action_one.sigma))
    q_hand = np.where(done[:, None], np.nan_to_num(result.q_hand), q0)
    centers = jax.vmap(lambda qa, qh: robot.sphere_centers(geom, qa, qh))(
        jnp.asarray(q_arm, jnp.float32), jnp.asarray(q_hand, jnp.float32))
    return dataclasses.replace(nominal, centers=centers)


# --------------------------------------------------------------------------------------------
# MJX: many (action, object pose) pairs at once
# --------------------------------------------------------------------------------------------


@pytree_dataclass
class MjxRolloutResult:
    """Outcome of a batch of MJX rollouts (leading axis ``N`` pairs; ``T`` waypoints).

    Attributes:
      stop_time: ``[N]`` int32 waypoint of the stop, ``T`` = completed.
      reason: ``[N]`` int32 index into :data:`REASONS`.
      wrench_offset: ``[N, T]`` eq. 11 (N) at waypoint 0 and the maximum over each segment's
        checked steps; NaN after the stop.
      joint_offset: ``[N, T]`` eq. 10, same sampling.
      contact: ``[N, T]`` bool, a robot geom penetrated an object geom during the segment
        (before the stop; ground truth for diagnostics).
      disp_pos, disp_angle: ``[N, T]`` object displacement (m, rad) at the end of each segment
        from its pose after settling (hypothesis poses need not rest exactly on the table).
      disp_pos_at_stop, disp_angle_at_stop: ``[N]`` the same ``hold_steps`` after the stop (or
        the end of the path).
      finite: ``[N]`` bool, the state (and the pair's twin reference) stayed finite throughout.
    """

    stop_time: Array
    reason: Array
    wrench_offset: Array
    joint_offset: Array
    contact: Array
    disp_pos: Array
    disp_angle: Array
    disp_pos_at_stop: Array
    disp_angle_at_stop: Array
    finite: Array


@pytree_dataclass
class _Reference:
    """Contact-free sensor and hand readings of one plan (from its twin run).

    ``f0, tau0 [3]``, ``q0 [19]`` at the end of settling; ``f, tau [T-1, n, 3]``,
    ``q [T-1, n, 19]`` after every step of every segment."""

    f0: Array
    tau0: Array
    q0: Array
    f: Array
    tau: Array
    q: Array


def _pose_change_jnp(a: Array, b: Array) -> tuple[Array, Array]:
    qa = a[3:] / jnp.linalg.norm(a[3:])
    qb = b[3:] / jnp.linalg.norm(b[3:])
    dot = jnp.minimum(jnp.abs(jnp.dot(qa, qb)), 1.0)
    return jnp.linalg.norm(b[:3] - a[:3]), 2.0 * jnp.arccos(dot)


def _flat_controls(plan: _Plan, ref: _Reference, config: ExecConfig) -> dict[str, Array]:
    """Per-physics-step inputs of one rollout: ``settle_steps``, then ``T - 1`` segments of
    ``substeps``, then ``hold_steps``; ``S`` steps in all."""
    t_n = plan.arm.shape[0] + 1
    n, ns, nh = config.substeps, config.settle_steps, config.hold_steps
    nj = plan.hand0.shape[0]

    def rows(first, seg, last):  # settle rows, segment rows [T-1, n, ...], hold rows
        seg = seg.reshape(-1, *seg.shape[2:])
        return jnp.concatenate([jnp.broadcast_to(first, (ns, *seg.shape[1:])), seg,
                                jnp.broadcast_to(last, (nh, *seg.shape[1:]))])

    synergy = config.reference == "synergy"
    q_ref = plan.q_ref if synergy else ref.q
    check_sub = (jnp.ones(n, bool) if config.monitor == "substep"
                 else jnp.arange(n) == n - 1)
    seg_id = jnp.broadcast_to(jnp.arange(1, t_n, dtype=jnp.int32)[:, None], (t_n - 1, n))
    eval0 = jnp.zeros((ns,), bool).at[-1].set(True)
    return dict(
        arm=rows(plan.arm0, plan.arm, plan.arm[-1, -1]),
        motor=rows(plan.motor0, plan.motor, plan.motor[-1, -1]),
        f=rows(ref.f0, ref.f, jnp.zeros(3)), tau=rows(ref.tau0, ref.tau, jnp.zeros(3)),
        q=rows(plan.hand0 if synergy else ref.q0, q_ref, jnp.zeros(nj)),
        seg=jnp.concatenate([jnp.zeros((ns,), jnp.int32), seg_id.reshape(-1),
                             jnp.full((nh,), t_n, jnp.int32)]),
        check=jnp.concatenate([eval0, jnp.broadcast_to(check_sub, (t_n - 1, n)).reshape(-1),
                               jnp.zeros((nh,), bool)]),
        eval0=jnp.concatenate([eval0, jnp.zeros(((t_n - 1) * n + nh,), bool)]),
        i=jnp.arange(ns + (t_n - 1) * n + nh, dtype=jnp.int32))


def _mjx_lane(mx: Any, d0: Any, lay: _Layout, plan: _Plan, pose: Array, ref: _Reference,
              w_th: Array, q_th: Array, key: Array, *, config: ExecConfig
              ) -> tuple[dict, _Reference]:
    """One rollout in MJX (vmapped over lanes by the caller): a single ``lax.scan`` over all
    physics steps (one ``mjx.step`` in the program), the stopping rule inside it with a
    "stopped" flag that freezes the stop time and switches the controller to holding. Returns
    the pair's outcome and the lane's own per-step sensor/hand readings (the reference when this
    lane is a twin run)."""
    from mujoco import mjx

    idx = lay.idx
    arm_q, hand_q = jnp.asarray(idx.arm_qpos), jnp.asarray(idx.hand_qpos)
    arm_act = jnp.asarray(idx.arm_actuators)
    oq = lay.obj_qpos
    fa, ta = idx.force_adr, idx.torque_adr
    sigma_q = jnp.asarray(config.sigma_q(), jnp.float32)
    robot_geom = jnp.asarray(lay.robot_geom)
    object_geom = jnp.asarray(lay.object_geom)
    t_n = plan.arm.shape[0] + 1
    synergy = config.reference == "synergy"
    xs = _flat_controls(plan, ref, config)
    scale = jnp.asarray(config.noise_scale())

    qpos = d0.qpos.at[oq:oq + 7].set(pose).at[arm_q].set(plan.arm0).at[hand_q].set(plan.hand0)
    ctrl = d0.ctrl.at[arm_act].set(plan.arm0).at[idx.motor].set(plan.motor0)
    eq = d0.eq_active.at[jnp.asarray(idx.poke_eq)].set(plan.poke)
    d = d0.replace(qpos=qpos, qvel=jnp.zeros_like(d0.qvel), ctrl=ctrl, eq_active=eq)

    def touching(d: Any) -> Array:
        c = d._impl.contact
        ro = (robot_geom[c.geom1] & object_geom[c.geom2]) | (object_geom[c.geom1] &
                                                              robot_geom[c.geom2])
        return jnp.any(ro & (c.dist < 0))

    zero3 = jnp.zeros(3, jnp.float32)
    init = dict(d=d, stopped=jnp.zeros((), bool), stop=jnp.int32(t_n),
                reason=jnp.int32(COMPLETED), hold_arm=plan.arm0, hold_motor=plan.motor0,
                since=jnp.int32(0), captured=jnp.zeros((), bool), at_stop=pose,
                start=pose, f0=zero3, tau0=zero3, finite=jnp.ones((), bool))

    def step(s: dict, x: dict) -> tuple[dict, tuple]:
        d = s["d"]
        # The path ended without a stop: hold the measured configuration from here on.
        done = ~s["stopped"] & (x["seg"] == t_n)
        s = dict(s, stopped=s["stopped"] | done, since=jnp.where(done, 0, s["since"]),
                 hold_arm=jnp.where(done, d.qpos[arm_q], s["hold_arm"]),
                 hold_motor=jnp.where(done, x["motor"], s["hold_motor"]))
        was = s["stopped"]
        arm = jnp.where(was, s["hold_arm"], x["arm"])
        motor = jnp.where(was, s["hold_motor"], x["motor"])
        d = mjx.step(mx, d.replace(ctrl=d.ctrl.at[arm_act].set(arm).at[idx.motor].set(motor)))
        f, tau, qh = d.sensordata[fa:fa + 3], d.sensordata[ta:ta + 3], d.qpos[hand_q]
        obj = d.qpos[oq:oq + 7]
        # Displacement is measured from the object's pose after settling (a hypothesis pose
        # need not rest exactly on the table).
        start = jnp.where(x["eval0"], obj, s["start"])
        if config.noisy:  # measurement noise on what the stopping rule reads
            e = jax.random.normal(jax.random.fold_in(key, x["i"]), scale.shape) * scale
            fm, taum, qm = f + e[:3], tau + e[3:6], qh + e[6:]
        else:
            fm, taum, qm = f, tau, qh
        f0 = jnp.where(x["eval0"], fm, s["f0"])
        tau0 = jnp.where(x["eval0"], taum, s["tau0"])
        fr, tr = (f0, tau0) if synergy else (x["f"], x["tau"])
        w = robot.wrench_offset_norm(fm, taum, fr, tr, lam=config.lam)
        dq = robot.joint_offset_norm(qm - x["q"], sigma_q)
        active = ~was & x["check"]
        hw = active & (w > w_th)
        hq = active & ~hw & (dq > q_th)
        new = hw | hq
        since = jnp.where(new, 0, jnp.where(was, s["since"] + 1, s["since"]))
        stopped = was | new
        take = stopped & ~s["captured"] & (since >= config.hold_steps)
        s = dict(
            d=d, stopped=stopped, stop=jnp.where(new, x["seg"], s["stop"]),
            reason=jnp.where(hw, WRENCH, jnp.where(hq, JOINT_OFFSET, s["reason"])),
            hold_arm=jnp.where(new, d.qpos[arm_q], s["hold_arm"]),
            hold_motor=jnp.where(new, motor, s["hold_motor"]), since=since,
            captured=s["captured"] | take, at_stop=jnp.where(take, obj, s["at_stop"]),
            start=start, f0=f0, tau0=tau0, finite=s["finite"] & jnp.all(jnp.isfinite(d.qpos)))
        nan = jnp.float32(jnp.nan)
        dp, da = _pose_change_jnp(start, obj)
        rec = (jnp.where(active, w, nan), jnp.where(active, dq, nan), ~was & touching(d), dp,
               da, f, tau, qh)
        return s, rec

    s, (w, dq, touch, dp, da, f, tau, qh) = jax.lax.scan(step, init, xs)
    ns, n = config.settle_steps, config.substeps
    seg = slice(ns, ns + (t_n - 1) * n)

    def per_segment(v, reduce):
        return reduce(v[seg].reshape(t_n - 1, n), axis=1)

    def first(v, reduce):
        return jnp.concatenate([v[ns - 1:ns], per_segment(v, reduce)])

    # A segment the lane never evaluated (it had stopped) stays NaN: nanmax of all-NaN is NaN.
    wmax = jnp.where(jnp.all(jnp.isnan(w[seg].reshape(t_n - 1, n)), axis=1), jnp.nan,
                     per_segment(jnp.nan_to_num(w, nan=-jnp.inf), jnp.max))
    qmax = jnp.where(jnp.all(jnp.isnan(dq[seg].reshape(t_n - 1, n)), axis=1), jnp.nan,
                     per_segment(jnp.nan_to_num(dq, nan=-jnp.inf), jnp.max))
    w0, q0 = w[ns - 1], dq[ns - 1]
    last = lambda v: v[seg].reshape(t_n - 1, n, *v.shape[1:])[:, -1]  # noqa: E731
    sp, sa = _pose_change_jnp(s["start"], s["at_stop"])
    out = dict(
        stop_time=s["stop"], reason=s["reason"],
        wrench_offset=jnp.concatenate([w0[None], wmax]),
        joint_offset=jnp.concatenate([q0[None], qmax]),
        contact=first(touch, jnp.any),
        disp_pos=jnp.concatenate([jnp.zeros(1), last(dp)]),
        disp_angle=jnp.concatenate([jnp.zeros(1), last(da)]),
        disp_pos_at_stop=sp, disp_angle_at_stop=sa, finite=s["finite"])
    i0 = ns - 1
    shape = (t_n - 1, n)
    own = _Reference(f0=f[i0], tau0=tau[i0], q0=qh[i0], f=f[seg].reshape(*shape, 3),
                     tau=tau[seg].reshape(*shape, 3), q=qh[seg].reshape(*shape, -1))
    return out, own


def _pad_to(x: Array, n: int) -> Array:
    extra = n - x.shape[0]
    return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[:1], extra, axis=0)], axis=0)


def make_mjx_rollout(model: mujoco.MjModel, params: SynergyParams,
                     config: ExecConfig = ExecConfig(), *, batch_size: int = 64,
                     devices: Sequence[jax.Device] | None = None
                     ) -> Callable[..., MjxRolloutResult]:
    """Build the batched MJX rollout of (action, object pose) pairs (optax-style factory).

    Every pair runs the plan, controller and stopping rule of :func:`execute_action` with the
    object's free joint placed at its pose (``"twin"`` references come from one extra rollout per
    action with the object moved away, through the same compiled function). Pairs are processed
    in chunks of ``batch_size`` lanes (``vmap`` on accelerators, ``lax.map`` on CPU; one
    ``lax.scan`` over all physics steps inside),
    each chunk sharded over ``devices`` along the pair axis (``jax.sharding``; model replicated).

    Args:
      model: :func:`build_execution_model` output (convex geoms only).
      params: synergy parameters of the model.
      config: as for :func:`execute_action`.
      batch_size: lanes per compiled call (rounded up to a multiple of the device count).
      devices: local devices to shard over (default: the default device only).

    Returns:
      ``rollout(actions, pair_action, poses, *, wrench_threshold=None, q_thres=None)
      -> MjxRolloutResult`` with ``actions`` an :class:`nbpe.types.Actions` batch ``[A]``,
      ``pair_action [N]`` int indices into it, ``poses [N, 7]`` object poses and optional
      per-pair thresholds ``[N]`` (default ``config``'s; ``inf`` disables a rule, e.g. to record
      the offsets of a whole path) and ``key`` (required iff ``config.noisy``; one stream per
      pair). ``rollout.stats`` holds the last call's timing
      (``wall_s``, ``physics_steps``, ``steps_per_s``, ``lanes``).
    """
    from mujoco import mjx

    lay = _layout(model, config)
    devices = list(devices) if devices is not None else [jax.devices()[0]]
    if not devices:
        raise ValueError("devices is empty")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    n_dev = len(devices)
    chunk = -(-batch_size // n_dev) * n_dev
    mesh = Mesh(np.asarray(devices), ("p",))
    lanes = NamedSharding(mesh, P("p"))
    replicated = NamedSharding(mesh, P())
    mx = jax.device_put(mjx.put_model(model), replicated)
    d0 = jax.device_put(mjx.make_data(mx), replicated)
    platform = devices[0].platform
    plans = jax.jit(jax.vmap(functools.partial(_plan, substeps=config.substeps,
                                               dt=lay.timestep),
                             in_axes=(None, 0, None, None, None)))

    lane = functools.partial(_mjx_lane, mx, d0, lay, config=config)

    def lanes_fn(plan, pose, ref, w_th, q_th, keys):
        args = (plan, pose, ref, w_th, q_th, keys)
        if platform == "cpu":
            # One lane after another: vmapped, MJX's Newton solver makes a batched LAPACK
            # Cholesky whose parallel split deadlocked XLA's CPU thread pool on 2 cores, and
            # batching buys little on a CPU.
            return jax.lax.map(lambda a: lane(*a), args)
        return jax.vmap(lane)(*args)

    run = jax.jit(lanes_fn, compiler_options=_CPU_OPTIONS if platform == "cpu" else None)
    stats: dict[str, float] = {}

    def run_chunks(plan: _Plan, pose: Array, ref: _Reference, w_th: Array, q_th: Array,
                   keys: Array):
        n = pose.shape[0]
        n_pad = -(-n // chunk) * chunk
        args = jax.tree.map(lambda x: _pad_to(x, n_pad), (plan, pose, ref, w_th, q_th, keys))
        outs, refs = [], []
        for i in range(0, n_pad, chunk):
            part = jax.tree.map(lambda x, i=i: jax.device_put(x[i:i + chunk], lanes), args)
            o, r = run(*part)
            outs.append(o)
            refs.append(r)
        cat = lambda *x: jnp.concatenate(x)[:n]  # noqa: E731
        return jax.tree.map(cat, *outs), jax.tree.map(cat, *refs), n_pad

    def rollout(actions: Actions, pair_action: Any, poses: Any, *,
                wrench_threshold: Any = None, q_thres: Any = None,
                key: Array | None = None) -> MjxRolloutResult:
        if not isinstance(actions, Actions):
            raise ValueError(f"actions must be an nbpe.types.Actions batch, got "
                             f"{type(actions).__name__}")
        q = np.shape(actions.q_arm)
        if len(q) != 3 or q[2] != robot.N_ARM or q[1] < 2:
            raise ValueError(f"actions.q_arm must be [A, T >= 2, {robot.N_ARM}], got {q}")
        a_n, t_n = q[0], q[1]
        pair_action = np.asarray(pair_action)
        poses = np.asarray(poses, np.float32)
        n = pair_action.shape[0] if pair_action.ndim == 1 else -1
        if n < 1 or poses.shape != (n, 7):
            raise ValueError(f"pair_action must be [N] and poses [N, 7]; got "
                             f"{pair_action.shape}, {poses.shape}")
        if not np.issubdtype(pair_action.dtype, np.integer) or np.any(pair_action < 0) or \
                np.any(pair_action >= a_n):
            raise ValueError(f"pair_action must hold action indices in [0, {a_n})")
        if not np.all(np.isfinite(poses)):
            raise ValueError("poses has non-finite entries")
        poses = poses.copy()
        poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)

        def thresholds(v, default, name):
            v = np.full((n,), default, np.float32) if v is None else np.broadcast_to(
                np.asarray(v, np.float32), (n,))
            if np.any(np.isnan(v)) or np.any(v <= 0):
                raise ValueError(f"{name} must be positive (inf disables the rule)")
            return jnp.asarray(v)

        if config.noisy and key is None:
            raise ValueError("config has measurement noise (ft_noise_*/joint_noise > 0): pass "
                             "key=")
        keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, n)
        w_th = thresholds(wrench_threshold, config.wrench_threshold, "wrench_threshold")
        q_th = thresholds(q_thres, config.q_thres, "q_thres")
        t0 = time.perf_counter()
        plan = plans(params, actions, lay.lead, lay.ctrl_lo, lay.ctrl_hi)
        nj = robot.N_HAND
        shape = (a_n, t_n - 1, config.substeps)
        ref = _Reference(f0=jnp.zeros((a_n, 3)), tau0=jnp.zeros((a_n, 3)),
                         q0=jnp.zeros((a_n, nj)), f=jnp.zeros((*shape, 3)),
                         tau=jnp.zeros((*shape, 3)), q=jnp.zeros((*shape, nj)))
        lanes_run = 0
        if config.reference == "twin":
            # The twin object stands upright (the scene's pose) far away on the table plane.
            far_pose = np.concatenate([lay.rest_pose[:3] + _FAR, lay.rest_pose[3:]])
            far = jnp.broadcast_to(jnp.asarray(far_pose, jnp.float32), (a_n, 7))
            inf = jnp.full((a_n,), jnp.inf, jnp.float32)
            twin_out, ref, pad = run_chunks(plan, far, ref, inf, inf,
                                            keys[:1].repeat(a_n, axis=0))
            lanes_run += pad
            ref_ok = twin_out["finite"] & jax.vmap(
                lambda r: jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in
                                             jax.tree.leaves(r)])))(ref)
        else:
            ref_ok = jnp.ones((a_n,), bool)
        sel = jnp.asarray(pair_action, jnp.int32)
        take = lambda x: x[sel]  # noqa: E731
        out, _, pad = run_chunks(jax.tree.map(take, plan), jnp.asarray(poses),
                                 jax.tree.map(take, ref), w_th, q_th, keys)
        out = dict(out, finite=out["finite"] & ref_ok[sel])
        out = jax.block_until_ready(out)
        lanes_run += pad
        wall = time.perf_counter() - t0
        steps_per_lane = (config.settle_steps + (t_n - 1) * config.substeps +
                          config.hold_steps)
        stats.update(wall_s=wall, lanes=lanes_run, physics_steps=lanes_run * steps_per_lane,
                     steps_per_s=lanes_run * steps_per_lane / wall, chunk=chunk,
                     devices=n_dev, platform=platform)
        return MjxRolloutResult(**out)

    rollout.stats = stats
    return rollout


def make_c_rollout(model: mujoco.MjModel, geom: RobotGeometry, params: SynergyParams,
                   config: ExecConfig = ExecConfig()) -> Callable[..., MjxRolloutResult]:
    """The rollout of :func:`make_mjx_rollout`, one pair at a time in MuJoCo's C engine.

    Each pair is :func:`execute_action` on a fresh ``MjData`` with the object's free joint at
    the pair's pose, so it is exactly the executor of the closed loop (on the default scene its
    stops equal the MJX rollouts' pair for pair:
    experiments/results/validate_stop_model/README.md). On a CPU it needs no compilation,
    which makes it the cheap reference there; MJX is for thousands of pairs on a GPU.

    Returns:
      ``rollout(actions, pair_action, poses) -> MjxRolloutResult`` (same arguments as the MJX
      rollout, without per-pair thresholds). ``disp_pos`` / ``disp_angle`` per segment are not
      recorded by the C executor and are NaN; everything else is filled.
    """
    stats: dict[str, Any] = {}
    jnt = model.body("object").jntadr[0]
    qadr, vadr = int(model.jnt_qposadr[jnt]), int(model.jnt_dofadr[jnt])

    def rollout(actions: Actions, pair_action: Any, poses: Any) -> MjxRolloutResult:
        sel = np.asarray(pair_action, np.int64)
        poses = np.asarray(poses, np.float64)
        if sel.ndim != 1 or poses.shape != (sel.shape[0], 7):
            raise ValueError(f"pair_action must be [N] and poses [N, 7], got {sel.shape} and "
                             f"{poses.shape}")
        t0 = time.perf_counter()
        acts = jax.tree.map(np.asarray, actions)  # once, not per pair
        rows, steps = [], 0
        for a, pose in zip(sel, poses, strict=True):
            data = mujoco.MjData(model)
            data.qpos[qadr:qadr + 7] = pose
            data.qvel[vadr:vadr + 6] = 0.0
            mujoco.mj_forward(model, data)
            one = jax.tree.map(lambda x, a=a: x[a], acts)
            res = execute_action(model, data, geom, params, one, config=config)
            steps += res.steps
            rows.append(res)
        t_n = int(np.shape(actions.q_arm)[1])
        nan = np.full((len(rows), t_n), np.nan, np.float32)
        out = MjxRolloutResult(
            stop_time=np.asarray([r.stop_time for r in rows], np.int32),
            reason=np.asarray([REASONS.index(r.reason) for r in rows], np.int32),
            wrench_offset=np.stack([r.wrench_offset for r in rows]).astype(np.float32),
            joint_offset=np.stack([r.joint_offset for r in rows]).astype(np.float32),
            contact=np.stack([r.contact for r in rows]).astype(bool),
            disp_pos=nan, disp_angle=nan.copy(),
            disp_pos_at_stop=np.asarray([r.displacement_pos_at_stop for r in rows], np.float32),
            disp_angle_at_stop=np.asarray([r.displacement_angle_at_stop for r in rows],
                                          np.float32),
            finite=np.asarray([np.all(np.isfinite(r.object_after)) for r in rows]))
        wall = time.perf_counter() - t0
        stats.update(wall_s=wall, lanes=len(rows), physics_steps=steps,
                     steps_per_s=steps / wall if wall > 0 else float("nan"), chunk=1,
                     devices=1, platform="mujoco-c")
        return out

    rollout.stats = stats
    return rollout


# --------------------------------------------------------------------------------------------
# Validation of the fast stop model
# --------------------------------------------------------------------------------------------


def _first_true(mask: np.ndarray, n: int) -> np.ndarray:
    """``[N]`` index of the first True along the last axis, ``n`` where there is none."""
    mask = np.asarray(mask, bool)
    return np.where(mask.any(axis=-1), np.argmax(mask, axis=-1), n)


def stop_agreement(physics_stop: Any, fast_stop: Any, primitive: Any, n_waypoints: int, *,
                   window: int = 2, names: Sequence[str] = ("spring", "grasp", "poke")
                   ) -> dict[str, dict[str, float]]:
    """Agreement between physics and fast-model stop times, overall and per primitive.

    A pair agrees when both stop (``< T``) within ``window`` waypoints of each other, or
    neither stops. The confusion counts use "stop" = ``stop_time < T``.

    Args:
      physics_stop, fast_stop: ``[N]`` stop waypoints in ``[0, T]``.
      primitive: ``[N]`` primitive index per pair.
      n_waypoints: ``T``.
      names: primitive names by index (``nbpe.actions.PRIMITIVES``).
    Returns:
      ``{"all": row, name: row, ...}`` with row keys ``pairs``, ``agreement`` (fraction, NaN for
      no pairs), ``both_stop``, ``physics_only``, ``fast_only``, ``neither`` (counts),
      ``stop_agreement`` (fraction of pairs where both stop that lie within the window) and
      ``mean_abs_diff`` (waypoints, over pairs where both stop).
    """
    ps, fs = np.asarray(physics_stop), np.asarray(fast_stop)
    prim = np.asarray(primitive)
    if not (ps.shape == fs.shape == prim.shape and ps.ndim == 1):
        raise ValueError(f"physics_stop, fast_stop and primitive must all be [N], got "
                         f"{ps.shape}, {fs.shape}, {prim.shape}")
    if window < 0:
        raise ValueError(f"window must be >= 0, got {window}")
    p_stop, f_stop = ps < n_waypoints, fs < n_waypoints
    close = np.abs(ps - fs) <= window
    agree = (p_stop & f_stop & close) | (~p_stop & ~f_stop)

    def row(sel: np.ndarray) -> dict[str, float]:
        both = sel & p_stop & f_stop
        return dict(
            pairs=int(sel.sum()),
            agreement=float(agree[sel].mean()) if sel.any() else float("nan"),
            both_stop=int(both.sum()), physics_only=int((sel & p_stop & ~f_stop).sum()),
            fast_only=int((sel & ~p_stop & f_stop).sum()),
            neither=int((sel & ~p_stop & ~f_stop).sum()),
            stop_agreement=float(close[both].mean()) if both.any() else float("nan"),
            mean_abs_diff=float(np.abs(ps - fs)[both].mean()) if both.any() else float("nan"))

    out = {"all": row(np.ones_like(agree))}
    for k, name in enumerate(names):
        out[name] = row(prim == k)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class StopValidation:
    """Physics (MJX) vs fast-model stop times for ``N`` (action, hypothesis) pairs.

    Attributes:
      pairs: ``[N, 2]`` (action index, hypothesis index).
      primitive: ``[N]`` primitive per pair.
      physics_stop, fast_stop: ``[N]`` stop waypoints (``T`` = none).
      physics_reason: ``[N]`` index into :data:`REASONS`.
      first_contact: ``[N]`` first waypoint with a robot-object penetration in physics (``T``:
        none before the stop).
      agree: ``[N]`` bool (see :func:`stop_agreement`).
      table: :func:`stop_agreement` output.
      rollout: the raw :class:`MjxRolloutResult`.
      stats: the rollout's timing (``wall_s``, ``physics_steps``, ``steps_per_s``, ...).
    """

    pairs: np.ndarray
    primitive: np.ndarray
    physics_stop: np.ndarray
    fast_stop: np.ndarray
    physics_reason: np.ndarray
    first_contact: np.ndarray
    agree: np.ndarray
    table: dict
    rollout: MjxRolloutResult
    stats: dict


def validate_stop_model(rollout: Callable[..., MjxRolloutResult], actions: Actions,
                        poses: Any, fast_stop: Any, pairs: Any, *, window: int = 2
                        ) -> StopValidation:
    """Roll out ``pairs`` of (action, hypothesis) in MJX and compare with the fast model.

    Args:
      rollout: from :func:`make_mjx_rollout` (its config's controller and thresholds).
      actions: ``[A]`` the scored actions.
      poses: ``[H, 7]`` hypothesis poses (the object's free joint is placed there).
      fast_stop: ``[A, H]`` the fast model's ``s(a, i)`` (``nbpe.gain``'s
        ``GainResult.stop_time``), ``T`` = never.
      pairs: ``[N, 2]`` int (action, hypothesis).
      window: agreement tolerance (waypoints).
    Returns: :class:`StopValidation`.
    """
    pairs = np.asarray(pairs)
    poses = np.asarray(poses, np.float32)
    fast_stop = np.asarray(fast_stop)
    a_n, t_n = np.shape(actions.q_arm)[:2]
    if pairs.ndim != 2 or pairs.shape[1] != 2 or pairs.shape[0] < 1:
        raise ValueError(f"pairs must be [N, 2] (action, hypothesis), got {pairs.shape}")
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise ValueError(f"poses must be [H, 7], got {poses.shape}")
    if fast_stop.shape != (a_n, poses.shape[0]):
        raise ValueError(f"fast_stop must be [A, H] = [{a_n}, {poses.shape[0]}], got "
                         f"{fast_stop.shape}")
    if np.any(pairs[:, 1] < 0) or np.any(pairs[:, 1] >= poses.shape[0]):
        raise ValueError(f"pairs[:, 1] must index hypotheses in [0, {poses.shape[0]})")
    res = rollout(actions, pairs[:, 0], poses[pairs[:, 1]])
    phys = np.asarray(res.stop_time)
    fast = fast_stop[pairs[:, 0], pairs[:, 1]]
    prim = np.asarray(actions.primitive)[pairs[:, 0]]
    table = stop_agreement(phys, fast, prim, t_n, window=window)
    p_stop, f_stop = phys < t_n, fast < t_n
    agree = (p_stop & f_stop & (np.abs(phys - fast) <= window)) | (~p_stop & ~f_stop)
    return StopValidation(
        pairs=pairs, primitive=prim, physics_stop=phys, fast_stop=fast,
        physics_reason=np.asarray(res.reason), first_contact=_first_true(res.contact, t_n),
        agree=agree, table=table, rollout=res, stats=dict(rollout.stats))
