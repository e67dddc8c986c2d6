"""The scene description: object(s) and true poses, table, camera, grid box, robot base;
every field validated and normalised on construction (:class:`SceneError` names the key).
The file schema and the checks are described in :mod:`nbpe.scene`."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from nbpe import limits
from nbpe.objects import BUILTIN_OBJECTS, ObjectError, ObjectModel, load_object
from nbpe.scene.assembly import _add_object

if TYPE_CHECKING:
    from nbpe.occupancy import GridSpec

Pose = tuple[float, float, float, float, float, float, float]
Vec3 = tuple[float, float, float]

OVERLAP_TOLERANCE = 1e-3
"""Largest interpenetration (m) of two objects' convex parts that a scene accepts."""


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
