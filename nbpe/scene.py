"""Scene description (file format, defaults) and its MuJoCo model (table, object, camera).

World frame: z up, the table's top surface at z = 0 (the table is a box below it). Object
frame: see :mod:`nbpe.objects` (origin at the centre of the base, z up); an upright object
standing on the table has pose position z = 0.

Scene file (TOML or JSON). Every key is optional; omitted keys take the defaults shown, which
are :func:`default_scene` (the paper's case: the mug upright on the table, seen from -x by a
Kinect-like camera 0.7 m away looking down about 30 degrees, so that its handle, along +x,
hides behind the body)::

    object = "mug"              # built-in name (nbpe.objects.BUILTIN_OBJECTS) or mesh path;
                                # a relative path is relative to the scene file
    mass = 0.35                 # kg; omit for the object's default mass
    scale = 1.0                 # uniform scale of the mesh
    repair = false              # try to fill the holes of a mesh that is not watertight
    object_pose = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]   # true pose: x y z (m), qw qx qy qz
    robot_base = [0.0, -0.55, 0.0, 1.0, 0.0, 0.0, 0.0]  # pose of the arm's base, world frame
    grid_lower = [-0.15, -0.15, -0.02]  # occupancy grid box (m), world frame
    grid_upper = [0.15, 0.15, 0.18]
    grid_cell = 0.005           # cubic cell edge (m)
    seed = 0                    # episode seed

    [table]
    half_extents = [0.5, 0.5]   # m, in x and y; the top is at z = 0
    thickness = 0.05            # m

    [camera]
    position = [-0.6, 0.0, 0.4] # optical centre (m), world frame
    look_at = [0.0, 0.0, 0.05]  # point on the optical axis (m)
    up = [0.0, 0.0, 1.0]        # world direction that appears up in the image
    width = 640                 # full sensor resolution (px), Kinect v1
    height = 480
    fx = 525.0                  # focal lengths and principal point at full resolution (px)
    fy = 525.0
    cx = 319.5
    cy = 239.5
    downsample = 2              # integer; 2 renders 320 x 240
    noise = true                # Kinect noise model of nbpe.sensing.kinect_noise
    dropout = 0.01              # probability that a pixel returns nothing
    grazing_deg = 80.0          # no return where the incidence angle exceeds this (degrees)
    quantize = false            # Kinect disparity quantisation
    max_range = 4.0             # m; farther surfaces return nothing

Several objects: instead of ``object`` / ``mass`` / ``scale`` / ``object_pose``, list them as
an array of tables (at least one; every key but ``object`` optional)::

    [[objects]]
    object = "mug"              # built-in name or mesh path, as above
    name = "mug"                # label, unique in the scene (default: the built-in name or the
                                # mesh file's stem, numbered "_2", "_3" ... when repeated)
    mass = 0.35                 # kg; omit for the object's default mass
    scale = 1.0
    pose = [0.0, 0.08, 0.0, 1.0, 0.0, 0.0, 0.0]

    [[objects]]
    object = "box"
    pose = [0.0, -0.08, 0.0, 1.0, 0.0, 0.0, 0.0]

The first object is "the object" of the single-object code paths (``Scene.object``,
``Scene.object_pose`` ... mirror it, and its MuJoCo body keeps the name ``"object"``). A scene
with several objects is also checked for objects whose convex parts interpenetrate at their
true poses (more than ``OVERLAP_TOLERANCE``, MuJoCo's collision detection) and for objects
whose position lies outside the grid box.

Quaternions must be unit length to within 1e-3 (they are then normalised). A key that is not
in the schema, a value of the wrong type, a non-unit quaternion, an empty grid box, a missing
mesh file, both object forms at once, duplicate object names and overlapping objects raise
:class:`SceneError` naming the key, file or objects, as do values outside the ranges of
:mod:`nbpe.limits`: ``seed`` in ``[0, SEED_MAX]``, ``grid_cell`` in ``GRID_CELL_RANGE`` with at
most ``MAX_CELLS_PER_AXIS`` cells along an axis and ``MAX_GRID_CELLS`` in all, camera ``width``
and ``height`` at most ``MAX_IMAGE_SIDE``. Whether the scene is physically plausible (the
object's size, resting on the table, inside the view and the grid, its mass) needs the meshes
and is checked by :func:`nbpe.preflight.check_scene`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import pathlib
import tomllib
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from nbpe import limits
from nbpe.objects import BUILTIN_OBJECTS, ObjectError, ObjectModel, load_object

if TYPE_CHECKING:
    from nbpe.occupancy import GridSpec

Pose = tuple[float, float, float, float, float, float, float]
Vec3 = tuple[float, float, float]

OBJECT_BODY = "object"
"""Name of the object's free body in the MuJoCo model."""
OBJECT_JOINT = "object_free"
"""Name of the object's free joint."""
CAMERA_NAME = "depth_camera"
"""Name of the depth camera in the MuJoCo model."""
TABLE_GEOM = "table"
"""Name of the table's box geom (group 0)."""
OBJECT_GROUP = 1
"""Geom group of the object's convex parts (the table is group 0; the robot uses 2-3)."""
OVERLAP_TOLERANCE = 1e-3
"""Largest interpenetration (m) of two objects' convex parts that a scene accepts."""


def object_body(k: int) -> str:
    """MuJoCo body name of the scene's object ``k``: ``"object"`` for the first (the
    single-object name), ``"object_<k>"`` for the others."""
    return OBJECT_BODY if k == 0 else f"{OBJECT_BODY}_{k}"


def object_joint(k: int) -> str:
    """Free-joint name of object ``k``: ``"object_free"``, then ``"object_<k>_free"``."""
    return OBJECT_JOINT if k == 0 else f"{object_body(k)}_free"


class SceneError(limits.InputError):
    """A scene description that cannot be used; the message names the key or file."""


# Field kinds drive both validation and file conversion: float, int, bool, str, optfloat,
# vecN (N floats), pose (7 floats, unit quaternion).
def _f(default: Any, kind: str) -> Any:
    return dataclasses.field(default=default, metadata={"kind": kind})


def _check(obj: Any, prefix: str) -> None:
    """Validate and normalise every field of a frozen dataclass instance in place."""
    for fld in dataclasses.fields(obj):
        value = _convert(getattr(obj, fld.name), fld.metadata["kind"], prefix + fld.name)
        object.__setattr__(obj, fld.name, value)


def _convert(value: Any, kind: str, key: str) -> Any:
    if kind == "sub":
        return value
    if kind == "optfloat":
        return None if value is None else _convert(value, "float", key)
    if kind == "optstr":
        return None if value is None else _convert(value, "str", key)
    if kind == "bool":
        if not isinstance(value, bool | np.bool_):
            raise SceneError(f"scene key {key!r}: expected true/false, got {value!r}")
        return bool(value)
    if kind == "str":
        if not isinstance(value, str | os.PathLike) or not str(value).strip():
            raise SceneError(f"scene key {key!r}: expected a non-empty string, got {value!r}")
        return str(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise SceneError(f"scene key {key!r}: expected an integer, got {value!r}")
        return int(value)
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise SceneError(f"scene key {key!r}: expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise SceneError(f"scene key {key!r}: must be finite, got {value!r}")
        return float(value)
    if kind.startswith("vec") or kind == "pose":
        n = 7 if kind == "pose" else int(kind[3:])
        if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray) \
                or len(value) != n:
            raise SceneError(f"scene key {key!r}: expected a list of {n} numbers, got {value!r}")
        vec = tuple(_convert(v, "float", f"{key}[{i}]") for i, v in enumerate(value))
        if kind == "pose":
            norm = math.sqrt(sum(q * q for q in vec[3:]))
            if abs(norm - 1.0) > 1e-3:
                raise SceneError(f"scene key {key!r}: quaternion (qw, qx, qy, qz) = {vec[3:]} "
                                 f"is not unit length (norm {norm:.6g})")
            vec = vec[:3] + tuple(q / norm for q in vec[3:])
        return vec
    raise AssertionError(kind)


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A pinhole depth camera (Kinect v1 defaults). Hashable: usable as a static argument.

    The optical frame (see ``nbpe.sensing.camera_pose``) looks along its +z with x right and
    y down in the image (OpenCV); ``up`` picks the roll. Intrinsics are at full resolution;
    ``downsample`` divides the image and the intrinsics (``nbpe.sensing.intrinsics``).

    Attributes:
      position: optical centre (m), world frame.
      look_at: a point on the optical axis (m), world frame.
      up: world direction that appears up in the image (not parallel to the view direction).
      width, height: full-resolution image size (px).
      fx, fy, cx, cy: focal lengths and principal point at full resolution (px).
      downsample: integer factor, 2 gives 320 x 240.
      noise: apply ``nbpe.sensing.kinect_noise`` in ``capture``.
      dropout: probability in [0, 1) that a pixel returns nothing (when ``noise``).
      grazing_deg: no return where the angle between ray and surface normal exceeds this
        (degrees, in (0, 90]; when ``noise``).
      quantize: Kinect disparity quantisation (when ``noise``).
      max_range: surfaces farther than this along the optical axis return nothing (m).
    """

    position: Vec3 = _f((-0.6, 0.0, 0.4), "vec3")
    look_at: Vec3 = _f((0.0, 0.0, 0.05), "vec3")
    up: Vec3 = _f((0.0, 0.0, 1.0), "vec3")
    width: int = _f(640, "int")
    height: int = _f(480, "int")
    fx: float = _f(525.0, "float")
    fy: float = _f(525.0, "float")
    cx: float = _f(319.5, "float")
    cy: float = _f(239.5, "float")
    downsample: int = _f(2, "int")
    noise: bool = _f(True, "bool")
    dropout: float = _f(0.01, "float")
    grazing_deg: float = _f(80.0, "float")
    quantize: bool = _f(False, "bool")
    max_range: float = _f(4.0, "float")

    def __post_init__(self) -> None:
        _check(self, "camera.")
        view = np.subtract(self.look_at, self.position)
        if np.linalg.norm(view) < 1e-9:
            raise SceneError("scene key 'camera.look_at': equals camera.position")
        if np.linalg.norm(np.cross(view / np.linalg.norm(view), self.up)) < 1e-6 * max(
                np.linalg.norm(self.up), 1e-300):
            raise SceneError("scene key 'camera.up': zero or parallel to the view direction")
        for name in ("width", "height", "downsample"):
            if getattr(self, name) < 1:
                raise SceneError(f"scene key 'camera.{name}': must be >= 1")
        for name in ("width", "height"):
            if getattr(self, name) > limits.MAX_IMAGE_SIDE:
                raise SceneError(f"scene key 'camera.{name}': {getattr(self, name)} px is more "
                                 f"than the {limits.MAX_IMAGE_SIDE} px accepted; use a smaller "
                                 "image (or camera.downsample)")
        if self.width // self.downsample < 1 or self.height // self.downsample < 1:
            raise SceneError("scene key 'camera.downsample': larger than the image")
        for name in ("fx", "fy", "max_range"):
            if not getattr(self, name) > 0:
                raise SceneError(f"scene key 'camera.{name}': must be positive")
        if not 0.0 <= self.dropout < 1.0:
            raise SceneError("scene key 'camera.dropout': must lie in [0, 1)")
        if not 0.0 < self.grazing_deg <= 90.0:
            raise SceneError("scene key 'camera.grazing_deg': must lie in (0, 90]")

    @property
    def image_shape(self) -> tuple[int, int]:
        """``(h, w)`` of the rendered (downsampled) image."""
        return self.height // self.downsample, self.width // self.downsample


@dataclasses.dataclass(frozen=True)
class TableSpec:
    """The table: a box whose top face is the plane z = 0, centred on the world origin.

    Attributes:
      half_extents: half sizes in x and y (m).
      thickness: box height (m); the box spans ``[-thickness, 0]`` in z.
    """

    half_extents: tuple[float, float] = _f((0.5, 0.5), "vec2")
    thickness: float = _f(0.05, "float")

    def __post_init__(self) -> None:
        _check(self, "table.")
        if not (min(self.half_extents) > 0 and self.thickness > 0):
            raise SceneError("scene key 'table': half_extents and thickness must be positive")


def _default_name(obj: str) -> str:
    return obj if obj in BUILTIN_OBJECTS else pathlib.Path(obj).stem


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One object of a scene (an entry of the ``[[objects]]`` list).

    Attributes:
      object: built-in object name or mesh path.
      name: label, unique in the scene; None: filled in by :class:`Scene` (the built-in name or
        the mesh's stem, numbered when repeated).
      mass: mass (kg); None for the object's default.
      scale: uniform mesh scale.
      pose: true pose ``(x, y, z, qw, qx, qy, qz)`` (m, unit quaternion).
      repair: try to fill the holes of a mesh that is not watertight (``load_object``).
    """

    object: str = _f("mug", "str")
    name: str | None = _f(None, "optstr")
    mass: float | None = _f(None, "optfloat")
    scale: float = _f(1.0, "float")
    pose: Pose = _f((0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), "pose")
    repair: bool = _f(False, "bool")

    def __post_init__(self) -> None:
        _check(self, "objects[].")
        if self.mass is not None and not self.mass > 0:
            raise SceneError(f"scene key 'objects[].mass' of {self.object!r}: must be "
                             f"positive, got {self.mass}")
        if not self.scale > 0:
            raise SceneError(f"scene key 'objects[].scale' of {self.object!r}: must be "
                             f"positive, got {self.scale}")
        if self.object not in BUILTIN_OBJECTS and not pathlib.Path(self.object).is_file():
            raise SceneError(f"scene key 'objects[].object': {self.object!r} is neither a "
                             f"built-in object ({', '.join(BUILTIN_OBJECTS)}) nor an existing "
                             "mesh file")

    def load(self) -> ObjectModel:
        """The object model (``nbpe.objects.load_object`` with mass and scale)."""
        try:
            return load_object(self.object, mass=self.mass, scale=self.scale,
                               repair=self.repair)
        except ObjectError as exc:
            raise SceneError(f"scene object {self.name or self.object!r}: {exc}") from exc


def _named(objects: Sequence[ObjectSpec]) -> tuple[ObjectSpec, ...]:
    """Fill in missing names (numbered on repeats) and refuse duplicates."""
    given = [o.name for o in objects if o.name is not None]
    dup = sorted({n for n in given if given.count(n) > 1})
    if dup:
        raise SceneError(f"scene key 'objects': duplicate object name(s) {dup}")
    taken, out = set(given), []
    for o in objects:
        if o.name is None:
            base, name, i = _default_name(o.object), _default_name(o.object), 1
            while name in taken:
                i += 1
                name = f"{base}_{i}"
            taken.add(name)
            o = dataclasses.replace(o, name=name)
        out.append(o)
    return tuple(out)


@functools.lru_cache(maxsize=32)
def _overlaps(objects: tuple[ObjectSpec, ...]) -> tuple[str, str, float] | None:
    """The most interpenetrating pair of objects at their poses, ``(name_a, name_b, depth m)``,
    if deeper than :data:`OVERLAP_TOLERANCE`; MuJoCo's collision detection of the convex
    parts (the physics geometry) in a model of the objects alone."""
    spec = mujoco.MjSpec()
    for k, o in enumerate(objects):
        _add_object(spec, o, k)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    worst: tuple[str, str, float] | None = None
    for c in data.contact[:data.ncon]:
        a, b = model.geom_bodyid[c.geom[0]] - 1, model.geom_bodyid[c.geom[1]] - 1
        depth = -float(c.dist)
        if a != b and depth > OVERLAP_TOLERANCE and (worst is None or depth > worst[2]):
            worst = (objects[min(a, b)].name, objects[max(a, b)].name, depth)
    return worst


@dataclasses.dataclass(frozen=True)
class Scene:
    """One scene: object and its true pose, table, camera, grid bounds, robot base.

    Attributes:
      object: built-in object name or mesh path.
      mass: object mass (kg); None for the object's default.
      scale: uniform mesh scale.
      repair: try to fill the holes of a mesh that is not watertight (``load_object``).
      object_pose: true pose of the object, ``(x, y, z, qw, qx, qy, qz)``.
      table: the table.
      camera: the depth camera.
      grid_lower, grid_upper: occupancy grid box (m), world frame.
      grid_cell: cell edge (m).
      robot_base: pose of the arm's base, world frame.
      seed: episode seed.
      objects: the scene's objects when there are several (``[[objects]]``); empty for the
        single-object form. When given, ``object``, ``mass``, ``scale``, ``repair`` and
        ``object_pose`` mirror its first entry (left at their defaults or equal to it).
    """

    object: str = _f("mug", "str")
    mass: float | None = _f(None, "optfloat")
    scale: float = _f(1.0, "float")
    repair: bool = _f(False, "bool")
    object_pose: Pose = _f((0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), "pose")
    table: TableSpec = _f(TableSpec(), "sub")
    camera: CameraSpec = _f(CameraSpec(), "sub")
    grid_lower: Vec3 = _f((-0.15, -0.15, -0.02), "vec3")
    grid_upper: Vec3 = _f((0.15, 0.15, 0.18), "vec3")
    grid_cell: float = _f(0.005, "float")
    robot_base: Pose = _f((0.0, -0.55, 0.0, 1.0, 0.0, 0.0, 0.0), "pose")
    seed: int = _f(0, "int")
    objects: tuple[ObjectSpec, ...] = _f((), "sub")

    def __post_init__(self) -> None:
        _check(self, "")
        self._check_objects()
        if not isinstance(self.table, TableSpec):
            raise SceneError(f"scene key 'table': expected a TableSpec, got {self.table!r}")
        if not isinstance(self.camera, CameraSpec):
            raise SceneError(f"scene key 'camera': expected a CameraSpec, got {self.camera!r}")
        if self.mass is not None and not self.mass > 0:
            raise SceneError(f"scene key 'mass': must be positive, got {self.mass}")
        if not self.scale > 0:
            raise SceneError(f"scene key 'scale': must be positive, got {self.scale}")
        if not self.grid_cell > 0:
            raise SceneError(f"scene key 'grid_cell': must be positive, got {self.grid_cell}")
        lo_cell, hi_cell = limits.GRID_CELL_RANGE
        if not lo_cell <= self.grid_cell <= hi_cell:
            raise SceneError(f"scene key 'grid_cell': {self.grid_cell} m is outside the "
                             f"accepted [{lo_cell}, {hi_cell}] m")
        if any(u <= lo for lo, u in zip(self.grid_lower, self.grid_upper, strict=True)):
            raise SceneError(f"scene keys 'grid_lower'/'grid_upper': the grid box has no cells "
                             f"(lower {self.grid_lower}, upper {self.grid_upper})")
        cells = [max(1, round((u - lo) / self.grid_cell))  # as GridSpec.from_bounds
                 for lo, u in zip(self.grid_lower, self.grid_upper, strict=True)]
        if max(cells) > limits.MAX_CELLS_PER_AXIS or math.prod(cells) > limits.MAX_GRID_CELLS:
            raise SceneError(f"scene keys 'grid_lower'/'grid_upper'/'grid_cell': {cells} cells "
                             f"(at most {limits.MAX_CELLS_PER_AXIS} per axis and "
                             f"{limits.MAX_GRID_CELLS} in all); use a larger grid_cell or a "
                             "smaller grid box")
        if not 0 <= self.seed <= limits.SEED_MAX:
            raise SceneError(f"scene key 'seed': must lie in [0, {limits.SEED_MAX}] (the PRNG "
                             f"keeps 32 bits), got {self.seed}")
        if self.object not in BUILTIN_OBJECTS and not pathlib.Path(self.object).is_file():
            raise SceneError(f"scene key 'object': {self.object!r} is neither a built-in object "
                             f"({', '.join(BUILTIN_OBJECTS)}) nor an existing mesh file")

    def _check_objects(self) -> None:
        objs = self.objects
        if isinstance(objs, ObjectSpec) or not isinstance(objs, Sequence) \
                or isinstance(objs, str):
            raise SceneError(f"scene key 'objects': expected a list of objects, got {objs!r}")
        if not objs:
            object.__setattr__(self, "objects", ())
            return
        objs = tuple(o if isinstance(o, ObjectSpec) else _object_from_dict(o, None, "scene")
                     for o in objs)
        objs = _named(objs)
        first = objs[0]
        mirror = {"object": first.object, "mass": first.mass, "scale": first.scale,
                  "repair": first.repair, "object_pose": first.pose}
        defaults = {f.name: f.default for f in dataclasses.fields(Scene)}
        for key, value in mirror.items():
            mine = getattr(self, key)
            if mine != defaults[key] and not _same(mine, value):
                raise SceneError(f"scene key {key!r}: give the objects either as "
                                 f"object/mass/scale/object_pose or as [[objects]], not both "
                                 f"({key} = {mine!r}, objects[0] has {value!r})")
            object.__setattr__(self, key, value)
        object.__setattr__(self, "objects", objs)
        if len(objs) > 1:
            lo, hi = np.asarray(self.grid_lower), np.asarray(self.grid_upper)
            for o in objs:
                p = np.asarray(o.pose[:3])
                if np.any(p < lo) or np.any(p > hi):
                    raise SceneError(f"scene object {o.name!r}: position {list(o.pose[:3])} "
                                     f"lies outside the grid box [{list(self.grid_lower)}, "
                                     f"{list(self.grid_upper)}]")
            bad = _overlaps(objs)
            if bad is not None:
                raise SceneError(f"scene objects {bad[0]!r} and {bad[1]!r} overlap by "
                                 f"{bad[2] * 1000:.1f} mm at their poses (more than "
                                 f"{OVERLAP_TOLERANCE * 1000:.1f} mm); move them apart")

    @property
    def object_specs(self) -> tuple[ObjectSpec, ...]:
        """Every object of the scene (one for the single-object form), named."""
        if self.objects:
            return self.objects
        return (ObjectSpec(object=self.object, name=_default_name(self.object), mass=self.mass,
                           scale=self.scale, pose=self.object_pose, repair=self.repair),)

    @property
    def n_objects(self) -> int:
        """Number of objects ``K``."""
        return len(self.object_specs)

    def grid(self) -> GridSpec:
        """The occupancy grid covering ``[grid_lower, grid_upper]`` with ``grid_cell`` cells."""
        from nbpe.occupancy import GridSpec

        return GridSpec.from_bounds(self.grid_lower, self.grid_upper, self.grid_cell)

    def load_object(self) -> ObjectModel:
        """The scene's object model (``nbpe.objects.load_object`` with mass and scale)."""
        try:
            return load_object(self.object, mass=self.mass, scale=self.scale,
                               repair=self.repair)
        except ObjectError as exc:
            raise SceneError(f"scene key 'object': {exc}") from exc

    def load_objects(self) -> list[ObjectModel]:
        """Every object's model, in :attr:`object_specs` order."""
        return [o.load() for o in self.object_specs]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(math.isclose(x, y, abs_tol=1e-9)
                                        for x, y in zip(a, b, strict=True))
    return a == b


def _resolve_mesh_path(kwargs: dict[str, Any], base_dir: Any) -> None:
    """A relative mesh path under key ``"object"`` is relative to the scene file's folder
    (``base_dir``); built-in names and absolute paths stay as they are. Edits ``kwargs``."""
    obj = kwargs.get("object")
    if isinstance(obj, str) and obj.strip() and obj not in BUILTIN_OBJECTS \
            and base_dir is not None:
        path = pathlib.Path(obj).expanduser()
        if not path.is_absolute():
            kwargs["object"] = str((pathlib.Path(base_dir) / path).resolve())


def _object_from_dict(data: Any, base_dir: str | os.PathLike | None, source: str) -> ObjectSpec:
    if not isinstance(data, Mapping):
        raise SceneError(f"{source}: each entry of 'objects' must be a table of keys, got "
                         f"{data!r}")
    known = {f.name for f in dataclasses.fields(ObjectSpec)}
    for key in data:
        if key not in known:
            raise SceneError(f"{source}: unknown scene key 'objects[].{key}' (known: "
                             f"{', '.join(sorted(known))})")
    kwargs = dict(data)
    _resolve_mesh_path(kwargs, base_dir)
    try:
        return ObjectSpec(**kwargs)
    except SceneError as exc:
        raise SceneError(f"{source}: {exc}") from exc


def default_scene() -> Scene:
    """The paper's case: the mug upright at the origin, handle (+x) hidden from the camera."""
    return Scene()


_SUBS = {"table": TableSpec, "camera": CameraSpec}


def scene_from_dict(data: Mapping[str, Any], *, base_dir: str | os.PathLike | None = None,
                    source: str = "scene") -> Scene:
    """A :class:`Scene` from a (parsed) scene file; see the module docstring for the schema.

    Args:
      data: the parsed mapping.
      base_dir: folder that a relative ``object`` mesh path is relative to (default: cwd).
      source: name used in error messages (e.g. the file name).
    """
    if not isinstance(data, Mapping):
        raise SceneError(f"{source}: expected a table of scene keys at the top level")
    known = {f.name for f in dataclasses.fields(Scene)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise SceneError(f"{source}: unknown scene key {key!r} (known: "
                             f"{', '.join(sorted(known))})")
        if key in _SUBS:
            cls = _SUBS[key]
            if not isinstance(value, Mapping):
                raise SceneError(f"{source}: scene key {key!r} must be a table of keys")
            sub_known = {f.name for f in dataclasses.fields(cls)}
            for sub in value:
                if sub not in sub_known:
                    raise SceneError(f"{source}: unknown scene key '{key}.{sub}' (known: "
                                     f"{', '.join(sorted(sub_known))})")
            try:
                value = cls(**value)
            except SceneError as exc:
                raise SceneError(f"{source}: {exc}") from exc
        elif key == "objects":
            if isinstance(value, str | bytes | Mapping) or not isinstance(value, Sequence) \
                    or not value:
                raise SceneError(f"{source}: scene key 'objects' must be a non-empty list of "
                                 "tables ([[objects]])")
            single = sorted(k for k in ("object", "mass", "scale", "repair", "object_pose")
                            if k in data)
            if single:
                raise SceneError(f"{source}: scene keys {single} and 'objects' both given; "
                                 "list every object under [[objects]] instead")
            value = tuple(_object_from_dict(v, base_dir, source) for v in value)
        kwargs[key] = value
    _resolve_mesh_path(kwargs, base_dir)
    try:
        return Scene(**kwargs)
    except SceneError as exc:
        raise SceneError(f"{source}: {exc}") from exc


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene file (``.toml`` or ``.json``); see the module docstring for the schema."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise SceneError(f"scene file {str(path)!r}: file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        elif suffix == ".json":
            data = json.loads(path.read_text(encoding="utf-8"))
        else:
            raise SceneError(f"scene file {str(path)!r}: unsupported type {suffix!r} "
                             "(use .toml or .json)")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"scene file {str(path)!r}: cannot parse ({exc})") from exc
    return scene_from_dict(data, base_dir=path.parent, source=f"scene file {str(path)!r}")


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """Plain dict (lists, numbers, strings; ``mass`` omitted when None, ``repair`` when false) that
    :func:`scene_from_dict` / :func:`load_scene` turn back into an equal scene."""

    def plain(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for fld in dataclasses.fields(obj):
            value = getattr(obj, fld.name)
            if value is None or fld.name in skip or (fld.name == "repair" and not value):
                continue
            if dataclasses.is_dataclass(value):
                value = plain(value)
            elif isinstance(value, tuple) and value and dataclasses.is_dataclass(value[0]):
                value = [plain(v) for v in value]
            elif isinstance(value, tuple):
                value = list(value)
            out[fld.name] = value
        return out

    if scene.objects:
        return plain(scene, skip=("object", "mass", "scale", "repair", "object_pose"))
    return plain(scene, skip=("objects",))


def scene_to_toml(scene: Scene) -> str:
    """TOML text of :func:`scene_to_dict` (``tomllib`` reads but does not write TOML)."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)  # a JSON string is a valid TOML basic string
        return "[" + ", ".join(val(x) for x in v) + "]"

    data = scene_to_dict(scene)
    objects = data.pop("objects", [])
    lines = [f"{k} = {val(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    for o in objects:
        lines += ["", "[[objects]]"] + [f"{kk} = {val(vv)}" for kk, vv in o.items()]
    return "\n".join(lines) + "\n"


def camera_rotation(camera: CameraSpec) -> np.ndarray:
    """``[3, 3]`` float64 rotation whose columns are the optical frame's x (right), y (down)
    and z (viewing direction) axes in world coordinates."""
    z = np.subtract(camera.look_at, camera.position).astype(np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, camera.up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _mat_to_quat(m: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(m, dtype=np.float64).ravel())
    return q


def _inertial(obj: ObjectModel) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass ``[3]`` and ``fullinertia`` (Ixx, Iyy, Izz, Ixy, Ixz, Iyz) about it, for
    the object's mass spread uniformly over the mesh's volume."""
    mesh = obj.mesh.copy()
    mesh.density = obj.mass / mesh.volume
    i = np.asarray(mesh.moment_inertia)  # about the centre of mass, object axes (kg m^2)
    return (np.asarray(mesh.center_mass),
            np.array([i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]))


def _add_object(spec: mujoco.MjSpec, o: ObjectSpec, k: int) -> None:
    """Object ``k`` as a free body with its convex parts (see :func:`build_spec`)."""
    obj = o.load()
    name = object_body(k)
    body = spec.worldbody.add_body(name=name, pos=list(o.pose[:3]), quat=list(o.pose[3:]))
    body.add_freejoint(name=object_joint(k))
    com, inertia = _inertial(obj)
    body.explicitinertial = True
    body.mass = obj.mass
    body.ipos = com
    body.fullinertia = inertia
    for i, (part, label) in enumerate(zip(obj.parts, obj.part_labels, strict=True)):
        mesh_name = f"{name}_part_{i:02d}"
        spec.add_mesh(name=mesh_name, uservert=np.asarray(part.vertices).ravel().tolist(),
                      userface=np.asarray(part.faces).ravel().tolist())
        body.add_geom(name=f"{name}/{i:02d}_{label or 'part'}",
                      type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_name, group=OBJECT_GROUP,
                      rgba=[0.85, 0.85, 0.9, 1.0], friction=[0.6, 0.005, 0.0001])


def build_spec(scene: Scene, *,
               extras: Sequence[Callable[[mujoco.MjSpec], None]] = ()) -> mujoco.MjSpec:
    """The scene as an (uncompiled) ``mujoco.MjSpec``.

    Contents: the table box (geom ``"table"``, group 0), each object ``k`` as a free body
    :func:`object_body` ``(k)`` (``"object"``, ``"object_1"``, ...; joint :func:`object_joint`,
    initial pose = its true pose) with one convex mesh geom per part (``"<body>/NN_label"``,
    group 1), its mass and the inertia of a uniform solid of the mesh's shape, a light, and the
    camera
    ``"depth_camera"`` (MuJoCo camera convention: looks along its -z, y up). Each callable in
    ``extras`` is then applied to the spec in order (e.g. ``nbpe.robot.attach``).
    """
    spec = mujoco.MjSpec()
    spec.modelname = "nbpe_scene"
    spec.option.timestep = 0.002
    world = spec.worldbody
    hx, hy = scene.table.half_extents
    t = scene.table.thickness
    world.add_geom(name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, t / 2],
                   pos=[0.0, 0.0, -t / 2], group=0, rgba=[0.55, 0.45, 0.35, 1.0],
                   friction=[0.8, 0.005, 0.0001])
    world.add_light(name="top", pos=[0.0, 0.0, 1.5], dir=[0.0, 0.0, -1.0])
    for k, o in enumerate(scene.object_specs):
        _add_object(spec, o, k)

    cam = scene.camera
    rot = camera_rotation(cam)
    # MuJoCo cameras look along their -z with y up: flip the optical frame's y and z.
    mj_rot = rot * np.array([1.0, -1.0, -1.0])
    h, w = cam.image_shape
    fy = cam.fy / cam.downsample
    world.add_camera(name=CAMERA_NAME, pos=list(cam.position), quat=_mat_to_quat(mj_rot),
                     fovy=math.degrees(2.0 * math.atan(0.5 * h / fy)), resolution=[w, h])
    for extra in extras:
        extra(spec)
    return spec


def build_model(scene: Scene, *,
                extras: Sequence[Callable[[mujoco.MjSpec], None]] = ()) -> mujoco.MjModel:
    """Compile :func:`build_spec` into a ``mujoco.MjModel``."""
    return build_spec(scene, extras=extras).compile()
