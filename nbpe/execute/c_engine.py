"""Executing one action in MuJoCo's C engine with the stopping rule of eqs. 10-11.

See :mod:`nbpe.execute` for the sequence (placement, settling, segments, hold, retract) and the
contact-free references; the plan is :mod:`nbpe.execute.plan`'s and the rule
:mod:`nbpe.stop_rule`'s, the same as the MJX engine's. The loop runs in float64 numpy, one
``mj_step`` at a time, and stops simulating the path at the first reading that stops.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from nbpe import robot, stop_rule
from nbpe.execute.config import ExecConfig
from nbpe.execute.model import TWIN_SHIFT, ModelAddresses, model_addresses
from nbpe.execute.plan import check_action, plan_action
from nbpe.robot import RobotGeometry, SynergyParams
from nbpe.stop_rule import REASONS
from nbpe.types import Actions, Sweep

__all__ = ["ExecutionResult", "StartBlocked", "execute_action", "executed_sweep",
           "paced_substeps", "robot_object_contact"]

Array = jax.Array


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
      q_arm: ``[T, n_arm]`` measured arm joints (rad) at the end of each segment (at the stop
        for the stop waypoint); NaN after the stop.
      q_hand: ``[T, NJ]`` measured hand joints (rad), same sampling.
      object_before, object_after: ``[7]`` object pose (position + wxyz) before the arm was
        placed and at the end (after retract).
      displacement_pos, displacement_angle: object motion (m, rad) between those poses.
      displacement_pos_at_stop, displacement_angle_at_stop: the same, ``hold_steps`` after the
        stop (before the retract; what the MJX rollouts measure).
      steps: physics steps simulated (without the twin run).
      substeps: physics steps per waypoint segment this action ran with
        (:func:`paced_substeps`: ``config.substeps`` unless ``config.max_speed`` slowed it).
      stop_progress: the stop in fractional waypoints, the physics step the stopping rule
        tripped at: ``t - 1 + (k + 1) / substeps`` for a stop at step ``k`` of segment ``t``
        (so ``stop_time - 1 < stop_progress <= stop_time``), ``0`` for a stop at waypoint 0,
        ``T`` when completed. Finer than the waypoint: a waypoint is ~5 mm of path, a physics
        step ``1 / substeps`` of it.
      signature: ``[6 + NJ]`` what the sensors read at the reading the rule tripped at (the
        last reading when completed), each part scaled by its threshold: the wrist wrench's
        offset from the reference ``(f - f_ref, (tau - tau_ref) / lam) / wrench_threshold``
        and the hand joints' ``(q - q_ref) / (sigma_q q_thres)`` (eqs. 11 and 10 as vectors:
        a stop's part has a norm near 1). It says where the hand was pushed, not only when:
        which finger deflected and which way the wrist was pushed.
      objects_before, objects_after: ``[K, 7]`` every object's pose (scenes with several
        objects: ``nbpe.scene.object_body`` order), before and at the end; row 0 is "the
        object" of the fields above.
      displacements_pos, displacements_angle: ``[K]`` each object's motion (m, rad) between
        those poses; ``displacements_pos_at_stop``, ``displacements_angle_at_stop`` the same at
        the stop. The stopping rule cannot tell which object the hand touched: these are ground
        truth from the simulator.
      start_blocked: with ``config.lead_in > 0`` (or ``refuse_blocked``), whether the robot's
        start penetrated an object at every lead-in start tried (:func:`start_search`; the
        action then ran from inside it); ``None`` where the start was not searched.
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
    objects_before: np.ndarray
    objects_after: np.ndarray
    displacements_pos: np.ndarray
    displacements_angle: np.ndarray
    displacements_pos_at_stop: np.ndarray
    displacements_angle_at_stop: np.ndarray
    substeps: int
    stop_progress: float
    signature: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    start_blocked: bool | None = None

    @property
    def stopped(self) -> bool:
        """Whether the action stopped before completing."""
        return self.reason != "completed"


# Compiled once per shape: called eagerly, the sweep's vmap retraces (about 0.5 s) on every
# executed action, and the first call in a process compiles each of its operations one by one.
_nominal_sweep = jax.jit(robot.sweep)
_executed_centers = jax.jit(jax.vmap(robot.sphere_centers, in_axes=(None, 0, 0)))


def _host(action_one: Actions) -> Actions:
    """The action's arrays on the host (numpy): the control plan's jit then sees one input
    signature whether the action came from the planner's device arrays or from numpy (a
    device array is committed to its device, which would compile the plan a second time)."""
    return jax.tree.map(np.asarray, action_one)


def paced_substeps(geom: RobotGeometry, params: SynergyParams, action_one: Actions,
                   config: ExecConfig, dt: float) -> int:
    """Physics steps per segment for ``action_one`` under ``config.max_speed`` (m/s): the
    least count ``config.substeps * 2^k`` (``k >= 0``) at which no sphere of the nominal sweep
    moves faster than the limit, i.e. at least ``ceil(max_t,s ||c[t, s] - c[t - 1, s]|| /
    (max_speed * dt))`` (one count for the whole action: the segments keep equal durations).
    Doublings, not the least count itself: the control plan's shape follows the count, and a
    handful of counts compiles it a handful of times rather than once per paced action.
    ``dt``: the physics step (s)."""
    base = int(config.substeps)
    if config.max_speed is None:
        return base
    centers = np.asarray(_nominal_sweep(geom, params, action_one).centers, np.float64)  # [T,S,3]
    step = float(np.linalg.norm(np.diff(centers, axis=0), axis=-1).max(initial=0.0))  # m
    need = math.ceil(step / (config.max_speed * dt) - 1e-9)
    n = base
    while n < need:
        n *= 2
    return n


def _object_pose(data: mujoco.MjData, lay: ModelAddresses) -> np.ndarray:
    return data.qpos[lay.obj_qpos:lay.obj_qpos + 7].copy()


def _object_poses(data: mujoco.MjData, lay: ModelAddresses) -> np.ndarray:
    """``[K, 7]`` every object's pose (the first is :func:`_object_pose`)."""
    return np.stack([data.qpos[a:a + 7].copy() for a in lay.objects_qpos])


def _pose_change(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Distance (m) and rotation angle (rad) from pose ``a`` to pose ``b`` (``[7]`` each)."""
    dot = abs(float(np.dot(a[3:] / np.linalg.norm(a[3:]), b[3:] / np.linalg.norm(b[3:]))))
    return float(np.linalg.norm(b[:3] - a[:3])), 2.0 * math.acos(min(1.0, dot))


def _sensors(data: mujoco.MjData, lay: ModelAddresses) -> tuple[np.ndarray, np.ndarray]:
    """The wrist F/T reading ``(f [3] N, tau [3] N*m)``."""
    i, j = lay.idx.force_adr, lay.idx.torque_adr
    return data.sensordata[i:i + 3].copy(), data.sensordata[j:j + 3].copy()


def robot_object_contact(data: mujoco.MjData, lay: ModelAddresses) -> bool:
    """Whether a robot geom penetrates an object geom in ``data`` (ground truth for
    diagnostics; the stopping rule never reads it)."""
    if data.ncon == 0:
        return False
    g1, g2 = data.contact.geom1[:data.ncon], data.contact.geom2[:data.ncon]
    pen = data.contact.dist[:data.ncon] < 0
    ro = (lay.robot_geom[g1] & lay.object_geom[g2]) | (lay.object_geom[g1] & lay.robot_geom[g2])
    return bool(np.any(ro & pen))


def _place(model: mujoco.MjModel, data: mujoco.MjData, lay: ModelAddresses, plan: dict) -> None:
    """The free-space segment: put the robot at the pre-action configuration, at rest.

    ``plan``: the :class:`nbpe.execute.plan.ControlPlan` fields as float64 numpy arrays
    (``poke`` a bool), as in :func:`_twin_reference` and :func:`execute_action`."""
    idx = lay.idx
    data.qpos[list(idx.arm_qpos)] = plan["arm0"]
    data.qpos[list(idx.hand_qpos)] = plan["hand0"]
    data.qvel[list(lay.robot_dofs)] = 0.0
    data.qacc_warmstart[list(lay.robot_dofs)] = 0.0
    data.ctrl[list(idx.arm_actuators)] = plan["arm0"]
    _set_hand(data, lay, plan["motor0"])
    data.eq_active[list(idx.poke_eq)] = bool(plan["poke"])
    mujoco.mj_forward(model, data)


def _set_hand(data: mujoco.MjData, lay: ModelAddresses, motor) -> None:
    """The hand's control: the synergy motor's ctrl ``motor`` (a tendon length), or for a
    position-controlled gripper its finger targets ``motor [NJ]`` (rad)."""
    if lay.idx.motor >= 0:
        data.ctrl[lay.idx.motor] = motor
    else:
        data.ctrl[list(lay.idx.hand_actuators)] = motor


def _step(model: mujoco.MjModel, data: mujoco.MjData, lay: ModelAddresses, arm: np.ndarray,
          motor) -> None:
    """One physics step with arm targets ``arm [n_arm]`` (rad) and synergy motor ctrl ``motor``."""
    data.ctrl[list(lay.idx.arm_actuators)] = arm
    _set_hand(data, lay, motor)
    mujoco.mj_step(model, data)


def _twin_reference(model: mujoco.MjModel, data: mujoco.MjData, lay: ModelAddresses,
                    plan: dict, config: ExecConfig) -> dict:
    """Run the plan with every object moved :data:`TWIN_SHIFT` away from the state ``data``:
    the contact-free references ``f0, tau0 [3]``, ``q0 [NJ]`` after settling and ``f, tau
    [T-1, n, 3]``, ``q [T-1, n, NJ]`` after every step (N, N*m, rad)."""
    twin = mujoco.MjData(model)
    mujoco.mj_copyData(twin, model, data)
    # Every object goes, by the same offset: their arrangement (and resting contacts) is kept.
    for qa, da in zip(lay.objects_qpos, lay.objects_dof, strict=True):
        twin.qpos[qa:qa + 3] += TWIN_SHIFT
        twin.qvel[da:da + 6] = 0.0
    mujoco.mj_forward(model, twin)
    for _ in range(config.settle_steps):
        _step(model, twin, lay, plan["arm0"], plan["motor0"])
    n_seg, n_sub = plan["arm"].shape[:2]
    f = np.zeros((n_seg, n_sub, 3))
    tau = np.zeros((n_seg, n_sub, 3))
    q = np.zeros((n_seg, n_sub, len(lay.idx.hand_qpos)))
    f0, tau0 = _sensors(twin, lay)
    q0 = twin.qpos[list(lay.idx.hand_qpos)].copy()
    hand = list(lay.idx.hand_qpos)
    for t in range(n_seg):
        for k in range(n_sub):
            _step(model, twin, lay, plan["arm"][t, k], plan["motor"][t, k])
            f[t, k], tau[t, k] = _sensors(twin, lay)
            q[t, k] = twin.qpos[hand]
    return dict(f0=f0, tau0=tau0, q0=q0, f=f, tau=tau, q=q)


class StartBlocked(RuntimeError):
    """The robot cannot start the action: at its pre-action configuration (and at every
    lead-in start tried) a robot geom, the arm's included, penetrates an object. A real robot
    would have run into the object on its way there; the simulation places the robot in one
    step, and running from inside the object would throw it away (the contact solver pushes
    the penetration out within a few steps, with no robot-object contact the stop rule could
    read). Nothing was simulated: ``data`` is as it was."""


def execute_action(model: mujoco.MjModel, data: mujoco.MjData, geom: RobotGeometry,
                   params: SynergyParams, action_one: Actions, *,
                   config: ExecConfig = ExecConfig(), key: Array | None = None,
                   refuse_blocked: bool = False) -> ExecutionResult:
    """Execute one action in MuJoCo's C engine with the stopping rule of eqs. 10-11.

    Args:
      model: a scene with the robot attached; :func:`nbpe.execute.build_execution_model` sets the
        ``implicitfast`` integrator the robot is tuned for and the solver limits the MJX
        rollouts use (a plain ``scene.build_model`` + ``robot.attach`` model integrates with
        Euler; it runs, with slightly different contact timing).
      data: its state; the object (free body ``"object"``) is wherever earlier actions left it.
        Modified in place: it holds the final state (the object where it was pushed, the
        robot backed out), from which the next action runs.
      geom: the robot geometry (used to check the action's joint count; the sphere model of the
        executed configurations is :func:`executed_sweep`).
      params: synergy parameters of the same model.
      action_one: one action (``primitive []``, ``wrist [T, 7]``, ``sigma [T]``,
        ``q_arm [T, n_arm]``).
      config: controller, thresholds and references.
      key: PRNG key for the measurement noise (required iff ``config.noisy``).
      refuse_blocked: raise :class:`StartBlocked` instead of running when the robot's start
        penetrates an object (the closed loop's executor does; a replay at a hypothesis keeps
        running, and its stop at the start is that hypothesis' answer).
    Returns: :class:`ExecutionResult`.

    The robot is placed at the pre-action configuration in one step (the free-space motion
    there is not simulated). With ``config.lead_in > 0``, if that placement would penetrate an
    object (a real robot would have touched it on its way there), the action starts up to
    ``lead_in`` segments earlier along its own path (waypoint 0 extrapolated backwards in
    joint space, the first such start that is contact-free) and those segments run under the
    stopping rule too: a stop there is reported as a stop at waypoint 0, and the arrays keep
    the action's own ``T`` waypoints.
    """
    lay = model_addresses(model, config)  # once: the helpers below take it
    check_action(action_one, len(lay.idx.arm_qpos))
    searched = config.lead_in > 0 or refuse_blocked
    lead, blocked = (start_search(model, data, params, action_one, lay, config) if searched
                     else (0, None))
    if refuse_blocked and blocked:
        raise StartBlocked("the robot's start of this action penetrates an object (every "
                           f"lead-in start up to {config.lead_in} segments tried)")
    if lead == 0:
        result = _execute(model, data, geom, params, action_one, lay, config, key)
    else:
        result = _without_lead_in(_execute(model, data, geom, params,
                                           extended_action(action_one, lead), lay, config,
                                           key), lead)
    return dataclasses.replace(result, start_blocked=blocked)


def extended_action(action_one: Actions, lead: int) -> Actions:
    """``action_one`` with ``lead`` waypoints before waypoint 0 along its first segment's
    direction (joint angles and wrist position extrapolated; synergy and orientation held)."""
    steps = np.arange(lead, 0, -1, dtype=np.float64)[:, None]  # lead .. 1
    q = np.asarray(action_one.q_arm, np.float64)
    w = np.asarray(action_one.wrist, np.float64)
    q_pre = q[0] - steps * (q[1] - q[0])
    w_pre = np.concatenate([w[0, :3] - steps * (w[1, :3] - w[0, :3]),
                            np.broadcast_to(w[0, 3:], (lead, 4))], axis=1)
    sigma = np.asarray(action_one.sigma)
    return dataclasses.replace(
        action_one,
        q_arm=jnp.asarray(np.concatenate([q_pre, q]), jnp.asarray(action_one.q_arm).dtype),
        wrist=jnp.asarray(np.concatenate([w_pre, w]), jnp.asarray(action_one.wrist).dtype),
        sigma=jnp.asarray(np.concatenate([np.full(lead, sigma[0]), sigma]),
                          jnp.asarray(action_one.sigma).dtype))


def _start_plan(params: SynergyParams, action_one: Actions, lead: int, lay: ModelAddresses,
                config: ExecConfig) -> dict:
    """The control plan of ``action_one`` extended by ``lead`` segments, as :func:`_place`
    reads it."""
    act = _host(action_one if lead == 0 else extended_action(action_one, lead))
    planned = plan_action(params, act, lay.lead, lay.ctrl_lo, lay.ctrl_hi,
                          substeps=config.substeps, dt=lay.timestep)
    plan = {f.name: np.asarray(getattr(planned, f.name), np.float64)
            for f in dataclasses.fields(planned)}
    plan["poke"] = bool(planned.poke)
    if lay.idx.motor < 0:
        plan["motor0"] = plan["hand0"]
    return plan


def start_search(model: mujoco.MjModel, data: mujoco.MjData, params: SynergyParams,
                 action_one: Actions, lay: ModelAddresses, config: ExecConfig
                 ) -> tuple[int, bool]:
    """The executor's start search: ``(lead, blocked)``.

    ``lead``: segments to start before waypoint 0, 0 if placing the robot there is
    contact-free, else the fewest (up to ``config.lead_in``) whose start is;
    ``config.lead_in`` if none. ``blocked``: none is, so the robot starts inside an object
    (the closed loop's executor refuses such an action, :class:`StartBlocked`; a replay runs
    it, and physics then mostly resolves the penetration, each engine in its own way). The MJX
    rollouts run the action :func:`extended_action` by ``lead``; ``data`` is not modified."""
    scratch = mujoco.MjData(model)
    for lead in range(config.lead_in + 1):
        mujoco.mj_copyData(scratch, model, data)
        _place(model, scratch, lay, _start_plan(params, action_one, lead, lay, config))
        if not robot_object_contact(scratch, lay):
            return lead, False
    return config.lead_in, True


def strip_lead_in(values: np.ndarray, stop: np.ndarray, lead: np.ndarray,
                  t_n: int) -> np.ndarray:
    """Readings of extended actions as readings of the actions themselves.

    Args:
      values: ``[N, T_ext, ...]`` per-waypoint readings of ``N`` actions run
        :func:`extended_action` by ``lead [N]`` segments (``T_ext >= t_n + lead``; entries past
        ``t_n + lead`` are ignored).
      stop: ``[N]`` the stop waypoint in the extended frame.
      t_n: the actions' own waypoint count ``T``.
    Returns:
      ``[N, t_n, ...]``: extended waypoint ``t + lead`` as waypoint ``t``; a stop on the way in
      (``stop < lead``) is a stop at waypoint 0 with that reading's values.
    """
    rows = np.arange(len(lead))[:, None]
    out = np.array(values[rows, lead[:, None] + np.arange(t_n)], copy=True)
    early = np.flatnonzero(stop < lead)
    out[early, 0] = values[early, stop[early]]
    return out


def strip_lead_in_contact(contact: np.ndarray, lead: np.ndarray, t_n: int) -> np.ndarray:
    """``contact [N, T_ext]`` (bool per segment) of extended actions as the actions' ``[N,
    t_n]``: waypoint 0 holds any contact of the lead-in segments and of the placement."""
    out = np.array(contact[np.arange(len(lead))[:, None], lead[:, None] + np.arange(t_n)],
                   copy=True)
    out[:, 0] |= np.any(contact & (np.arange(contact.shape[1]) <= lead[:, None]), axis=1)
    return out


def strip_lead_in_stop(stop: np.ndarray, progress: np.ndarray, lead: np.ndarray,
                       t_n: int) -> tuple[np.ndarray, np.ndarray]:
    """The stop waypoint and fractional stop (``[N]`` each, extended frame, ``t_n + lead`` =
    completed) as the actions' own: completed is ``t_n``, a stop on the way in is 0."""
    done = stop == t_n + lead
    return (np.where(done, t_n, np.maximum(0, stop - lead)),
            np.where(done, float(t_n), np.maximum(0.0, progress - lead)))


def _without_lead_in(r: ExecutionResult, lead: int) -> ExecutionResult:
    """The result of an extended action as one of the action itself (:func:`strip_lead_in`)."""
    t_n = len(r.wrench_offset) - lead
    ld, st = np.asarray([lead]), np.asarray([r.stop_time])
    stop, progress = strip_lead_in_stop(st, np.asarray([r.stop_progress]), ld, t_n)

    def cut(a: np.ndarray) -> np.ndarray:
        return strip_lead_in(a[None], st, ld, t_n)[0]

    return dataclasses.replace(
        r, stop_time=int(stop[0]), stop_progress=float(progress[0]),
        wrench_offset=cut(r.wrench_offset), joint_offset=cut(r.joint_offset),
        contact=strip_lead_in_contact(r.contact[None], ld, t_n)[0], q_arm=cut(r.q_arm),
        q_hand=cut(r.q_hand))


def _execute(model: mujoco.MjModel, data: mujoco.MjData, geom: RobotGeometry,
             params: SynergyParams, action_one: Actions, lay: ModelAddresses,
             config: ExecConfig, key: Array | None) -> ExecutionResult:
    """:func:`execute_action` of ``action_one`` as it is (no lead-in); ``lay`` is
    ``model_addresses(model, config)``."""
    n_arm, n_hand = len(lay.idx.arm_qpos), len(lay.idx.hand_qpos)
    t_n = check_action(action_one, n_arm)
    if config.noisy and key is None:
        raise ValueError("config has measurement noise (ft_noise_*/joint_noise > 0): pass key=")
    if (geom.n_arm, geom.n_hand) != (n_arm, n_hand):
        raise ValueError(f"geom describes {geom.n_arm} arm and {geom.n_hand} hand joints, the "
                         f"model's robot {n_arm} and {n_hand}")
    config = dataclasses.replace(config, substeps=paced_substeps(geom, params, action_one, config,
                                                                 lay.timestep))
    planned = plan_action(params, _host(action_one), lay.lead, lay.ctrl_lo, lay.ctrl_hi,
                          substeps=config.substeps, dt=lay.timestep)
    plan = {f.name: np.asarray(getattr(planned, f.name), np.float64)
            for f in dataclasses.fields(planned)}
    plan["poke"] = bool(planned.poke)
    gripper = lay.idx.motor < 0
    if gripper:  # the fingers' position targets are the contact-free posture q0(t)
        plan["motor0"], plan["motor"] = plan["hand0"], plan["q_ref"]
    sigma_q = config.sigma_q(params).astype(np.float64)
    hand, arm_q = list(lay.idx.hand_qpos), list(lay.idx.arm_qpos)
    n_sub = config.substeps
    check = np.ones(n_sub, bool) if config.monitor == "substep" else np.arange(n_sub) == n_sub - 1

    # Measurement noise of every reading the stopping rule sees: waypoint 0, then each step.
    noise = np.zeros((1 + (t_n - 1) * n_sub, 6 + n_hand))
    if config.noisy:
        noise = np.asarray(jax.random.normal(key, noise.shape)) * config.noise_scale(n_hand)

    def measured(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f, tau = _sensors(data, lay)
        e = noise[i]
        return f + e[:3], tau + e[3:6], data.qpos[hand] + e[6:]

    def offsets(f, tau, qh, f_ref, tau_ref, q_ref) -> tuple[float, float]:  # eqs. 11, 10
        return (float(stop_rule.wrench_offset_norm(f, tau, f_ref, tau_ref, config.lam)),
                float(stop_rule.joint_offset_norm(qh - q_ref, sigma_q)))

    def signature(f, tau, qh, f_ref, tau_ref, q_ref) -> np.ndarray:  # ExecutionResult's
        wrench = np.concatenate([f - f_ref, (tau - tau_ref) / config.lam])
        return np.concatenate([wrench / config.wrench_threshold,
                               (qh - q_ref) / (sigma_q * config.q_thres)])

    def rule(stop: int, reason: int, t: int, w: float, dq: float) -> tuple[int, int]:
        stop, reason, _ = stop_rule.first_stop(stop, reason, t, w, dq, config.wrench_threshold,
                                               config.q_thres, n_waypoints=t_n)
        return int(stop), int(reason)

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
    q_arm_m, q_hand_m = np.full((t_n, n_arm), np.nan), np.full((t_n, n_hand), np.nan)
    f, tau, qh = measured(0)
    if ref is None:
        f0, tau0 = f.copy(), tau.copy()
        ref_f0, ref_t0, ref_q0 = f0, tau0, plan["hand0"]
    else:
        ref_f0, ref_t0, ref_q0 = ref["f0"], ref["tau0"], ref["q0"]
    w_off[0], q_off[0] = offsets(f, tau, qh, ref_f0, ref_t0, ref_q0)
    tripped = (f, tau, qh, ref_f0, ref_t0, ref_q0)  # the signature's reading (the last one)
    contact[0] = robot_object_contact(data, lay)
    q_arm_m[0], q_hand_m[0] = data.qpos[arm_q], data.qpos[hand]
    stop, reason = rule(t_n, stop_rule.COMPLETED, 0, w_off[0], q_off[0])
    progress = float(t_n) if stop == t_n else 0.0

    t = 1
    while stop == t_n and t < t_n:
        w_max = q_max = -np.inf
        for k in range(n_sub):
            _step(model, data, lay, plan["arm"][t - 1, k], plan["motor"][t - 1, k])
            steps += 1
            contact[t] |= robot_object_contact(data, lay)
            if not check[k]:
                continue
            f, tau, qh = measured(1 + (t - 1) * n_sub + k)
            if ref is None:
                fr, tr, qr = f0, tau0, plan["q_ref"][t - 1, k]
            else:
                fr, tr, qr = ref["f"][t - 1, k], ref["tau"][t - 1, k], ref["q"][t - 1, k]
            w, dq = offsets(f, tau, qh, fr, tr, qr)
            tripped = (f, tau, qh, fr, tr, qr)
            w_max, q_max = max(w_max, w), max(q_max, dq)
            stop, reason = rule(stop, reason, t, w, dq)
            if stop < t_n:
                progress = t - 1 + (k + 1) / n_sub
                break
        w_off[t], q_off[t] = w_max, q_max
        q_arm_m[t], q_hand_m[t] = data.qpos[arm_q], data.qpos[hand]
        t += 1

    # Hold the measured configuration (the servo stops where the arm is), then measure.
    hold_arm = data.qpos[arm_q].copy()
    hold_motor = (data.ctrl[list(lay.idx.hand_actuators)].copy() if gripper
                  else float(data.ctrl[lay.idx.motor]))
    for _ in range(config.hold_steps):
        _step(model, data, lay, hold_arm, hold_motor)
        steps += 1
    at_stop = _object_pose(data, lay)
    all_at_stop = _object_poses(data, lay)

    if config.retract:
        # Open the hand (tendon slack, poke stays locked; a gripper opens) and back out along
        # the executed path.
        slack = np.asarray(params.q_open, np.float64) if gripper else float(params.ctrl_slack)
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
        stop_time=stop, reason=REASONS[reason], wrench_offset=w_off, joint_offset=q_off,
        contact=contact, q_arm=q_arm_m, q_hand=q_hand_m, object_before=before,
        object_after=after, displacement_pos=d_pos, displacement_angle=d_ang,
        displacement_pos_at_stop=s_pos, displacement_angle_at_stop=s_ang, steps=steps,
        objects_before=all_before, objects_after=all_after,
        displacements_pos=d_all[:, 0], displacements_angle=d_all[:, 1],
        displacements_pos_at_stop=s_all[:, 0], displacements_angle_at_stop=s_all[:, 1],
        substeps=n_sub, stop_progress=progress, signature=signature(*tripped))


def executed_sweep(geom: RobotGeometry, params: SynergyParams, action_one: Actions,
                   result: ExecutionResult) -> Sweep:
    """The action's :class:`nbpe.types.Sweep` with the *measured* configurations: sphere centres
    at waypoints ``t <= stop_time`` come from the executed arm and hand joints, later ones are the
    nominal path's (never swept; ``gain.swept_cells(sweep, spec, until=stop_time)`` reads only
    ``t < stop_time``). Labels, contact Jacobians and compliance are the nominal sweep's."""
    nominal = _nominal_sweep(geom, params, action_one)
    t_n = int(np.shape(action_one.q_arm)[0])
    done = np.arange(t_n) <= min(result.stop_time, t_n - 1)
    q_arm = np.where(done[:, None], np.nan_to_num(result.q_arm), np.asarray(action_one.q_arm))
    q0 = np.asarray(robot.hand_posture(params, action_one.primitive, action_one.sigma))
    q_hand = np.where(done[:, None], np.nan_to_num(result.q_hand), q0)
    centers = _executed_centers(geom, jnp.asarray(q_arm, jnp.float32),
                                jnp.asarray(q_hand, jnp.float32))
    return dataclasses.replace(nominal, centers=centers)
