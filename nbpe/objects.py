"""Object models: watertight meshes, convex parts for physics, surface point models.

Object frame (every object, built-in or loaded): origin at the centre of the object's base (the
face it stands on), z up along the object's axis, metres, so an upright object resting on the
table (top at z = 0) has pose position z = 0. The mug's handle points along +x.

Built-in objects (:data:`BUILTIN_OBJECTS`) are unions of convex primitives; their files live in
``assets/objects/<name>/`` (``mesh.stl``, ``parts/*.stl``, ``object.json``) and are regenerated
deterministically by ``assets/objects/build_objects.py``. The convex parts MuJoCo collides with
and the mesh the surface model is sampled from are therefore the same solid.

User meshes (OBJ/STL/PLY, via trimesh) are validated on load; see :func:`load_object`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import pathlib
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from nbpe import limits

if TYPE_CHECKING:  # JAX is imported where it is used: reading a mesh does not need it
    import jax

    from nbpe.se3 import Symmetry
    from nbpe.types import SurfaceModel

log = logging.getLogger(__name__)

ASSETS = pathlib.Path(__file__).resolve().parent.parent / "assets"
OBJECTS_DIR = ASSETS / "objects"

BUILTIN_OBJECTS: tuple[str, ...] = ("mug", "bottle", "box", "bowl", "drill")
"""Names accepted by :func:`load_object` besides file paths."""

MESH_SUFFIXES: tuple[str, ...] = (".obj", ".stl", ".ply")
"""File types :func:`load_object` reads."""

DEFAULT_DENSITY = 1000.0
"""kg/m^3 used for the mass of a user mesh when none is given (water; a solid object)."""

MAX_PARTS = 16
"""Most convex parts a user mesh is decomposed into (MJX collision cost grows with it)."""


class ObjectError(limits.InputError):
    """An object name or mesh file that cannot be used; the message names it and the problem."""


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectModel:
    """A rigid object (hashed and compared by identity).

    Models returned by :func:`load_object` are cached and shared: do not mutate their meshes.

    Attributes:
      name: built-in name or the mesh file's stem.
      mesh: watertight triangle mesh, object frame, metres, outward-facing winding.
      parts: convex pieces for physics whose union is ``mesh`` (exactly for built-ins,
        approximately for a convex decomposition of a user mesh).
      mass: kg.
      part_labels: one label per part (e.g. ``"handle"``), empty strings if unknown.
      description: free text.
    """

    name: str
    mesh: trimesh.Trimesh
    parts: tuple[trimesh.Trimesh, ...]
    mass: float
    part_labels: tuple[str, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        if not self.parts:
            raise ObjectError(f"object {self.name!r}: no convex parts")
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ObjectError(f"object {self.name!r}: mass must be positive, got {self.mass}")
        labels = self.part_labels or ("",) * len(self.parts)
        if len(labels) != len(self.parts):
            raise ObjectError(f"object {self.name!r}: {len(labels)} part labels for "
                              f"{len(self.parts)} parts")
        object.__setattr__(self, "part_labels", tuple(labels))


def load_object(name_or_path: str | os.PathLike, *, mass: float | None = None,
                scale: float = 1.0, repair: bool = False) -> ObjectModel:
    """Load a built-in object by name or a user mesh file.

    Args:
      name_or_path: one of :data:`BUILTIN_OBJECTS`, or a path to an OBJ/STL/PLY mesh already in
        the object-frame convention of this module, in metres (use ``scale`` for other units).
        A built-in name wins over a file of that name in the working directory (``./mug``).
      mass: kg. Default: the built-in's mass times ``scale**3``; for a user mesh
        :data:`DEFAULT_DENSITY` times its volume.
      scale: uniform scale factor applied to the mesh and the parts (> 0).
      repair: for a user mesh that is not watertight, try ``trimesh.repair.fill_holes`` and
        accept the result only if it is then watertight (logged as a warning). Off by default:
        a mesh with holes is an error. Independently of this flag, a watertight mesh whose
        faces are inside-out or inconsistently wound is re-oriented (this changes no geometry).

    User meshes are checked for: missing or unreadable file, no faces, more than
    :data:`nbpe.limits.MAX_MESH_FACES`, non-finite vertices, not watertight, no enclosed
    volume. A convex mesh is its own single part; otherwise it is
    decomposed with CoACD into at most :data:`MAX_PARTS` convex hulls, falling back to the
    single convex hull (with a logged warning) if CoACD fails.

    Returns:
      The model (cached: equal arguments and an unchanged file give the same object).
    Raises:
      ObjectError: naming the file or name and what is wrong with it.
    """
    scale = float(scale)
    if not (np.isfinite(scale) and scale > 0):
        raise ObjectError(f"object scale must be a positive finite number, got {scale}")
    if mass is not None:
        mass = float(mass)
        if not (np.isfinite(mass) and mass > 0):
            raise ObjectError(f"object mass must be a positive finite number (kg), got {mass}")
    key = str(name_or_path)
    if key in BUILTIN_OBJECTS:
        return _load_builtin(key, mass, scale)
    path = pathlib.Path(name_or_path).expanduser()
    if not path.is_file():
        if path.suffix == "" and os.sep not in key:
            raise ObjectError(f"object {key!r}: not a built-in object "
                              f"({', '.join(BUILTIN_OBJECTS)}) and no such file")
        raise ObjectError(f"object mesh {str(path)!r}: file not found")
    path = path.resolve()
    stat = path.stat()
    return _load_file(str(path), stat.st_mtime_ns, stat.st_size, mass, scale, repair)


@functools.lru_cache(maxsize=32)
def _load_builtin(name: str, mass: float | None, scale: float) -> ObjectModel:
    folder = OBJECTS_DIR / name
    try:
        meta = json.loads((folder / "object.json").read_text())
        mesh = _read_stl(folder / meta["mesh"])
        parts = tuple(_read_stl(folder / p["file"]) for p in meta["parts"])
    except (OSError, KeyError, ValueError) as exc:
        raise ObjectError(f"built-in object {name!r}: assets in {folder} are missing or broken "
                          f"({exc}); rerun assets/objects/build_objects.py") from exc
    if scale != 1.0:
        for m in (mesh, *parts):
            m.apply_scale(scale)
    return ObjectModel(
        name=name, mesh=mesh, parts=parts,
        mass=mass if mass is not None else float(meta["mass"]) * scale**3,
        part_labels=tuple(p.get("label", "") for p in meta["parts"]),
        description=meta.get("description", ""),
    )


def _read_stl(path: pathlib.Path) -> trimesh.Trimesh:
    mesh = trimesh.load(path, file_type="stl", force="mesh")
    if not mesh.is_watertight:
        raise ValueError(f"{path.name} is not watertight")
    return mesh


@functools.lru_cache(maxsize=16)
def _load_file(path: str, mtime_ns: int, size: int, mass: float | None, scale: float,
               repair: bool) -> ObjectModel:
    del mtime_ns, size  # only part of the cache key: a changed file is reloaded
    mesh = _read_mesh(pathlib.Path(path), repair)
    if scale != 1.0:
        mesh.apply_scale(scale)
    parts = _convex_parts(mesh, path)
    return ObjectModel(
        name=pathlib.Path(path).stem, mesh=mesh, parts=parts,
        mass=mass if mass is not None else DEFAULT_DENSITY * float(mesh.volume),
        description=f"loaded from {path}",
    )


def _read_mesh(path: pathlib.Path, repair: bool) -> trimesh.Trimesh:
    """Read and validate a user mesh; see :func:`load_object` for the checks."""
    where = f"object mesh {str(path)!r}"
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ObjectError(f"{where}: unsupported file type {suffix!r} "
                          f"(use one of {', '.join(MESH_SUFFIXES)})")
    if path.stat().st_size == 0:
        raise ObjectError(f"{where}: file is empty")
    try:
        # process=False: trimesh would otherwise silently drop non-finite vertices.
        loaded = trimesh.load(path, file_type=suffix[1:], force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 - any parser failure means "unreadable"
        raise ObjectError(f"{where}: cannot read as {suffix[1:].upper()} ({exc})") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ObjectError(f"{where}: contains no triangles")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces)
    if len(faces) > limits.MAX_MESH_FACES:
        raise ObjectError(f"{where}: {len(faces)} triangles, more than the "
                          f"{limits.MAX_MESH_FACES} accepted (its convex decomposition would "
                          "take very long); decimate it first (e.g. quadric edge collapse)")
    if not np.all(np.isfinite(vertices)):
        bad = int(np.sum(~np.all(np.isfinite(vertices), axis=1)))
        raise ObjectError(f"{where}: {bad} vertices are not finite (NaN or inf)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ObjectError(f"{where}: face indices out of range")
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise ObjectError(f"{where}: all triangles are degenerate")
    if not mesh.is_watertight:
        open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
        if not repair:
            raise ObjectError(f"{where}: mesh is not watertight ({open_edges} open edges); "
                              "fix the mesh, or try filling its holes with nbpe run --repair "
                              "(scene key repair = true, load_object(..., repair=True))")
        trimesh.repair.fill_holes(mesh)
        if not mesh.is_watertight:
            raise ObjectError(f"{where}: mesh is not watertight ({open_edges} open edges) and "
                              "trimesh.repair.fill_holes could not close it")
        log.warning("%s: filled holes (%d open edges) to make the mesh watertight", where,
                    open_edges)
    if not mesh.is_winding_consistent or mesh.volume < 0:
        trimesh.repair.fix_normals(mesh)
        log.info("%s: re-oriented faces outwards", where)
    if not mesh.volume > 1e-12:
        raise ObjectError(f"{where}: mesh encloses no volume ({mesh.volume:.3g} m^3)")
    return mesh


def _convex_parts(mesh: trimesh.Trimesh, where: str) -> tuple[trimesh.Trimesh, ...]:
    """Convex pieces of a watertight mesh: itself if convex, else a CoACD decomposition."""
    if mesh.is_convex:
        return (mesh.copy(),)
    if len(mesh.faces) > limits.SLOW_MESH_FACES:
        log.warning("object mesh %r: decomposing %d triangles into convex parts (CoACD); this "
                    "can take minutes (a decimated mesh loads faster)", where, len(mesh.faces))
    try:
        import coacd

        coacd.set_log_level("error")
        pieces = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces),
                                 max_convex_hull=MAX_PARTS, seed=0)
        parts = tuple(trimesh.convex.convex_hull(np.asarray(v)) for v, _ in pieces)
        if not parts or not all(p.volume > 0 for p in parts):
            raise RuntimeError("empty or degenerate pieces")
        return parts[:MAX_PARTS]
    except Exception as exc:  # noqa: BLE001 - any decomposition failure falls back
        log.warning("object mesh %r: convex decomposition failed (%s); using its convex hull "
                    "for physics", where, exc)
        return (mesh.convex_hull,)


def sample_surface(obj: ObjectModel, n_points: int = 500, *, key: jax.Array | None = None,
                   seed: int = 0) -> SurfaceModel:
    """Points sampled uniformly by area on the object's surface, with outward face normals.

    Args:
      obj: the object.
      n_points: P, number of points (the paper uses 500).
      key: optional PRNG key; if given it determines the sample (``seed`` is ignored).
      seed: integer seed used when ``key`` is None.
    Returns:
      ``SurfaceModel`` with ``points [P, 3]`` (m, object frame) and ``normals [P, 3]`` (unit,
      outward), float32. The same key/seed gives the same points.
    """
    import jax
    import jax.numpy as jnp

    from nbpe.types import SurfaceModel

    n = int(n_points)
    if n < 1:
        raise ValueError(f"sample_surface: n_points must be >= 1, got {n_points}")
    if key is not None:
        seed = int(jax.random.randint(key, (), 0, np.iinfo(np.int32).max))
    points, face = trimesh.sample.sample_surface(obj.mesh, n, seed=int(seed))
    normals = obj.mesh.face_normals[face]
    return SurfaceModel(points=jnp.asarray(points, jnp.float32),
                        normals=jnp.asarray(normals, jnp.float32))


def scale_surface(surface: SurfaceModel, factor: float = 0.95, *,
                  center: jax.Array | None = None) -> SurfaceModel:
    """The collision model of paper §IV: the surface points scaled towards a centre.

    Shrinking the model (95% in the paper) keeps hypotheses close to the visible surface from
    being rejected by free cells that only graze it.

    Args:
      surface: ``points [P, 3]``, ``normals [P, 3]``, object frame.
      factor: scale factor (> 0; < 1 shrinks).
      center: ``[3]`` centre of the scaling (object frame, m). Default: on the object's axis
        (the object-frame z axis through the base centre) at mid-height of the points,
        ``(0, 0, (z_min + z_max) / 2)``, so a rotationally symmetric wall shrinks evenly.
    Returns:
      ``SurfaceModel`` with ``points = center + factor * (points - center)`` and the same
      normals (a uniform scaling does not change them).
    """
    import jax.numpy as jnp

    from nbpe.types import SurfaceModel

    if isinstance(factor, int | float) and not factor > 0:
        raise ValueError(f"scale_surface: factor must be positive, got {factor}")
    pts = surface.points
    if center is None:
        z = pts[:, 2]
        center = jnp.stack([0.0, 0.0, 0.5 * (z.min() + z.max())]).astype(pts.dtype)
    center = jnp.asarray(center, pts.dtype)
    return SurfaceModel(points=center + factor * (pts - center), normals=surface.normals)


def object_extent(obj: ObjectModel) -> float:
    """Radius (m) of the smallest sphere enclosing the object (a characteristic size)."""
    _, radius = trimesh.nsphere.minimum_nsphere(obj.mesh.convex_hull.vertices)
    return float(radius)


SYMMETRY_REL_TOL = 0.01
"""Default :func:`symmetries` tolerance: this fraction of :func:`object_extent` (the enclosing
sphere's radius), e.g. 0.9 mm for the built-in box."""

SYMMETRY_FEATURE_FACTOR = 5.0
"""A candidate symmetry is also refused if any surface sample lands farther than this many
tolerances from the surface (4.5 mm for the built-in box). The mean distance alone passes a
small feature: a 2 x 1.6 x 1.6 cm knob on a 7 x 10 cm cylinder is 3 % of its surface, and
the cylinder flipped or turned by 45 deg lands its samples 0.4-0.6 mm from the surface on
average (under a 0.6 mm tolerance), while the knob's own samples land 1-2 cm off."""

# Angles (rad) a body of revolution must map onto itself under: unrelated to each other and to
# the n-fold rotations, so a prism with a few sides (or a mesh with few facets) fails some.
_REVOLUTION_ANGLES = (0.37, 1.18, 2.29, 3.03, 4.41)
_N_FOLD = (2, 3, 4, 5, 6, 8)  # n-fold rotations tried about each candidate axis
_N_SAMPLES = 1000  # surface points per distance check (a 100-point pre-check rejects first)


def symmetries(obj: ObjectModel, *, tol: float | None = None) -> Symmetry:
    """The object's proper rotational symmetries, found numerically on its mesh (cached).

    Symmetries are rotations about the mesh's volume centroid, not about the object-frame
    origin: the origin is the centre of the base, which e.g. a box flipped upside down does not
    keep in place, while every rigid symmetry of a solid fixes its centroid. The pose error
    modulo a symmetry ``g`` compares ``T_true ∘ g`` with ``T_est``; ``g``'s rotation is all
    :func:`nbpe.se3.rotation_error_sym` needs, and :func:`nbpe.se3.pose_error_sym` measures
    position at the centroid (``Symmetry.center``), where it does not depend on ``g``.

    Candidates (object frame, about the centroid): the 24 rotations mapping the principal axes
    of inertia onto +-axes, the same 24 for the object-frame axes (the principal axes are
    arbitrary when moments coincide, e.g. a cube), and 2-, 3-, 4-, 5-, 6- and 8-fold rotations
    about each of those axes. A candidate ``S`` is accepted if the mean distance from the
    surface samples moved by ``S`` (and by ``S^-1``) to the mesh surface is below ``tol`` and
    none of them lands farther than :data:`SYMMETRY_FEATURE_FACTOR` ``* tol`` from it (so a
    small feature, such as a knob on a cylinder, breaks the symmetries it breaks).
    The object is a body of revolution about axis ``u`` (a candidate axis) if rotations by five
    unrelated angles about ``u`` all pass the same test.

    Args:
      obj: the object.
      tol: m; default :data:`SYMMETRY_REL_TOL` times :func:`object_extent`.
    Returns:
      :class:`nbpe.se3.Symmetry` (identity first). Built-ins: box 4 (identity and the three
      180-degree flips), bottle and bowl continuous about z, mug and drill only the identity.
    """
    if tol is None:
        tol = SYMMETRY_REL_TOL * object_extent(obj)
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"symmetries: tol must be a positive distance (m), got {tol}")
    return _symmetries(obj, tol)


@functools.lru_cache(maxsize=64)
def _symmetries(obj: ObjectModel, tol: float) -> Symmetry:
    from scipy.spatial.transform import Rotation

    from nbpe.se3 import Symmetry

    mesh = obj.mesh
    center = np.asarray(mesh.center_mass, np.float64)
    pts, _ = trimesh.sample.sample_surface(mesh, _N_SAMPLES, seed=0)
    pts = np.asarray(pts, np.float64) - center

    def residual(rot: Rotation) -> float:
        """Mean distance (m) of the samples moved by rot and by rot^-1 to the surface; ``inf``
        where one sample lands farther than ``SYMMETRY_FEATURE_FACTOR * tol`` (a feature the
        rotation does not keep, however small its share of the surface)."""
        worst = 0.0
        for r in (rot, rot.inv()):
            for n in (100, _N_SAMPLES):  # cheap rejection of the many non-symmetries first
                _, d, _ = trimesh.proximity.closest_point(mesh, r.apply(pts[:n]) + center)
                mean = float(np.mean(d))
                if mean > (3.0 * tol if n < _N_SAMPLES else tol):
                    return mean
                if float(np.max(d)) > SYMMETRY_FEATURE_FACTOR * tol:
                    return float("inf")
            worst = max(worst, mean)
        return worst

    # Candidate axes: object frame, then principal axes of inertia (right-handed frames).
    principal = np.array(mesh.principal_inertia_vectors, np.float64)  # rows (a copy)
    if np.linalg.det(principal) < 0:
        principal[2] *= -1
    frames = (np.eye(3), principal.T)  # columns are the axes
    axes = _unique_axes(np.concatenate([f.T for f in frames]))

    signed_perms = [m for m in _signed_permutations() if np.linalg.det(m) > 0]  # 24
    cands = [f @ m @ f.T for f in frames for m in signed_perms]
    for u in axes:
        for n in _N_FOLD:
            cands += list(Rotation.from_rotvec(np.outer(np.arange(1, n) * 2 * np.pi / n, u))
                          .as_matrix())
    quats = _unique_quats(Rotation.from_matrix(np.stack(cands)))

    axis = None
    for u in axes:
        if all(residual(Rotation.from_rotvec(a * u)) < tol for a in _REVOLUTION_ANGLES):
            axis = u / np.linalg.norm(u)
            break

    keep, res = [], []
    for q in quats:
        r = Rotation.from_quat(q[[1, 2, 3, 0]])
        if axis is not None:
            # Modulo the revolution only the image of the axis matters: identity or a flip.
            image = r.apply(axis)
            if any(np.dot(image, Rotation.from_quat(k[[1, 2, 3, 0]]).apply(axis)) > 0.999
                   for k in keep):
                continue
        e = residual(r)
        if e < tol:
            keep.append(q)
            res.append(e)
    return Symmetry(quats=np.stack(keep), axis=axis, center=center, tol=tol,
                    residuals=np.asarray(res))


def _signed_permutations() -> list[np.ndarray]:
    """The 48 signed 3x3 permutation matrices."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            out.append(m)
    return out


def _unique_axes(vectors: np.ndarray) -> list[np.ndarray]:
    """Unit vectors with duplicates (up to sign, within 0.1 degree) removed, order kept."""
    out: list[np.ndarray] = []
    for v in vectors:
        v = v / np.linalg.norm(v)
        if all(abs(np.dot(v, w)) < np.cos(np.radians(0.1)) for w in out):
            out.append(v)
    return out


def _unique_quats(rots) -> list[np.ndarray]:
    """wxyz quaternions (w >= 0) of the rotations, duplicates removed, identity first."""
    q = np.asarray(rots.as_quat())[:, [3, 0, 1, 2]]
    q = np.where(q[:, :1] < 0, -q, q)
    out: list[np.ndarray] = [np.array([1.0, 0.0, 0.0, 0.0])]
    for v in q:
        if all(abs(np.dot(v, w)) < 1.0 - 1e-9 for w in out):
            out.append(v)
    return out
