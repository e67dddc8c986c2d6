"""The object's signed distance field and the cell-free stop it gives: the first waypoint at
which a robot sphere reaches the object's surface at each pose hypothesis.

**Why.** The planner's fast model (``nbpe.gain``) tests 5 mm cell centres, swept by spheres
inscribed in the hand, against a hypothesis' model points. Against physics' stops that model
agrees within +-1 waypoint on about 87 % of (action, hypothesis) pairs (held-out mug problem,
``experiments/results/stopmodel/README.md``). Measured there, the rest is (1) the cells and the
inscribed spheres, which see a touch late, and (2) the links of the arm nearest the wrist
(``RobotGeometry.from_mjmodel(arm_links=...)``), which touch an object the hand reaches around
and which the hand-only model cannot see. This module removes (1): the object's signed distance
is read at every sphere centre moved into each hypothesis' frame, so the test is a sphere
against the object's surface, with no cells and no model points.

**The field** (:class:`ObjectSDF`, :func:`object_sdf`): signed distances (m, negative inside)
on a regular grid of nodes in the object frame, spacing ``cell``, over the object's bounds
grown by ``pad``. The geometry is the union of the object's convex parts, the shapes physics
collides with (for built-ins exactly the mesh). Inside-ness is exact (a node inside any part's
half-spaces); the distance to the union's boundary is the distance to the nearest of dense
samples on the parts' faces that lie on that boundary (no sample inside another part), so it
overestimates by at most about half the sample spacing. Read by trilinear interpolation; a point
outside the grid gets the value at the nearest grid point plus its distance to the grid (exact
where the nearest surface point lies along the grid's normal, an overestimate elsewhere).

**The stop** (:func:`first_touch`): for one action's sweep (``centers [T, S, 3]``, ``radii
[S]``, 0 = inactive) and ``H`` poses, the first waypoint ``t`` with
``min_s sdf(R_h^T (c_ts - p_h)) - r_s - margin < 0`` (``T``: never). Cost ``H T S`` field
reads (8 gathers each) per action.

**In the planner** (:class:`SdfPlanning`, ``EpisodeConfig.sdf_planning``): the fields score
every candidate (cheap: a raster per action, a gather per model point); the best
``candidates`` of them are scored again with each hypothesis' stop from :func:`first_touch`,
in a sphere model that covers the hand and the arm's links nearest the wrist, and the best of
those is executed. On a CPU the dense test of every candidate would cost about ``A H T S =
512 x 256 x 32 x 542`` field reads per step, a minute; the re-scoring of 32 costs a few seconds.

Shapes: ``T`` waypoints, ``S`` robot spheres, ``H`` poses (position + wxyz quaternion, world).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from scipy.spatial import ConvexHull, cKDTree

from nbpe import se3
from nbpe.objects import ObjectModel
from nbpe.robot import RobotGeometry, SweepModel, SynergyParams
from nbpe.types import Actions, pytree_dataclass

Array = jax.Array

__all__ = ["ObjectSDF", "SdfPlanning", "first_touch", "object_sdf", "signed_distance",
           "sweep_first_touch"]


@pytree_dataclass
class ObjectSDF:
    """Signed distance (m, negative inside) of an object on grid nodes in its frame.

    Attributes:
      values: ``[nx, ny, nz]`` float32 distances at the nodes ``origin + cell * (i, j, k)``.
      origin: ``[3]`` float32, the object-frame position of node ``(0, 0, 0)`` (m).
      cell: ``[]`` float32 node spacing (m).
    """

    values: Array
    origin: Array
    cell: Array

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(nx, ny, nz)`` nodes."""
        nx, ny, nz = (int(v) for v in self.values.shape)
        return nx, ny, nz


def _inside_parts(planes: list[np.ndarray], x: np.ndarray, tol: float,
                  skip: int = -1) -> np.ndarray:
    """``[N]`` bool: ``x [N, 3]`` within ``tol`` (m) of inside some convex part (not ``skip``),
    each part given by its hull's planes ``[F, 4]`` (``n . x + d <= 0`` inside)."""
    out = np.zeros(len(x), bool)
    for k, eq in enumerate(planes):
        if k == skip:
            continue
        for lo in range(0, len(x), 65536):
            chunk = x[lo:lo + 65536]
            out[lo:lo + 65536] |= np.all(chunk @ eq[:, :3].T + eq[:, 3] <= tol, axis=1)
    return out


def object_sdf(obj: ObjectModel, *, cell: float = 0.0015, pad: float = 0.03,
               sample_spacing: float = 4e-4, seed: int = 0) -> ObjectSDF:
    """The signed distance field of ``obj``'s convex parts' union (module docstring).

    Args:
      obj: the object (its ``parts`` are the geometry).
      cell: node spacing (m), in ``[0.5 mm, 1 cm]``. The trilinear read is exact on flat faces
        and rounds edges and corners by about a cell.
      pad: how far (m) the grid reaches beyond the object's bounds; at least the largest robot
        sphere radius plus margin keeps every read that can touch inside the grid.
      sample_spacing: spacing (m) of the surface samples the distance is measured to.
      seed: the samples' seed (the field is deterministic given it).
    Returns:
      :class:`ObjectSDF`.
    """
    if not 5e-4 <= cell <= 0.01:
        raise ValueError(f"cell must lie in [0.0005, 0.01] m, got {cell}")
    if not 0 <= pad <= 0.2:
        raise ValueError(f"pad must lie in [0, 0.2] m, got {pad}")
    if not 5e-5 <= sample_spacing <= cell:
        raise ValueError(f"sample_spacing must lie in [5e-5, cell] m, got {sample_spacing}")
    parts = tuple(obj.parts)
    planes = [ConvexHull(np.asarray(p.vertices, np.float64)).equations for p in parts]
    rng = np.random.default_rng(seed)
    samples = []
    for k, part in enumerate(parts):
        n = max(64, int(np.ceil(part.area / sample_spacing**2)))
        pts, _ = trimesh.sample.sample_surface(part, n, seed=int(rng.integers(2**31)))
        keep = ~_inside_parts(planes, pts, 1e-6, skip=k)  # off every other part: the boundary
        samples.append(pts[keep])
    surface = np.concatenate(samples)
    lo = np.min([p.bounds[0] for p in parts], axis=0) - pad
    hi = np.max([p.bounds[1] for p in parts], axis=0) + pad
    shape = np.ceil((hi - lo) / cell).astype(int) + 1
    axes = [lo[k] + cell * np.arange(shape[k]) for k in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist, _ = cKDTree(surface).query(nodes, workers=-1)
    inside = _inside_parts(planes, nodes, 0.0)
    values = np.where(inside, -dist, dist).reshape(tuple(shape))
    return ObjectSDF(values=jnp.asarray(values, jnp.float32), origin=jnp.asarray(lo, jnp.float32),
                     cell=jnp.asarray(cell, jnp.float32))


def signed_distance(sdf: ObjectSDF, x: Array) -> Array:
    """Signed distance (m) at object-frame points ``x [..., 3]`` -> ``[...]``: trilinear inside
    the grid, the nearest grid point's value plus the distance to the grid outside it."""
    shape = jnp.asarray(sdf.shape, jnp.float32)
    u = (jnp.asarray(x, jnp.float32) - sdf.origin) / sdf.cell
    uc = jnp.clip(u, 0.0, shape - 1.0)
    outside = jnp.linalg.norm(u - uc, axis=-1) * sdf.cell
    i0 = jnp.minimum(jnp.floor(uc), shape - 2.0)
    f = uc - i0
    i0 = i0.astype(jnp.int32)
    flat = sdf.values.reshape(-1)
    ny, nz = sdf.shape[1], sdf.shape[2]
    base = (i0[..., 0] * ny + i0[..., 1]) * nz + i0[..., 2]
    out = jnp.zeros(u.shape[:-1], jnp.float32)
    for dx in (0, 1):
        wx = f[..., 0] if dx else 1.0 - f[..., 0]
        for dy in (0, 1):
            wy = f[..., 1] if dy else 1.0 - f[..., 1]
            for dz in (0, 1):
                wz = f[..., 2] if dz else 1.0 - f[..., 2]
                out = out + wx * wy * wz * flat[base + (dx * ny + dy) * nz + dz]
    return out + outside


def first_touch(sdf: ObjectSDF, centers: Array, radii: Array, poses: Array,
                margin: float | Array = 0.0) -> Array:
    """``[H]`` int32: the first waypoint at which a sphere (grown by ``margin``, m) reaches the
    object at each pose; ``T`` where none does.

    Args:
      sdf: the object's field (:func:`object_sdf`).
      centers: ``[T, S, 3]`` world sphere centres of one action (``nbpe.types.Sweep.centers``).
      radii: ``[S]`` radii (m); spheres with radius <= 0 are inactive.
      poses: ``[H, 7]`` object poses (position + wxyz quaternion, world).
      margin: added to every active radius (m; may be negative).
    """
    centers = jnp.asarray(centers, jnp.float32)
    radii = jnp.asarray(radii, jnp.float32)
    poses = jnp.asarray(poses, jnp.float32)
    t_n = centers.shape[0]
    active = radii > 0

    def one(pose: Array) -> Array:
        inv = se3.quat_conj(pose[3:])
        local = se3.quat_rotate(inv, centers - pose[:3])  # [T, S, 3]
        gap = signed_distance(sdf, local) - radii - margin
        hit = jnp.any((gap < 0) & active, axis=-1)  # [T]
        return jnp.where(jnp.any(hit), jnp.argmax(hit), t_n).astype(jnp.int32)

    return jax.vmap(one)(poses)


@jax.jit
def sweep_first_touch(sdf: ObjectSDF, geom: RobotGeometry, params: SynergyParams,
                      actions: Actions, poses: Array, margin: float | Array = 0.0) -> Array:
    """``[A, H]`` int32 :func:`first_touch` of each action's sweep in ``geom``'s spheres, every
    sphere rigid (``nbpe.robot.SweepModel(rigid_hand=True)``: a touch anywhere stops), at each
    of ``poses [H, 7]``. A sequential map over the ``A`` actions, so memory holds one action's
    ``[H, T, S]`` reads at a time."""
    model = SweepModel(rigid_hand=True)

    def one(action: Actions) -> Array:
        sw = model(geom, params, action)
        return first_touch(sdf, sw.centers, sw.radii, poses, margin)

    return jax.lax.map(one, actions)


@dataclasses.dataclass(frozen=True)
class SdfPlanning:
    """Re-score the fields' best candidates with the cell-free stop (module docstring).

    Attributes:
      candidates: how many of the fields' best valid candidates are scored again (static: the
        re-scoring compiles once for this many).
      margin: added to every sphere radius of the stop model (m; negative: the covering
        spheres exceed the robot's geoms by up to a few mm).
      sphere_cover, sphere_spacing, arm_links: the stop model's spheres
        (``nbpe.robot.RobotGeometry.from_mjmodel``).
      cell: the object field's node spacing (m, :func:`object_sdf`).

    Why these defaults: covering spheres 0.75 apart, shrunk 1 mm, follow physics' stop more
    closely than inscribed or sparser ones (chosen on the mug problem of session 14); the
    arm's links above the wrist's force sensor are in the model because the hand reaching
    around an object meets it with the wrist first; the third link brought the light
    bottle's spring pairs within a waypoint once physics ran the loop's own thresholds
    (``nbpe.gentle``), which stop at the first contact. Agreement with physics per problem
    and primitive: ``experiments/results/stopmodel/README.md`` (sessions 16 and 28-29).
    """

    candidates: int = 32
    margin: float = -0.001
    sphere_cover: str = "covering"
    sphere_spacing: float = 0.75
    arm_links: int = 3
    cell: float = 0.0025

    def __post_init__(self) -> None:
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or \
                self.candidates < 1:
            raise ValueError(f"SdfPlanning.candidates must be an int >= 1, got "
                             f"{self.candidates!r}")
        if not -0.005 <= self.margin <= 0.01:
            raise ValueError(f"SdfPlanning.margin must lie in [-0.005, 0.01] m, got "
                             f"{self.margin}")
        if not 5e-4 <= self.cell <= 0.01:
            raise ValueError(f"SdfPlanning.cell must lie in [0.0005, 0.01] m, got {self.cell}")
