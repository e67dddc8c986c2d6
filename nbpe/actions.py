"""Action primitives (paper §III-E, Fig. 2 a-c) and batched candidate generation.

An action is the interactive segment of a robot motion: a straight-line path of ``T`` wrist poses
that carries the primitive's *tool point* from the pre-action pose, ``standoff`` metres before a
target point, to ``through`` metres past it, plus the synergy value per waypoint:

- ``spring``: the back of the open, slack hand leads (the hand's -x axis points along the
  approach); fingers pushed towards the palm flex independently.
- ``grasp``: the palm leads (+x along the approach) with the hand open; over the last
  ``close_fraction`` of the path the tendon is pulled, sigma 0 -> 1 (adaptive grasp). Its tool
  point lies ``grasp_depth`` in front of the palm, where the closing fingers meet.
- ``poke``: the locked fist with the index extended, index tip first (+z along the approach).

Tool points come from the sphere model (``nbpe.robot``) in each primitive's hand posture, so
they follow the MJCF. Approach directions come from the upper hemisphere (the hand arrives from
above or from the side), with a random roll about the approach axis.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp

from nbpe import robot, se3
from nbpe.occupancy import GridSpec
from nbpe.robot import RobotGeometry, SynergyParams
from nbpe.types import Actions

Array = jax.Array

PRIMITIVES = ("spring", "grasp", "poke")
assert (PRIMITIVES.index("spring"), PRIMITIVES.index("grasp"), PRIMITIVES.index("poke")) == (
    robot.SPRING, robot.GRASP, robot.POKE)


def primitive_id(name: str) -> int:
    """Index of primitive ``name`` in :data:`PRIMITIVES`."""
    if name not in PRIMITIVES:
        raise ValueError(f"unknown primitive {name!r}; expected one of {PRIMITIVES}")
    return PRIMITIVES.index(name)


@dataclasses.dataclass(frozen=True)
class ActionConfig:
    """Static configuration of the primitives and of candidate sampling (hashable).

    Attributes:
      n_waypoints: T, waypoints per path (>= 2).
      standoff: tool-point distance (m) before the target at the pre-action pose.
      through: tool-point distance (m) past the target at the end of the path.
      grasp_depth: grasp tool point distance (m) in front of the palm surface.
      close_fraction: grasp closes (sigma 0 -> 1) over this last fraction of the path.
      primitives: names of the enabled primitives; candidates cycle through them.
      aim_fraction: fraction of targets drawn with probability proportional to p (1 - p) of
        the occupancy posterior (where hypotheses disagree); the rest are uniform over cells
        with posterior >= ``region_threshold`` (all cells if there are none).
      region_threshold: posterior level of the "occupied-ish" region for uniform targets.
      min_elevation: smallest angle (rad) of the direction from target to pre-action pose above
        the horizontal.
      ik_iters_first: IK iterations for the pre-action pose (from ``robot.ready_posture``).
      ik_iters: IK iterations per later waypoint (warm-started from the previous one).
      ik_damping: DLS damping (m).
      table_z: table top height (m).
      table_clearance: every sphere (and arm point, ``RobotGeometry.arm_point_*``) at the
        pre-action pose must clear the table by this (m); with ``hold_at_table``, at every
        waypoint.
      hold_at_table: a path whose robot would come within ``table_clearance`` of the table
        top is held at its last waypoint clear of it (the arm and the synergy stay there to
        the end): the executor's contact-free twin reference presses on the table too, so
        the wrench rule does not feel the table (and where an arm link above the wrist's
        force sensor reaches it, no sensor could), and the robot would run on into it
        against the stop model's prediction that the table stops it (measured: 237 of 1,024
        (action, hypothesis) pairs of a knob-cylinder problem stopped in the fast model and
        ran to the end in physics, `experiments/results/stopmodel/README.md`, session 14).
        False keeps such paths as planned.
      occupied_threshold: a cell with measured occupancy probability above this is "seen
        occupied"; no sphere (centre or its 6 axis extremes) may be in one at the pre-action
        pose.
      sweep_directions: K draws per target of (approach direction, roll, the hand point that
        passes through the target: the tool point, or half the time one of the hand's
        spheres); the draw whose hand sweeps the most disagreement before it is likely
        stopped is kept (:func:`swept_disagreement`). 1: one draw, the tool point straight at
        the target from anywhere on the cap. Why: a tool point aimed at the band where the
        hypotheses disagree (a small feature's possible places around a symmetric body)
        crosses it for a cell or two and then stops on the body every hypothesis shares; a
        hand passing along the band tests many of its places at once.
      oversample: ``oversample x A`` candidates are drawn and built, and the first ``A`` valid
        ones kept (in draw order; invalid ones fill the rest when too few are valid). Why:
        on a cluttered or low object most straight paths fail IK, the joint limits or the
        table (188 of 512 valid on the knob cylinder's first step), and scoring costs more
        than building (2 s to score 512 candidates on the 2-core CPU, 1.25 s to build 2,048),
        so the scorer's budget goes to paths the robot can run. 1: keep all ``A`` drawn.
    """

    n_waypoints: int = 32
    standoff: float = 0.12
    through: float = 0.03
    grasp_depth: float = 0.04
    close_fraction: float = 0.4
    primitives: tuple[str, ...] = PRIMITIVES
    aim_fraction: float = 0.75
    region_threshold: float = 0.5
    min_elevation: float = 0.2
    ik_iters_first: int = 40
    ik_iters: int = 5
    ik_damping: float = 0.03
    table_z: float = 0.0
    table_clearance: float = 0.005
    occupied_threshold: float = 0.5
    hold_at_table: bool = True
    sweep_directions: int = 1
    oversample: int = 1

    def __post_init__(self) -> None:
        if self.n_waypoints < 2:
            raise ValueError(f"ActionConfig.n_waypoints must be >= 2, got {self.n_waypoints}")
        for name in ("standoff", "through", "grasp_depth", "table_clearance"):
            if getattr(self, name) < 0:
                raise ValueError(f"ActionConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.standoff + self.through <= 0:
            raise ValueError("ActionConfig: standoff + through must be positive (path length)")
        if not 0 < self.close_fraction <= 1:
            raise ValueError(f"ActionConfig.close_fraction must lie in (0, 1], got "
                             f"{self.close_fraction}")
        if not 0 <= self.aim_fraction <= 1:
            raise ValueError(f"ActionConfig.aim_fraction must lie in [0, 1], got "
                             f"{self.aim_fraction}")
        if not 0 <= self.min_elevation < math.pi / 2:
            raise ValueError(f"ActionConfig.min_elevation must lie in [0, pi/2), got "
                             f"{self.min_elevation}")
        if not 0 < self.occupied_threshold < 1:
            raise ValueError("ActionConfig.occupied_threshold must lie in (0, 1)")
        if not isinstance(self.sweep_directions, int) or self.sweep_directions < 1:
            raise ValueError(f"ActionConfig.sweep_directions must be an int >= 1, got "
                             f"{self.sweep_directions!r}")
        if not isinstance(self.oversample, int) or self.oversample < 1:
            raise ValueError(f"ActionConfig.oversample must be an int >= 1, got "
                             f"{self.oversample!r}")
        if self.ik_iters_first < 1 or self.ik_iters < 1:
            raise ValueError("ActionConfig: IK iteration counts must be >= 1")
        prims = tuple(self.primitives)
        if not prims or len(set(prims)) != len(prims):
            raise ValueError(f"ActionConfig.primitives must be non-empty and distinct, got {prims}")
        for p in prims:
            primitive_id(p)
        object.__setattr__(self, "primitives", prims)


# --------------------------------------------------------------------------------------------
# Primitive geometry
# --------------------------------------------------------------------------------------------

def lead_direction(primitive: Array, geom: RobotGeometry | None = None) -> Array:
    """Hand-frame unit vector pointing along the approach for ``primitive [...]``. ``[..., 3]``.

    The robot's (``geom.description.lead``, its MJCF's ``nbpe_lead``); without ``geom`` the
    SoftHand's: spring ``-x`` (the back), grasp ``+x`` (the palm), poke ``+z`` (the index)."""
    lead = robot.description.DEFAULT_LEAD if geom is None else geom.description.lead
    return jnp.asarray(lead, jnp.float32)[jnp.asarray(primitive, jnp.int32)]


def tool_point(geom: RobotGeometry, params: SynergyParams, primitive: Array,
               config: ActionConfig) -> Array:
    """Hand-frame tool point ``[3]`` (m) of one primitive, from the hand spheres in its posture.

    spring: the centroid of the hand, pushed out to the back surface; grasp: the same on the
    palm side plus ``grasp_depth``; poke: the tip of the most leading sphere (the index tip).
    """
    primitive = jnp.asarray(primitive, jnp.int32)
    lead = lead_direction(primitive, geom)
    q_hand = robot.hand_posture(params, primitive, 0.0)
    q_arm = jnp.zeros((geom.n_arm,), jnp.float32)
    wrist = robot.wrist_pose(geom, q_arm)
    world = robot.sphere_centers(geom, q_arm, q_hand)
    local = se3.pose_apply(se3.pose_inverse(wrist), world)  # [S, 3] hand frame
    w = geom.in_hand.astype(jnp.float32)
    extent = local @ lead + geom.sphere_radius  # how far each sphere reaches along lead
    extent = jnp.where(geom.in_hand, extent, -jnp.inf)
    centroid = (w @ local) / jnp.sum(w)
    front = jnp.max(extent)
    surface = centroid + (front - centroid @ lead) * lead
    tip = jnp.argmax(extent)
    poke_tip = local[tip] + geom.sphere_radius[tip] * lead
    return jnp.where(primitive == robot.POKE, poke_tip,
                     jnp.where(primitive == robot.GRASP, surface + config.grasp_depth * lead,
                               surface))


def _align(a: Array, b: Array) -> Array:
    """Shortest-arc unit quaternion rotating unit vector ``a`` onto ``b`` (``[3]`` each)."""
    dot = jnp.dot(a, b)
    axis = jnp.cross(a, b)
    # Antiparallel: rotate by pi about any axis perpendicular to a.
    helper = jnp.where(jnp.abs(a[0]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0]))
    perp = jnp.cross(a, helper)
    perp = perp / jnp.linalg.norm(perp)
    anti = dot < -1.0 + 1e-6
    q = jnp.where(anti, jnp.concatenate([jnp.zeros(1), perp]),
                  jnp.concatenate([(1.0 + dot)[None], axis]))
    return se3.quat_normalize(q)


def _hand_orientation(lead: Array, approach: Array, roll: Array) -> Array:
    """The hand's world orientation ``[4]`` (wxyz): hand-frame ``lead`` along unit
    ``approach``, then turned by ``roll`` (rad) about it."""
    return se3.quat_mul(se3.quat_from_axis_angle(approach, roll), _align(lead, approach))


def _one_path(tool_local: Array, lead: Array, target: Array, approach: Array, roll: Array,
              s: Array) -> Array:
    """Wrist poses ``[T, 7]`` carrying ``tool_local`` along ``target + s * approach``."""
    quat = _hand_orientation(lead, approach, roll)
    tool = target + s[:, None] * approach  # [T, 3]
    pos = tool - se3.quat_rotate(quat, tool_local)
    return se3.make_pose(pos, jnp.broadcast_to(quat, (s.shape[0], 4)))


def _sigma_profile(primitive: Array, config: ActionConfig) -> Array:
    """``[A, T]`` synergy values: grasp ramps 0 -> 1 over the last ``close_fraction``."""
    last = config.n_waypoints - 1
    start = (1.0 - config.close_fraction) * last
    # Written in waypoint units so the last waypoint is exactly sigma = 1.
    ramp = jnp.clip((jnp.arange(config.n_waypoints) - start) / (last - start), 0.0, 1.0)
    return jnp.where((primitive == robot.GRASP)[:, None], ramp[None, :], 0.0)


def _ik_along(geom: RobotGeometry, wrist: Array, config: ActionConfig) -> tuple[Array, Array]:
    """IK for ``wrist [A, T, 7]``: the pre-action pose from the default posture, then each
    waypoint warm-started from the previous one. Returns ``q [A, T, n_arm]``, ``ok [A, T]``."""
    q0, ok0, _, _ = robot.solve_ik(geom, wrist[:, 0], robot.ready_posture(geom),
                                   iters=config.ik_iters_first, damping=config.ik_damping)

    def step(q_prev, target):
        q, ok, _, _ = robot.solve_ik(geom, target, q_prev, iters=config.ik_iters,
                                     damping=config.ik_damping)
        return q, (q, ok)

    _, (qs, oks) = jax.lax.scan(step, q0, jnp.swapaxes(wrist[:, 1:], 0, 1))
    q = jnp.concatenate([q0[:, None], jnp.swapaxes(qs, 0, 1)], axis=1)
    ok = jnp.concatenate([ok0[:, None], jnp.swapaxes(oks, 0, 1)], axis=1)
    return q, ok


def _sphere_probe_points(centers: Array, radii: Array) -> Array:
    """Centre and the 6 axis extremes of each sphere. ``[..., S, 7, 3]``."""
    offs = jnp.concatenate([jnp.zeros((1, 3)), jnp.eye(3), -jnp.eye(3)], axis=0)
    return centers[..., :, None, :] + radii[:, None, None] * offs


def _table_clear(geom: RobotGeometry, params: SynergyParams, primitive: Array, q_arm: Array,
                 sigma: Array, config: ActionConfig) -> tuple[Array, Array]:
    """``[A, T]`` bool: at each waypoint no sphere and no arm point is below the table top plus
    ``config.table_clearance``; and ``[A, T, S, 3]`` the spheres' centres (world, m).

    ``q_arm [A, T, n_arm]``, ``sigma [A, T]``; the hand at the synergy model's contact-free
    posture."""
    q_hand = robot.hand_posture(params, primitive[:, None], sigma)  # [A, T, NJ]
    fk = jax.vmap(jax.vmap(lambda qa, qh: robot.forward_kinematics(geom, qa, qh)))
    poses = fk(q_arm, q_hand)  # [A, T, nb, 7]

    def points(body, local):  # body-frame points -> world, [A, T, K, 3]
        sel = poses[:, :, body]
        return se3.quat_rotate(sel[..., 3:], local) + sel[..., :3]

    centers = points(geom.sphere_body, geom.sphere_local)
    floor = config.table_z + config.table_clearance
    clear = jnp.all(centers[..., 2] - geom.sphere_radius >= floor, axis=-1)
    if geom.arm_point_body.shape[0]:
        pts = points(geom.arm_point_body, geom.arm_point_local)
        clear &= jnp.all(pts[..., 2] - geom.arm_point_radius >= floor, axis=-1)
    return clear, centers


def _hold_at_table(clear: Array, *paths: Array) -> tuple[Array, ...]:
    """Each of ``paths`` (``[A, T, ...]``: the wrist, arm joints, synergy) held from the first
    waypoint that is not ``clear [A, T]`` on at the waypoint before it (a path not clear at
    its first waypoint is left as it is: it is invalid)."""
    t_n = clear.shape[1]
    first = jnp.where(jnp.all(clear, axis=1), t_n, jnp.argmin(clear, axis=1))  # [A]
    idx = jnp.minimum(jnp.arange(t_n)[None, :], jnp.maximum(first - 1, 0)[:, None])  # [A, T]
    idx = jnp.where((first == 0)[:, None], jnp.arange(t_n)[None, :], idx)
    return tuple(jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)
                 for x in paths)


def _pre_action_clear(geom: RobotGeometry, centers: Array, table_clear: Array, config: ActionConfig,
                      measured_log_odds: Array | None, spec: GridSpec | None) -> Array:
    """``[A]`` bool: at the pre-action pose no sphere or arm point is below the table (plus
    clearance: ``table_clear [A]``) and no sphere (``centers [A, S, 3]``) touches a cell seen
    occupied."""
    clear = table_clear
    if measured_log_odds is not None:
        probes = _sphere_probe_points(centers, geom.sphere_radius)
        cells = spec.flat_index(probes)
        occupied = jax.nn.sigmoid(measured_log_odds[jnp.maximum(cells, 0)])
        hit = (cells >= 0) & (occupied > config.occupied_threshold)
        clear &= ~jnp.any(hit, axis=(-1, -2))
    return clear


@partial(jax.jit, static_argnames=("config", "spec"))
def _build(geom, params, primitive, tool_local, target, approach, roll, measured_log_odds, *,
           config, spec):
    lead = lead_direction(primitive, geom)
    s = jnp.linspace(-config.standoff, config.through, config.n_waypoints)
    wrist = jax.vmap(lambda t, ld, tg, ap, r: _one_path(t, ld, tg, ap, r, s))(
        tool_local, lead, target, approach, roll)
    sigma = _sigma_profile(primitive, config)
    q_arm, ok = _ik_along(geom, wrist, config)
    sigma = jnp.broadcast_to(sigma, q_arm.shape[:2])
    # Every waypoint's kinematics only where the hold needs it; the pre-action pose otherwise.
    t_k = q_arm.shape[1] if config.hold_at_table else 1
    table_clear, centers = _table_clear(geom, params, primitive, q_arm[:, :t_k], sigma[:, :t_k],
                                        config)
    clear = _pre_action_clear(geom, centers[:, 0], table_clear[:, 0], config, measured_log_odds,
                              spec)
    if config.hold_at_table:
        # The path that runs: IK and joint limits are asked of it, not of the waypoints past
        # the hold.
        wrist, q_arm, sigma, ok = _hold_at_table(table_clear, wrist, q_arm, sigma, ok)
    in_limits = jnp.all((q_arm >= geom.arm_lower) & (q_arm <= geom.arm_upper), axis=(-1, -2))
    valid = jnp.all(ok, axis=-1) & in_limits & clear
    return Actions(primitive=primitive, wrist=wrist, sigma=sigma, q_arm=q_arm, valid=valid)


def _path_config(config: ActionConfig) -> ActionConfig:
    """``config`` with the sampler's own fields at their defaults: the paths' compiled program
    does not read them, so changing one of them does not compile the paths again."""
    d = ActionConfig()
    return dataclasses.replace(config, primitives=d.primitives, aim_fraction=d.aim_fraction,
                               region_threshold=d.region_threshold,
                               min_elevation=d.min_elevation,
                               sweep_directions=d.sweep_directions, oversample=d.oversample)


def build_actions(geom: RobotGeometry, params: SynergyParams, primitive: Array, target: Array,
                  approach: Array, roll: Array, *, config: ActionConfig = ActionConfig(),
                  measured_log_odds: Array | None = None, spec: GridSpec | None = None
                  ) -> Actions:
    """Actions from explicit parameters (batched over ``A``).

    Args:
      primitive: ``[A]`` int, index into :data:`PRIMITIVES`.
      target: ``[A, 3]`` point (m, world) the tool point passes through.
      approach: ``[A, 3]`` direction of travel (normalised here).
      roll: ``[A]`` rotation (rad) of the hand about the approach axis.
      measured_log_odds, spec: optional ``[G]`` grid of camera measurements; when given, the
        pre-action pose must not touch cells seen occupied.
    Returns: :class:`nbpe.types.Actions` with ``T = config.n_waypoints``.
    """
    primitive = jnp.asarray(primitive, jnp.int32)
    target = jnp.asarray(target, jnp.float32)
    approach = jnp.asarray(approach, jnp.float32)
    roll = jnp.asarray(roll, jnp.float32)
    a = primitive.shape[0] if primitive.ndim == 1 else -1
    if a < 1 or target.shape != (a, 3) or approach.shape != (a, 3) or roll.shape != (a,):
        raise ValueError(f"build_actions: need primitive [A], target [A, 3], approach [A, 3], "
                         f"roll [A]; got {primitive.shape}, {target.shape}, {approach.shape}, "
                         f"{roll.shape}")
    approach = approach / jnp.maximum(jnp.linalg.norm(approach, axis=-1, keepdims=True), 1e-12)
    if (measured_log_odds is None) != (spec is None):
        raise ValueError("build_actions: pass measured_log_odds and spec together")
    if spec is not None:
        measured_log_odds = _check_grid("measured_log_odds", measured_log_odds, spec)
    tools, _ = _hand_points(geom, params, grasp_depth=config.grasp_depth)
    return _build(geom, params, primitive, tools[primitive], target, approach, roll,
                  measured_log_odds, config=_path_config(config), spec=spec)


# --------------------------------------------------------------------------------------------
# Candidate sampling
# --------------------------------------------------------------------------------------------


def _check_grid(name: str, values, spec: GridSpec) -> Array:
    values = jnp.asarray(values, jnp.float32)
    if values.shape != (spec.num_cells,):
        raise ValueError(f"{name} must have shape [G] = [{spec.num_cells}] for grid "
                         f"{spec.shape}, got {values.shape}")
    return values


def _sample_cells(key: Array, weights: Array, n: int) -> Array:
    """``n`` flat indices drawn with probability ∝ ``weights [G]`` (inverse CDF: O(G + n log G),
    where Gumbel-max would cost O(n G))."""
    cdf = jnp.cumsum(weights)
    u = jax.random.uniform(key, (n,)) * cdf[-1]
    return jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, weights.shape[0] - 1)


def _sample_targets(key: Array, posterior: Array, spec: GridSpec, n: int,
                    config: ActionConfig) -> Array:
    """``[n, 3]`` world target points inside sampled cells (aimed or uniform)."""
    k_aim, k_uni, k_mix, k_jit = jax.random.split(key, 4)
    p = jnp.clip(posterior, 0.0, 1.0)
    disagreement = p * (1.0 - p)
    # All-certain grids have no disagreement: fall back to uniform over all cells.
    disagreement = jnp.where(jnp.sum(disagreement) > 0, disagreement, 1.0)
    region = (p >= config.region_threshold).astype(jnp.float32)
    region = jnp.where(jnp.sum(region) > 0, region, 1.0)
    aimed = _sample_cells(k_aim, disagreement, n)
    uniform = _sample_cells(k_uni, region, n)
    cells = jnp.where(jax.random.uniform(k_mix, (n,)) < config.aim_fraction, aimed, uniform)
    corner = spec.cell_center(spec.unravel(cells)) - 0.5 * spec.cell
    return corner + jax.random.uniform(k_jit, (n, 3)) * spec.cell


def _sample_approach(key: Array, n: int, min_elevation: float) -> Array:
    """``[n, 3]`` unit directions of travel whose reverse is uniform on the spherical cap above
    ``min_elevation`` (the hand comes from above or the side, never from below the target)."""
    kz, kphi = jax.random.split(key)
    z = jax.random.uniform(kz, (n,), minval=math.sin(min_elevation), maxval=1.0)
    phi = jax.random.uniform(kphi, (n,), minval=-math.pi, maxval=math.pi)
    rho = jnp.sqrt(jnp.maximum(1.0 - z * z, 0.0))
    return -jnp.stack([rho * jnp.cos(phi), rho * jnp.sin(phi), z], axis=-1)


def _hand_local(geom: RobotGeometry, params: SynergyParams, primitive: Array) -> Array:
    """Hand-frame centres ``[S, 3]`` of the spheres in ``primitive``'s open posture."""
    q_arm = jnp.zeros((geom.n_arm,), jnp.float32)
    world = robot.sphere_centers(geom, q_arm, robot.hand_posture(params, primitive, 0.0))
    return se3.pose_apply(se3.pose_inverse(robot.wrist_pose(geom, q_arm)), world)


@partial(jax.jit, static_argnames=("grasp_depth",))
def _hand_points(geom: RobotGeometry, params: SynergyParams, *, grasp_depth: float
                 ) -> tuple[Array, Array]:
    """Per primitive, the hand-frame tool point ``[3, 3]`` and sphere centres ``[3, S, 3]``.
    Their own small program, so the sampler's and the paths' programs do not each compile the
    hand's kinematics."""
    prims = jnp.arange(len(PRIMITIVES))
    cfg = ActionConfig(grasp_depth=grasp_depth)
    tools = jax.vmap(lambda q: tool_point(geom, params, q, cfg))(prims)
    return tools, jax.vmap(lambda q: _hand_local(geom, params, q))(prims)


def swept_disagreement(posterior: Array, spec: GridSpec, points: Array,
                       mask: Array | None = None) -> Array:
    """Expected disagreement a moving set of points sweeps. ``points [..., T, S, 3]`` (world,
    m): ``S`` points (a hand's spheres; ``mask [S]`` the ones that count) at ``T`` steps of a
    path -> ``[...]``.

    With ``p`` the occupancy posterior at each point (0 outside the grid), step ``t`` adds
    ``sum_s p (1 - p)`` (the hypotheses' disagreement the points meet there) times
    ``prod_{t' < t} prod_s (1 - p)`` (the probability that nothing stopped them before). A
    path into the body every hypothesis shares stops counting at its surface; a path along the
    band where they disagree counts all of it. A proposal score for sampling candidates only;
    the scorer (eqs. 12-19) judges them.
    """
    cells = spec.flat_index(points)
    p = jnp.where(cells >= 0, jnp.clip(posterior, 0.0, 1.0)[jnp.maximum(cells, 0)], 0.0)
    if mask is not None:
        p = jnp.where(mask, p, 0.0)
    log_free = jnp.sum(jnp.log1p(-jnp.minimum(p, 1.0 - 1e-6)), axis=-1)  # [..., T]
    before = jnp.cumsum(log_free, axis=-1) - log_free
    return jnp.sum(jnp.sum(p * (1.0 - p), axis=-1) * jnp.exp(before), axis=-1)


def _pick_sweeps(key, geom, tools, local, posterior, primitive, target, *, spec, config):
    """``approach [n, 3]``, ``roll [n]`` and ``aim [n, 3]`` (the hand-frame point carried
    through ``target``): of ``config.sweep_directions`` draws per candidate, the one whose
    hand sweeps the most disagreement (:func:`swept_disagreement`). A draw aims the
    primitive's tool point or, half the time, one of the hand's spheres at the target, so a
    hand's edge can pass along a band the tool point could only cross."""
    n, k_dirs = target.shape[0], config.sweep_directions
    k_a, k_r, k_s, k_u = jax.random.split(key, 4)
    approach = _sample_approach(k_a, n * k_dirs, config.min_elevation).reshape(n, k_dirs, 3)
    roll = jax.random.uniform(k_r, (n, k_dirs), minval=-math.pi, maxval=math.pi)
    hand = jnp.flatnonzero(geom.in_hand, size=int(geom.in_hand.shape[0]), fill_value=0)
    n_hand = jnp.sum(geom.in_hand)
    pick = hand[jax.random.randint(k_s, (n, k_dirs), 0, n_hand)]
    use_sphere = jax.random.uniform(k_u, (n, k_dirs)) < 0.5
    aim = jnp.where(use_sphere[..., None], local[primitive[:, None], pick],
                    tools[primitive][:, None, :])  # [n, K, 3]
    lead = lead_direction(primitive, geom)
    spheres = local[primitive]  # [n, S, 3]
    s = jnp.linspace(-config.standoff, config.through, config.n_waypoints)

    def score(draw):
        ap, rl, am = draw  # [n, 3], [n], [n, 3]
        quat = jax.vmap(_hand_orientation)(lead, ap, rl)
        rel = se3.quat_rotate(quat[:, None, :], spheres - am[:, None, :])  # [n, S, 3]
        pts = (target[:, None, None, :] + s[None, :, None, None] * ap[:, None, None, :]
               + rel[:, None, :, :])  # [n, T, S, 3]
        return swept_disagreement(posterior, spec, pts, geom.in_hand)

    swept = jax.lax.map(score, (jnp.swapaxes(approach, 0, 1), roll.T,
                                jnp.swapaxes(aim, 0, 1))).T  # [n, K]
    best = jnp.argmax(swept, axis=1)

    def take(x):
        return jnp.take_along_axis(x, best.reshape((n, 1) + (1,) * (x.ndim - 2)), axis=1)[:, 0]

    return take(approach), take(roll), take(aim)


@partial(jax.jit, static_argnames=("n", "spec", "config"))
def _sample_parameters(key, geom, tools, local, posterior, *, n, spec, config):
    """``primitive [n]``, ``aim [n, 3]`` (the hand-frame point carried through the target),
    ``target [n, 3]``, ``approach [n, 3]``, ``roll [n]``; ``tools``, ``local``:
    :func:`_hand_points`."""
    k_t, k_a, k_r = jax.random.split(key, 3)
    enabled = jnp.asarray([primitive_id(p) for p in config.primitives], jnp.int32)
    primitive = enabled[jnp.arange(n) % enabled.shape[0]]
    target = _sample_targets(k_t, posterior, spec, n, config)
    if config.sweep_directions == 1:
        approach = _sample_approach(k_a, n, config.min_elevation)
        roll = jax.random.uniform(k_r, (n,), minval=-math.pi, maxval=math.pi)
        return primitive, tools[primitive], target, approach, roll
    approach, roll, aim = _pick_sweeps(k_a, geom, tools, local, posterior, primitive, target,
                                       spec=spec, config=config)
    return primitive, aim, target, approach, roll


def sample_candidates(geom: RobotGeometry, params: SynergyParams, *, key: Array, n: int,
                      posterior: Array, measured_log_odds: Array, spec: GridSpec,
                      config: ActionConfig = ActionConfig()) -> Actions:
    """``n`` candidate actions around the belief's occupancy posterior (static ``A = n``).

    Primitives cycle through ``config.primitives``; targets are cells drawn ∝ p (1 - p) of
    ``posterior`` (mixed with uniform cells of the occupied-ish region, see
    :class:`ActionConfig`), jittered inside the cell; approach directions from the upper
    hemisphere; random roll. Every waypoint is solved by IK (warm-started along the path).

    Args:
      key: PRNG key.
      n: number of candidates A (static).
      posterior: ``[G]`` occupancy posterior p(m_j = 1 | z) (eq. 4).
      measured_log_odds: ``[G]`` log-odds of the camera measurements alone.
      spec: the grid.
    Returns: :class:`nbpe.types.Actions`; ``valid`` = IK within 1 mm / 1 deg at every waypoint,
      joints within limits, and at the pre-action pose no sphere below the table (and no arm
      link point) and no sphere in a cell seen occupied.
    """
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    offered = geom.description.primitives
    if any(p not in offered for p in config.primitives):
        raise ValueError(f"primitives {config.primitives} include one the robot does not offer "
                         f"(it offers {offered}, its MJCF's poke equalities and "
                         "nbpe_primitives decide)")
    posterior = _check_grid("posterior", posterior, spec)
    measured_log_odds = _check_grid("measured_log_odds", measured_log_odds, spec)
    # Two jitted stages (sampling, then the paths) rather than one: build_actions with the
    # same sizes reuses the compiled paths.
    drawn = n * config.oversample
    tools, local = _hand_points(geom, params, grasp_depth=config.grasp_depth)
    primitive, aim, target, approach, roll = _sample_parameters(
        key, geom, tools, local, posterior, n=drawn, spec=spec, config=config)
    cands = _build(geom, params, primitive, aim, target, approach, roll, measured_log_odds,
                   config=_path_config(config), spec=spec)
    return cands if drawn == n else _first_valid(cands, n=n)


@partial(jax.jit, static_argnames=("n",))
def _first_valid(cands: Actions, *, n: int) -> Actions:
    """The first ``n`` valid of ``cands`` in order, then invalid ones if too few are valid."""
    keep = jnp.argsort(~cands.valid, stable=True)[:n]
    return jax.tree.map(lambda x: x[keep], cands)
