"""Object-aware gentleness: the stop threshold of eq. 11 from how easily the object moves.

A fixed wrench threshold (``nbpe.stop_rule.WRENCH_THRESHOLD``) protects a heavy, squat object
but not a light or tall one: the hand may push a 150 g bottle over before its wrist F/T sensor
reads 3 N. This module computes, from the known object (its convex parts, mass, resting pose
on the table) and the scene's friction, the lowest horizontal force at the hand's possible
contact heights that moves it, and sets eq. 11's threshold below it.

Quasi-static model of an object standing on the table (z = 0) under gravity ``g``, pushed by a
horizontal force ``F`` at height ``h`` above the table:

- it slides once ``F > mu m g`` (Coulomb friction ``mu`` between object and table);
- it tips about an edge of its support polygon (the convex hull of its points on the table)
  once ``F h > m g r(d)``, with ``r(d)`` the horizontal distance from the centre of mass to
  that edge in the push direction ``d``; over every direction the least lever is ``r_min``,
  the distance from the centre of mass' projection to the polygon's boundary.

The hand can touch the object anywhere up to its top ``h_top``, so the least force that moves
it is ``F_move = m g min(mu, r_min / h_top)`` (:class:`PushResistance`). The wrench offset of
eq. 11 is at least the contact force (``||f - f0|| <= w``), so a threshold ``w_th < F_move``
stops a quasi-static push before the object moves; :func:`wrench_threshold` takes a
``safety`` fraction of it for the dynamics (the stop takes effect a few milliseconds after the
rule fires, while the hand still moves), never below the F/T noise floor (else noise alone
stops actions) nor above the configured threshold.

A threshold does not bound the impulse of the first touch: the force jumps from zero to
newtons within one 2 ms step when the hand arrives fast. The energy barrier does: tipping
about the nearest support edge lifts the centre of mass by ``dz = sqrt(r_min^2 + c^2) - c``
(``c`` its height), so an object spun about that edge at ``omega`` tips over only if
``I_e omega^2 / 2 > m g dz`` (``I_e``: the moment of inertia about the edge). A contact at the
top moving at ``v`` spins it at ``v / h_top``: :attr:`PushResistance.tip_speed` ``= h_top
sqrt(2 m g dz / I_e)`` is the hand speed that, fully imparted there, knocks it over, and
:func:`max_speed` limits the executor's hand to ``speed_factor`` times it
(``ExecConfig.max_speed``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from nbpe.execute.config import ExecConfig
from nbpe.objects import ObjectModel

__all__ = ["GentleConfig", "PushResistance", "episode_config", "gentle_exec_config",
           "max_speed", "noise_floor", "push_resistance", "scene_friction", "wrench_threshold"]

GRAVITY = 9.81
"""m/s^2, the scene's gravity (MuJoCo's default)."""


@dataclasses.dataclass(frozen=True)
class GentleConfig:
    """How the episode's wrench threshold follows the object (hashable).

    Attributes:
      safety: the threshold is this fraction of the least moving force (in (0, 1]): margin
        for the hand's momentum at the first touch and the contact forces' spikes.
      noise_sigmas: the noise floor is this many standard deviations of eq. 11's offset from
        the F/T noise alone (``ExecConfig.ft_noise_force``, ``ft_noise_torque``), so noise
        does not stop an action.
      min_threshold: N, the floor when the F/T noise is zero or tiny (the simulator's readings
        differ from the contact-free twin's by solver tolerance only).
      support_tolerance: m, the object's points within this height of its lowest point rest
        on the table (the support polygon).
      speed_factor: the hand's speed limit is this multiple of the least tip speed
        (``None``: no speed limit, the threshold alone).
      min_speed: m/s, the speed limit's floor (an object that tips at any speed would
        otherwise stop the hand).
      lead_in: ``ExecConfig.lead_in``: when placing the robot at an action's pre-action pose
        would penetrate the object, approach it over up to this many segments under the
        stopping rule instead (the placement would knock the object aside unchecked).
    """

    safety: float = 0.5
    noise_sigmas: float = 6.0
    min_threshold: float = 0.05
    support_tolerance: float = 0.002
    speed_factor: float | None = 1.0
    min_speed: float = 0.02
    lead_in: int = 6

    def __post_init__(self) -> None:
        if not 0.0 < self.safety <= 1.0:
            raise ValueError(f"GentleConfig.safety must lie in (0, 1], got {self.safety}")
        if self.speed_factor is not None and not (isinstance(self.speed_factor, int | float)
                                                  and 0 < self.speed_factor < math.inf):
            raise ValueError(f"GentleConfig.speed_factor must be None or positive and finite, "
                             f"got {self.speed_factor!r}")
        if not isinstance(self.lead_in, int) or self.lead_in < 0:
            raise ValueError(f"GentleConfig.lead_in must be an int >= 0, got {self.lead_in!r}")
        for name in ("noise_sigmas", "min_threshold", "support_tolerance", "min_speed"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0 and math.isfinite(v)):
                raise ValueError(f"GentleConfig.{name} must be positive and finite, got {v!r}")


@dataclasses.dataclass(frozen=True)
class PushResistance:
    """How easily an object resting on the table moves under a horizontal push.

    Attributes:
      mass: kg.
      friction: ``mu`` between the object and the table.
      height: m, the object's top above the table (the highest contact the hand can make).
      com_height: m, the centre of mass above the table.
      lever: m, ``r_min``: the centre of mass' horizontal distance to the support polygon's
        boundary (0 if it lies outside: the object is not stable).
      slide: N, ``mu m g``.
      tip: N, ``m g r_min / height``: the least force that tips it, pushed at its top.
      tip_speed: m/s, ``height sqrt(2 m g dz / I_e)``: the speed of a contact at the top that,
        fully imparted, tips it over the nearest support edge (0 if it is not stable).
    """

    mass: float
    friction: float
    height: float
    com_height: float
    lever: float
    slide: float
    tip: float
    tip_speed: float

    @property
    def force(self) -> float:
        """N, the least horizontal force at any contact height that moves the object."""
        return min(self.slide, self.tip)

    def tip_at(self, height: Any) -> Any:
        """N, the horizontal force at ``height`` (m above the table, ``> 0``) that tips it."""
        return self.mass * GRAVITY * self.lever / np.asarray(height, np.float64)


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate ``v [N, 3]`` by the unit quaternion ``quat [4]`` (w, x, y, z)."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64) / np.linalg.norm(quat))
    return v @ mat.reshape(3, 3).T


def _nearest_edge(points_xy: np.ndarray, com_xy: np.ndarray) -> tuple[float, np.ndarray]:
    """Distance (m) from ``com_xy [2]`` to the boundary of the convex hull of ``points_xy
    [N, 2]`` and the outward unit normal ``[2]`` of the nearest edge; ``(0, any)`` if it lies
    outside or the hull is degenerate (a line or a point)."""
    none = (0.0, np.array([1.0, 0.0]))
    if len(points_xy) < 3:
        return none
    try:
        hull = ConvexHull(points_xy)
    except Exception:  # qhull: collinear or coincident support points
        return none
    # Each facet: n . x + c <= 0 inside, |n| = 1; the distance to the boundary is min(-n.x - c).
    d = -(hull.equations[:, :2] @ com_xy + hull.equations[:, 2])
    k = int(np.argmin(d))
    return (max(0.0, float(d[k])), hull.equations[k, :2]) if d[k] > 0 else none


def push_resistance(obj: ObjectModel, pose: Sequence[float], friction: float, *,
                    support_tolerance: float = 0.002) -> PushResistance:
    """The :class:`PushResistance` of ``obj`` standing at ``pose`` (``[7]``: position (m),
    w x y z quaternion) on the table, with object-table friction ``friction``.

    The centre of mass is that of a uniform solid of the object's mesh (as the scene's MuJoCo
    body has); the support polygon comes from the convex parts' vertices (the physics'
    collision geometry) within ``support_tolerance`` of the lowest one."""
    if not (math.isfinite(friction) and friction >= 0):
        raise ValueError(f"friction must be finite and >= 0, got {friction}")
    pose = np.asarray(pose, np.float64)
    verts = np.concatenate([np.asarray(p.vertices, np.float64) for p in obj.parts])
    world = _rotate(pose[3:], verts) + pose[:3]
    com = _rotate(pose[3:], np.asarray(obj.mesh.center_mass, np.float64)[None])[0] + pose[:3]
    z0 = float(world[:, 2].min())
    support = world[world[:, 2] <= z0 + support_tolerance, :2]
    lever, normal = _nearest_edge(support, com[:2])
    height = float(world[:, 2].max()) - z0
    com_height = float(com[2]) - z0
    weight = obj.mass * GRAVITY
    # The moment of inertia about the nearest edge (uniform solid, as the scene's body).
    mesh = obj.mesh.copy()
    mesh.density = obj.mass / mesh.volume
    mat = _rotate(pose[3:], np.eye(3)).T  # object -> world rotation
    inertia = mat @ np.asarray(mesh.moment_inertia, np.float64) @ mat.T
    axis = np.array([-normal[1], normal[0], 0.0])
    arm2 = lever**2 + com_height**2
    edge_inertia = float(axis @ inertia @ axis) + obj.mass * arm2
    rise = math.sqrt(arm2) - com_height
    tip_speed = height * math.sqrt(2.0 * weight * rise / edge_inertia) if lever > 0 else 0.0
    return PushResistance(mass=float(obj.mass), friction=float(friction), height=height,
                          com_height=com_height, lever=lever, slide=float(friction) * weight,
                          tip=weight * lever / height, tip_speed=tip_speed)


def scene_friction(model: mujoco.MjModel, object_geoms: Sequence[int], table_geom: int) -> float:
    """The sliding friction MuJoCo uses between the object's geoms and the table: for geoms of
    equal priority the larger of the two (per geom pair), and the least over the object's
    geoms (the most slippery part decides)."""
    table = float(model.geom_friction[table_geom, 0])
    prio = model.geom_priority
    out = []
    for g in object_geoms:
        own = float(model.geom_friction[g, 0])
        if prio[g] == prio[table_geom]:
            out.append(max(own, table))
        else:
            out.append(own if prio[g] > prio[table_geom] else table)
    return min(out)


def noise_floor(config: ExecConfig, gentle: GentleConfig = GentleConfig()) -> float:
    """N, the lowest threshold noise alone does not reach: ``noise_sigmas`` standard deviations
    of eq. 11's offset under the configured F/T noise (each axis' std ``s_f`` and ``s_tau``,
    ``||.||`` of 3 axes about ``sqrt(3) s``), at least ``min_threshold``."""
    spread = math.sqrt(3.0) * (config.ft_noise_force + config.ft_noise_torque / config.lam)
    return max(gentle.min_threshold, gentle.noise_sigmas * spread)


def wrench_threshold(resistances: Sequence[PushResistance], config: ExecConfig,
                     gentle: GentleConfig = GentleConfig()) -> float:
    """N, the episode's threshold on eq. 11's offset: ``safety`` times the least moving force
    over ``resistances`` (every object the hand may touch), clipped to ``[noise floor,
    config.wrench_threshold]``."""
    if not resistances:
        raise ValueError("wrench_threshold needs at least one object's resistance")
    force = min(r.force for r in resistances)
    cap = float(config.wrench_threshold)
    return float(min(cap, max(noise_floor(config, gentle), gentle.safety * force)))


def max_speed(resistances: Sequence[PushResistance],
              gentle: GentleConfig = GentleConfig()) -> float | None:
    """m/s, the hand's speed limit (``ExecConfig.max_speed``): ``speed_factor`` times the least
    tip speed over ``resistances``, at least ``min_speed``; ``None`` without a factor."""
    if not resistances:
        raise ValueError("max_speed needs at least one object's resistance")
    if gentle.speed_factor is None:
        return None
    return max(gentle.min_speed, gentle.speed_factor * min(r.tip_speed for r in resistances))


def gentle_exec_config(config: ExecConfig, objects: Sequence[ObjectModel],
                       poses: Sequence[Sequence[float]], model: mujoco.MjModel,
                       gentle: GentleConfig = GentleConfig()) -> ExecConfig:
    """``config`` with the wrench threshold of :func:`wrench_threshold`, the speed limit of
    :func:`max_speed` and ``gentle.lead_in`` for ``objects`` at ``poses`` in the scene
    ``model`` (its friction between each object body's geoms and the table); a limit already
    in ``config`` is kept if lower.
    The objects' bodies are ``nbpe.scene.object_body(k)`` in order."""
    from nbpe import scene as scene_mod  # the scene package imports objects; keep it lazy

    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, scene_mod.TABLE_GEOM)
    if table < 0:
        raise ValueError(f"the model has no table geom {scene_mod.TABLE_GEOM!r}")
    res = []
    for k, (obj, pose) in enumerate(zip(objects, poses, strict=True)):
        body = model.body(scene_mod.object_body(k)).id
        geoms = np.flatnonzero(model.geom_bodyid == body)
        mu = scene_friction(model, geoms, table)
        res.append(push_resistance(obj, pose, mu, support_tolerance=gentle.support_tolerance))
    speed = max_speed(res, gentle)
    if config.max_speed is not None:
        speed = config.max_speed if speed is None else min(speed, config.max_speed)
    return dataclasses.replace(config, wrench_threshold=wrench_threshold(res, config, gentle),
                               max_speed=speed, lead_in=max(config.lead_in, gentle.lead_in))


def episode_config(config: Any, objects: Sequence[ObjectModel], scene: Any,
                   model: mujoco.MjModel) -> Any:
    """The episode's configuration (``nbpe.EpisodeConfig``) with its executor's wrench
    threshold and speed limit set from the scene's objects (:func:`gentle_exec_config` with
    ``config.gentle``) once, before the loop starts; the executor and every consumer of
    ``config.execute`` then read those values. ``config.gentle = None``: unchanged (the
    fixed ``ExecConfig.wrench_threshold``, no speed limit)."""
    if config.gentle is None:
        return config
    poses = [o.pose for o in scene.object_specs]
    execute = gentle_exec_config(config.execute, objects, poses, model, config.gentle)
    return dataclasses.replace(config, execute=execute)
