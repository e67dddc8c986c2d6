"""Many (action, object pose) pairs at once in ``mujoco.mjx``: the executor of
:mod:`nbpe.execute.c_engine` as a batched, sharded JAX program.

Each pair is one lane: the same plan (:mod:`nbpe.execute.plan`), controller and stopping rule
(:mod:`nbpe.stop_rule`) as the C engine, with the object's free joint placed at the pair's pose.
A lane is a single ``lax.scan`` over all physics steps (settle, segments, hold), so the program
holds one copy of ``mjx.step``; a "stopped" flag in the carry freezes the stop time and
switches the controller to holding the measured configuration. The C engine's per-action
pacing (``ExecConfig.max_speed``) and lead-in are resolved per pair on the host
(:func:`make_mjx_rollout`): one program per substep count, lanes of several path lengths in it.

MJX collides, for the geom types used here, plane/box/capsule/sphere/mesh pairs (capsule-mesh,
box-mesh and mesh-mesh through its convex-convex routine, box-box, capsule-box): every pair in
the scene (robot boxes and capsules, table plane, object convex mesh parts) is supported. Mesh
collision functions are instantiated once per distinct mesh, so a 16-part object compiles 16
copies of each; ``max_geom_pairs`` / ``max_contact_points`` (MuJoCo numerics that only MJX
reads, set by :func:`nbpe.execute.build_execution_model`) bound the work per step.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from nbpe import robot, stop_rule
from nbpe.execute import c_engine
from nbpe.execute.config import ExecConfig
from nbpe.execute.model import TWIN_SHIFT, model_addresses
from nbpe.execute.plan import ControlPlan, plan_actions
from nbpe.robot import SynergyParams
from nbpe.types import Actions, pytree_dataclass

__all__ = ["MjxRolloutResult", "make_mjx_rollout", "mjx_contact"]

Array = jax.Array


def mjx_contact(d: Any) -> Any:
    """The contact arrays (``geom1``, ``geom2``, ``dist``, ...) of an ``mjx.Data`` of MJX's JAX
    implementation.

    MJX keeps them in the private ``Data._impl`` (the implementation-specific part of the
    state; the public ``Data.contact`` is deprecated there and absent for other
    implementations) and offers no public accessor, so this is the one place that reads the
    private attribute; tests/test_execute.py fails with this message if it moves.
    """
    try:
        return d._impl.contact
    except AttributeError as e:
        raise AttributeError(
            f"mujoco.mjx.Data._impl.contact not found (mujoco {mujoco.__version__}): MJX moved "
            f"its contact arrays; update nbpe.execute.mjx_engine.mjx_contact") from e


@pytree_dataclass
class MjxRolloutResult:
    """Outcome of a batch of MJX rollouts (leading axis ``N`` pairs; ``T`` waypoints).

    Attributes:
      stop_time: ``[N]`` int32 waypoint of the stop, ``T`` = completed.
      reason: ``[N]`` int32 index into :data:`nbpe.stop_rule.REASONS`.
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
      stop_progress: ``[N]`` float32, the stop in fractional waypoints (the physics step the
        rule tripped at; ``nbpe.execute.ExecutionResult.stop_progress``).
      signature: ``[N, 6 + NJ]`` float32 what the sensors read at the stop
        (``nbpe.execute.ExecutionResult.signature``); recorded by the C engine's rollout
        (``nbpe.validation.make_c_rollout``), ``None`` from MJX.
      start_blocked: ``[N]`` bool, the robot's start penetrates the object at every lead-in
        start tried (``c_engine.start_search``): the closed loop's executor refuses such an
        action (``nbpe.execute.StartBlocked``), and a replay's outcome is mostly how the engine
        resolves the penetration; ``None`` where not searched.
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
    stop_progress: Array
    signature: Array | None = None
    start_blocked: Array | None = None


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


def _flat_controls(plan: ControlPlan, ref: _Reference, n_wp: Array,
                   config: ExecConfig) -> dict[str, Array]:
    """Per-physics-step inputs of one rollout: ``settle_steps``, then ``T - 1`` segments of
    ``substeps``, then ``hold_steps``; ``S`` steps in all. The lane's own path has ``n_wp <=
    T`` waypoints: segments from ``n_wp`` on are holding (segment id ``n_wp``, unchecked),
    as the hold after the path is, so lanes of several path lengths share one program."""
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
    on_path = seg_id < n_wp
    seg_id = jnp.where(on_path, seg_id, n_wp)
    eval0 = jnp.zeros((ns,), bool).at[-1].set(True)
    return dict(
        arm=rows(plan.arm0, plan.arm, plan.arm[-1, -1]),
        motor=rows(plan.motor0, plan.motor, plan.motor[-1, -1]),
        f=rows(ref.f0, ref.f, jnp.zeros(3)), tau=rows(ref.tau0, ref.tau, jnp.zeros(3)),
        q=rows(plan.hand0 if synergy else ref.q0, q_ref, jnp.zeros(nj)),
        seg=jnp.concatenate([jnp.zeros((ns,), jnp.int32), seg_id.reshape(-1),
                             jnp.full((nh,), n_wp, jnp.int32)]),
        check=jnp.concatenate([eval0, (check_sub & on_path).reshape(-1),
                               jnp.zeros((nh,), bool)]),
        eval0=jnp.concatenate([eval0, jnp.zeros(((t_n - 1) * n + nh,), bool)]),
        i=jnp.arange(ns + (t_n - 1) * n + nh, dtype=jnp.int32))


def _lane(mx: Any, d0: Any, geoms: tuple[Array, Array], plan: ControlPlan, pose: Array,
          ref: _Reference, w_th: Array, q_th: Array, key: Array, n_wp: Array, *,
          idx: robot.RobotIndex, obj_qpos: int, config: ExecConfig) -> tuple[dict, _Reference]:
    """One rollout in MJX: a single ``lax.scan`` over all physics steps (one ``mjx.step`` in
    the program), the stopping rule inside it with a "stopped" flag that freezes the stop time
    and switches the controller to holding.

    Args:
      mx, d0: the ``mjx.Model`` and its initial ``mjx.Data``.
      geoms: ``([ngeom], [ngeom])`` bool masks of the robot's and the objects' geoms.
      plan: the pair's :class:`nbpe.execute.plan.ControlPlan` (``T - 1`` segments of ``n`` steps).
      pose: ``[7]`` the object's initial pose (position + wxyz).
      ref: the plan's twin readings (zeros for ``reference="synergy"``).
      w_th, q_th: ``[]`` the pair's thresholds (N; units of sigma_q).
      key: the pair's PRNG key for measurement noise.
      n_wp: ``[]`` int32 waypoints of the lane's own path, ``<= T`` (the plan's later
        segments are holding; :func:`_flat_controls`); the stop and the outcome are in the
        frame of this path (``n_wp`` = completed).
      idx, obj_qpos: static addresses (:class:`nbpe.execute.model.ModelAddresses`).
    Returns:
      The pair's outcome (the fields of :class:`MjxRolloutResult`) and the lane's own per-step
      sensor and hand readings (the reference when this lane is a twin run).
    """
    from mujoco import mjx

    arm_q, hand_q = jnp.asarray(idx.arm_qpos), jnp.asarray(idx.hand_qpos)
    arm_act = jnp.asarray(idx.arm_actuators)
    oq = obj_qpos
    fa, ta = idx.force_adr, idx.torque_adr
    sigma_q = jnp.asarray(config.sigma_q(n_hand=len(idx.hand_qpos)), jnp.float32)
    robot_geom, object_geom = geoms
    t_n = plan.arm.shape[0] + 1
    synergy = config.reference == "synergy"
    xs = _flat_controls(plan, ref, n_wp, config)
    scale = jnp.asarray(config.noise_scale(len(idx.hand_qpos)))

    qpos = d0.qpos.at[oq:oq + 7].set(pose).at[arm_q].set(plan.arm0).at[hand_q].set(plan.hand0)
    ctrl = d0.ctrl.at[arm_act].set(plan.arm0).at[idx.motor].set(plan.motor0)
    eq = d0.eq_active.at[jnp.asarray(idx.poke_eq, jnp.int32)].set(plan.poke)
    d = d0.replace(qpos=qpos, qvel=jnp.zeros_like(d0.qvel), ctrl=ctrl, eq_active=eq)

    def touching(d: Any) -> Array:
        c = mjx_contact(d)
        ro = (robot_geom[c.geom1] & object_geom[c.geom2]) | (object_geom[c.geom1] &
                                                              robot_geom[c.geom2])
        return jnp.any(ro & (c.dist < 0))

    zero3 = jnp.zeros(3, jnp.float32)
    init = dict(d=d, stopped=jnp.zeros((), bool), stop=jnp.asarray(n_wp, jnp.int32),
                reason=jnp.int32(stop_rule.COMPLETED), hold_arm=plan.arm0, hold_motor=plan.motor0,
                since=jnp.int32(0), stop_step=jnp.int32(0), captured=jnp.zeros((), bool),
                at_stop=pose,
                start=pose, f0=zero3, tau0=zero3, finite=jnp.ones((), bool))

    def step(s: dict, x: dict) -> tuple[dict, tuple]:
        d = s["d"]
        # The path ended without a stop: hold the measured configuration from here on.
        done = ~s["stopped"] & (x["seg"] == n_wp)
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
        w = stop_rule.wrench_offset_norm(fm, taum, fr, tr, config.lam)
        dq = stop_rule.joint_offset_norm(qm - x["q"], sigma_q)
        active = ~was & x["check"]
        stop, reason, new = stop_rule.first_stop(s["stop"], s["reason"], x["seg"], w, dq, w_th,
                                                 q_th, n_waypoints=n_wp, check=active)
        since = jnp.where(new, 0, jnp.where(was, s["since"] + 1, s["since"]))
        stopped = was | new
        take = stopped & ~s["captured"] & (since >= config.hold_steps)
        s = dict(
            d=d, stopped=stopped, stop=stop, reason=reason,
            hold_arm=jnp.where(new, d.qpos[arm_q], s["hold_arm"]),
            hold_motor=jnp.where(new, motor, s["hold_motor"]), since=since,
            stop_step=jnp.where(new, x["i"], s["stop_step"]), captured=s["captured"] | take,
            at_stop=jnp.where(take, obj, s["at_stop"]),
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
        disp_pos_at_stop=sp, disp_angle_at_stop=sa, finite=s["finite"],
        # Segment t's step k is global step ns + (t - 1) n + k: (t - 1) + (k + 1) / n.
        stop_progress=jnp.where(s["stop"] == n_wp, n_wp.astype(jnp.float32), jnp.where(
            s["stop"] == 0, 0.0, (s["stop_step"] - ns + 1).astype(jnp.float32) / n)))
    i0 = ns - 1
    shape = (t_n - 1, n)
    own = _Reference(f0=f[i0], tau0=tau[i0], q0=qh[i0], f=f[seg].reshape(*shape, 3),
                     tau=tau[seg].reshape(*shape, 3), q=qh[seg].reshape(*shape, -1))
    return out, own


def _lanes(mx: Any, d0: Any, geoms: tuple[Array, Array], plan: ControlPlan, pose: Array,
           ref: _Reference, w_th: Array, q_th: Array, keys: Array, n_wp: Array, *,
           idx: robot.RobotIndex, obj_qpos: int, config: ExecConfig, sequential: bool,
           mesh: Mesh) -> tuple[dict, _Reference]:
    """:func:`_lane` over a chunk of ``L`` lanes (every argument after ``geoms`` has a leading
    ``L``, a multiple of the device count); ``mx``, ``d0`` and ``geoms`` are shared by all.

    The lanes are independent, so the chunk is split explicitly (``shard_map`` over the mesh's
    axis ``"p"``): every device runs the one-device program on its ``L / n_dev`` lanes with the
    replicated model and data, without communication (``lax.map`` over a sharded axis under
    plain ``jit`` would leave the partitioner to slice it inside the loop)."""

    def local(mx, d0, geoms, *args):
        lane = functools.partial(_lane, mx, d0, geoms, idx=idx, obj_qpos=obj_qpos,
                                 config=config)
        if sequential:
            # One lane after another: vmapped, MJX's Newton solver makes a batched LAPACK
            # Cholesky whose parallel split deadlocked XLA's CPU thread pool on 2 cores, and
            # batching buys little on a CPU.
            return jax.lax.map(lambda a: lane(*a), args)
        return jax.vmap(lane)(*args)

    lanes = P("p")
    # check_vma off: MJX's solver loops mix replicated model values and per-lane state in their
    # carries, which the varying-axes check would reject; nothing here communicates.
    split = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(), P(), *(lanes,) * 7),
                          out_specs=lanes, check_vma=False)
    return split(mx, d0, geoms, plan, pose, ref, w_th, q_th, keys, n_wp)


# The compiled chunk program, with the model, its data and the plans as arguments: one program
# per (sizes, addresses, config, mesh), shared by every rollout built on an equal model. On
# XLA's CPU backend (jaxlib 0.10) the fusion emitters make MJX's kinematics exponentially slow
# in the kinematic tree's depth (an 8-link chain compiles in seconds, 12 links never finish), so
# CPU compilations switch them off; the option is an XLA CPU flag only, other backends get none.
_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
_STATIC = ("idx", "obj_qpos", "config", "sequential", "mesh")
_run_lanes = jax.jit(_lanes, static_argnames=_STATIC)
_run_lanes_cpu = jax.jit(_lanes, static_argnames=_STATIC, compiler_options=_CPU_OPTIONS)


def _pad_to(x: Array, n: int) -> Array:
    """Pad the leading axis to ``n`` by repeating the first row."""
    extra = n - x.shape[0]
    return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[:1], extra, axis=0)], axis=0)


def make_mjx_rollout(model: mujoco.MjModel, params: SynergyParams,
                     config: ExecConfig = ExecConfig(), *, batch_size: int = 64,
                     devices: Sequence[jax.Device] | None = None
                     ) -> Callable[..., MjxRolloutResult]:
    """Build the batched MJX rollout of (action, object pose) pairs (optax-style factory).

    Every pair runs the plan, controller and stopping rule of
    :func:`nbpe.execute.execute_action` with the object's free joint placed at its pose
    (``"twin"`` references come from one extra rollout per action with the object moved away,
    through the same compiled program). Pairs are processed in chunks of ``batch_size`` lanes
    (``vmap`` on accelerators, ``lax.map`` on CPU; one ``lax.scan`` over all physics steps
    inside), each chunk split over ``devices`` along the pair axis (``jax.shard_map``: every
    device runs the one-device program on its lanes); the ``mjx.Model`` and ``mjx.Data`` are
    placed replicated on the devices once and passed to the compiled program as arguments.

    The C engine's pacing and approach are replayed as it runs them: with
    ``config.max_speed`` every action runs at its own substep count
    (:func:`nbpe.execute.paced_substeps`; the pairs are grouped by count, one compiled program
    per count, a handful since counts are doublings); with ``config.lead_in`` each pair's start
    is searched as the C engine searches it (``c_engine.start_search``: placement checks in
    MuJoCo's C engine on the host, no simulation) and the pair runs its action extended by that
    many segments, its outcome reported in the action's own waypoints (a stop on the way in is
    a stop at waypoint 0). Lanes of one count share one program whatever their lead-in: paths
    shorter than the group's longest end in holding.

    Args:
      model: :func:`nbpe.execute.build_execution_model` output (convex geoms only).
      params: synergy parameters of the model.
      config: as for :func:`nbpe.execute.execute_action`.
      batch_size: lanes per compiled call (rounded up to a multiple of the device count).
      devices: local devices to shard over (default: the default device only).

    Returns:
      ``rollout(actions, pair_action, poses, *, wrench_threshold=None, q_thres=None)
      -> MjxRolloutResult`` with ``actions`` an :class:`nbpe.types.Actions` batch ``[A]``,
      ``pair_action [N]`` int indices into it, ``poses [N, 7]`` object poses and optional
      per-pair thresholds ``[N]`` (default ``config``'s; ``inf`` disables a rule, e.g. to record
      the offsets of a whole path) and ``key`` (required iff ``config.noisy``; one stream per
      pair). ``rollout.stats`` holds the last call's timing
      (``wall_s``, ``physics_steps``, ``steps_per_s``, ``lanes``) and ``substeps`` / ``lead_in``,
      the number of pairs run at each substep count and each lead-in.
    """
    from mujoco import mjx

    lay = model_addresses(model, config)
    if lay.idx.motor < 0:
        raise ValueError("the MJX rollouts support synergy hands only (this robot's gripper is "
                         "position-controlled); use nbpe.execute.execute_action")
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
    geoms = jax.device_put((jnp.asarray(lay.robot_geom), jnp.asarray(lay.object_geom)),
                           replicated)
    platform = devices[0].platform
    cpu = platform == "cpu"
    run_lanes = functools.partial(_run_lanes_cpu if cpu else _run_lanes, mx, d0, geoms,
                                  idx=lay.idx, obj_qpos=lay.obj_qpos, sequential=cpu,
                                  mesh=mesh)
    # What one compiled program runs: a fixed substep count and the placement at its plan's
    # start (the pacing and the lead-in are resolved per pair on the host, below).
    fixed = dataclasses.replace(config, max_speed=None, lead_in=0)
    geom = robot.RobotGeometry.from_mjmodel(model) if config.max_speed is not None else None
    stats: dict[str, Any] = {}

    def run_chunks(plan: ControlPlan, pose: Array, ref: _Reference, w_th: Array, q_th: Array,
                   keys: Array, n_wp: Array, cfg: ExecConfig):
        n = pose.shape[0]
        n_pad = -(-n // chunk) * chunk
        args = jax.tree.map(lambda x: _pad_to(x, n_pad),
                            (plan, pose, ref, w_th, q_th, keys, n_wp))
        outs, refs = [], []
        for i in range(0, n_pad, chunk):
            part = jax.tree.map(lambda x, i=i: jax.device_put(x[i:i + chunk], lanes), args)
            o, r = run_lanes(*part, config=cfg)
            outs.append(o)
            refs.append(r)
        cat = lambda *x: jnp.concatenate(x)[:n]  # noqa: E731
        return jax.tree.map(cat, *outs), jax.tree.map(cat, *refs), n_pad

    def starts(acts: Actions, pair_action: np.ndarray, poses: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """``[N]`` each pair's lead-in (segments) and whether its start is blocked: the C
        engine's start search (placement checks only)."""
        lead = np.zeros(len(pair_action), np.int64)
        blocked = np.zeros(len(pair_action), bool)
        data = mujoco.MjData(model)
        for i, (a, pose) in enumerate(zip(pair_action, poses, strict=True)):
            mujoco.mj_resetData(model, data)
            data.qpos[lay.obj_qpos:lay.obj_qpos + 7] = pose
            mujoco.mj_forward(model, data)
            lead[i], blocked[i] = c_engine.start_search(
                model, data, params, jax.tree.map(lambda x, a=a: x[a], acts), lay, config)
        return lead, blocked

    def path(acts: Actions, a: int, lead: int) -> Actions:
        """Action ``a`` extended by ``lead`` segments (the C engine's extended action)."""
        one = jax.tree.map(lambda x: x[a], acts)
        return jax.tree.map(np.asarray, c_engine.extended_action(one, lead) if lead else one)

    def held_to(paths: Sequence[Actions], t_ext: int) -> Actions:
        """``[K]`` the paths, each held at its end to ``t_ext`` waypoints."""
        rows = [dataclasses.replace(one, **{
            f: np.concatenate([getattr(one, f), np.repeat(getattr(one, f)[-1:],
                                                          t_ext - one.q_arm.shape[0], 0)])
            for f in ("wrist", "sigma", "q_arm")}) for one in paths]
        return jax.tree.map(lambda *x: np.stack(x), *rows)

    def run_group(acts: Actions, n_wp: np.ndarray, which: np.ndarray, poses: np.ndarray,
                  w_th: Array, q_th: Array, keys: Array, cfg: ExecConfig) -> tuple[dict, int]:
        """The pairs ``which [N]`` (indices into ``acts [K]``, paths of ``n_wp [K]``
        waypoints) at one substep count; outcome in the paths' own frame, ``[N, T_ext]``."""
        k_n, t_ext = np.shape(acts.q_arm)[:2]
        plan = plan_actions(params, acts, lay.lead, lay.ctrl_lo, lay.ctrl_hi,
                            substeps=cfg.substeps, dt=lay.timestep)
        nj = len(lay.idx.hand_qpos)
        shape = (k_n, t_ext - 1, cfg.substeps)
        ref = _Reference(f0=jnp.zeros((k_n, 3)), tau0=jnp.zeros((k_n, 3)),
                         q0=jnp.zeros((k_n, nj)), f=jnp.zeros((*shape, 3)),
                         tau=jnp.zeros((*shape, 3)), q=jnp.zeros((*shape, nj)))
        wp = jnp.asarray(n_wp, jnp.int32)
        lanes_run = 0
        if cfg.reference == "twin":
            # The twin object stands upright (the scene's pose) far away on the table plane.
            far_pose = np.concatenate([lay.rest_pose[:3] + TWIN_SHIFT, lay.rest_pose[3:]])
            far = jnp.broadcast_to(jnp.asarray(far_pose, jnp.float32), (k_n, 7))
            inf = jnp.full((k_n,), jnp.inf, jnp.float32)
            twin_out, ref, pad = run_chunks(plan, far, ref, inf, inf,
                                            keys[:1].repeat(k_n, axis=0), wp, cfg)
            lanes_run += pad
            ref_ok = twin_out["finite"] & jax.vmap(
                lambda r: jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in
                                             jax.tree.leaves(r)])))(ref)
        else:
            ref_ok = jnp.ones((k_n,), bool)
        sel = jnp.asarray(which, jnp.int32)
        take = lambda x: x[sel]  # noqa: E731
        out, _, pad = run_chunks(jax.tree.map(take, plan), jnp.asarray(poses),
                                 jax.tree.map(take, ref), w_th, q_th, keys, wp[sel], cfg)
        out = dict(out, finite=out["finite"] & ref_ok[sel])
        return jax.tree.map(np.asarray, out), lanes_run + pad

    def rollout(actions: Actions, pair_action: Any, poses: Any, *,
                wrench_threshold: Any = None, q_thres: Any = None,
                key: Array | None = None) -> MjxRolloutResult:
        if not isinstance(actions, Actions):
            raise ValueError(f"actions must be an nbpe.types.Actions batch, got "
                             f"{type(actions).__name__}")
        q = np.shape(actions.q_arm)
        n_arm = len(lay.idx.arm_qpos)
        if len(q) != 3 or q[2] != n_arm or q[1] < 2:
            raise ValueError(f"actions.q_arm must be [A, T >= 2, {n_arm}], got {q}")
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
        acts = jax.tree.map(np.asarray, actions)
        pair_action = pair_action.astype(np.int64)
        lead, blocked = starts(acts, pair_action, poses.astype(np.float64))
        # One path per distinct (action, lead-in); its substep count under the speed limit.
        uniq, path_of = np.unique(pair_action * (config.lead_in + 1) + lead,
                                  return_inverse=True)
        path_a, path_lead = np.divmod(uniq, config.lead_in + 1)
        all_paths = [path(acts, int(a), int(ld)) for a, ld in zip(path_a, path_lead,
                                                                   strict=True)]
        path_n = np.asarray([config.substeps if geom is None else c_engine.paced_substeps(
            geom, params, one, config, lay.timestep) for one in all_paths])
        pair_n = path_n[path_of]
        res: dict[str, np.ndarray] = {}
        lanes_run = steps = 0
        for sub in np.unique(path_n):
            paths = np.flatnonzero(path_n == sub)
            mine = np.flatnonzero(pair_n == sub)
            t_ext = t_n + int(path_lead[paths].max())
            local = np.searchsorted(paths, path_of[mine])  # pair -> row of this group's paths
            cfg = dataclasses.replace(fixed, substeps=int(sub))
            out, run = run_group(held_to([all_paths[k] for k in paths], t_ext),
                                 t_n + path_lead[paths], local, poses[mine], w_th[mine],
                                 q_th[mine], keys[mine], cfg)
            lanes_run += run
            steps += run * (cfg.settle_steps + (t_ext - 1) * cfg.substeps + cfg.hold_steps)
            ld = lead[mine]
            stop, progress = c_engine.strip_lead_in_stop(out["stop_time"], out["stop_progress"],
                                                         ld, t_n)
            out = dict(out, stop_time=stop.astype(np.int32),
                       stop_progress=progress.astype(np.float32),
                       contact=c_engine.strip_lead_in_contact(out["contact"], ld, t_n),
                       **{f: c_engine.strip_lead_in(out[f], out["stop_time"], ld, t_n)
                          for f in ("wrench_offset", "joint_offset", "disp_pos",
                                    "disp_angle")})
            for f, v in out.items():
                res.setdefault(f, np.zeros((n, *v.shape[1:]), v.dtype))[mine] = v
        wall = time.perf_counter() - t0
        subs, sub_count = np.unique(pair_n, return_counts=True)
        leads, lead_count = np.unique(lead, return_counts=True)
        stats.update(wall_s=wall, lanes=lanes_run, physics_steps=steps,
                     steps_per_s=steps / wall, chunk=chunk, devices=n_dev, platform=platform,
                     substeps={int(k): int(c) for k, c in zip(subs, sub_count, strict=True)},
                     lead_in={int(k): int(c) for k, c in zip(leads, lead_count, strict=True)},
                     start_blocked=int(blocked.sum()))
        return MjxRolloutResult(**{f: jnp.asarray(v) for f, v in res.items()},
                                start_blocked=jnp.asarray(blocked))

    rollout.stats = stats
    return rollout
