"""Checks before a run: is the scene physically plausible, and does the run fit in memory?

A scene file can be well formed (``nbpe.scene`` checks its keys and ranges) and still describe
something the method cannot work on: an object a hundred metres wide with the camera and the
robot inside it, an object sunk into the table (the physics pops it out and the errors are then
scored against a pose that never existed), one outside the camera's view or the grid, one too
small for MuJoCo to give it a valid inertia. :func:`check_scene` refuses these, each with a
:class:`nbpe.scene.SceneError` that names the object and the fix, after reading the meshes and
before any computation. :func:`check_memory` compares an estimate of the run's largest buffers
with the memory the machine has and refuses, naming the number and the size to change.

Every check here is cheap next to a run (it reads the meshes and compiles the scene without the
robot in MuJoCo, a few milliseconds).
"""

from __future__ import annotations

import logging
import math
import os
from typing import Any

import mujoco
import numpy as np

from nbpe import limits
from nbpe.objects import BUILTIN_OBJECTS, ObjectModel, object_extent
from nbpe.scene import Scene, SceneError, build_spec, camera_rotation

log = logging.getLogger(__name__)

DENSITY_RANGE = (10.0, 25_000.0)
"""Accepted mean density (kg/m^3) of an object, its mass over its mesh's volume: from foam
(about 30) and hollow objects modelled as solids (a 0.3 kg box of 0.76 litres: 400) to gold
(19,300). Outside it the mass or the mesh's units are wrong."""

MIN_VISIBLE_PIXELS = 20
"""Fewest pixels of the (downsampled, noise-free) view an object must cover: the prior needs
points of it, the multi-object segmentation keeps segments of at least 20."""

TABLE_CROP = 0.005
"""Height (m) above the table's top below which view points count as table (the default
``table_crop`` of ``nbpe.prior.PriorConfig`` and ``nbpe.multi.MultiConfig``)."""

_TYPICAL_RADIUS = 0.07  # m: the built-in objects' enclosing spheres are 7-14 cm in radius


def _where(scene: Scene, k: int, spec: Any) -> str:
    where = f"scene object {spec.name!r}"
    if spec.object not in BUILTIN_OBJECTS:
        where += f" (mesh {spec.object!r})"
    return where + (f" ([[objects]] entry {k + 1})" if scene.objects else "")


def _scale_hint(radius: float, scale: float) -> str:
    """The fix for an object outside :data:`nbpe.limits.OBJECT_RADIUS_RANGE`: the scale (a
    power of ten, as for a mesh in other units) that brings it to the built-ins' size."""
    factor = 10.0 ** round(math.log10(_TYPICAL_RADIUS / radius))
    units = {1e-3: " (a mesh in millimetres?)", 1e-2: " (a mesh in centimetres?)"}
    if factor == 1.0:
        return "give an object of that size"
    return f"set scale = {scale * factor:g} (scene key, or --scale){units.get(factor, '')}"


def _to_world(points: Any, pose: Any) -> np.ndarray:
    """``[N, 3]`` object-frame points moved by ``pose = (x, y, z, qw, qx, qy, qz)``."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(pose[3:], np.float64))
    return np.asarray(points, np.float64) @ rot.reshape(3, 3).T + np.asarray(pose[:3],
                                                                             np.float64)


def world_vertices(obj: ObjectModel, pose: Any) -> np.ndarray:
    """``[V, 3]`` float64 mesh vertices of ``obj`` at ``pose = (x, y, z, qw, qx, qy, qz)``
    (world frame, m)."""
    return _to_world(obj.mesh.vertices, pose)


def check_scene(scene: Scene) -> tuple[ObjectModel, ...]:
    """Refuse a scene the method cannot work on; returns the object models (loaded, cached).

    For every object, in this order (the first failure raises):

    - size: the radius of its enclosing sphere lies in :data:`nbpe.limits.OBJECT_RADIUS_RANGE`
      (the fix names the ``scale`` that brings it to the built-ins' size) and its diameter
      spans at least two grid cells;
    - mass: its mean density lies in :data:`DENSITY_RANGE`;
    - support: its lowest point at its pose lies within :data:`nbpe.limits.TABLE_TOLERANCE`
      of the table's top (neither sunk into it nor floating; the fix names the pose ``z``
      that rests it there) and its centroid lies over the table;
    - view: its centroid lies in front of the camera, within ``camera.max_range``, inside the
      image, and the camera is not inside the object's bounding box;
    - grid: its centroid lies inside the grid box (a part outside is only logged: its cells
      are not estimated);

    then that MuJoCo accepts the scene without the robot (valid masses and inertias, meshes it
    can collide), and that the camera sees at least :data:`MIN_VISIBLE_PIXELS` pixels of
    every object above the table (ray casting the noise-free view; this imports JAX, so it
    comes last). Raises :class:`nbpe.scene.SceneError` (one line: the object, the number, the
    fix).
    """
    models = tuple(scene.load_objects())
    for k, (spec, obj) in enumerate(zip(scene.object_specs, models, strict=True)):
        where = _where(scene, k, spec)
        _check_size(scene, obj, spec, where)
        _check_density(obj, spec, where)
        verts = world_vertices(obj, spec.pose)
        _check_support(scene, obj, spec, verts, where)
        _check_view(scene, obj, spec, verts, where)
        _check_grid(scene, obj, spec, verts, where)
    _check_physics(scene)
    _check_visible(scene)
    return models


def _centroid(obj: ObjectModel, pose: Any) -> np.ndarray:
    """``[3]`` world position of the object's volume centroid at ``pose``."""
    return _to_world(np.asarray(obj.mesh.center_mass)[None], pose)[0]


def _check_size(scene: Scene, obj: ObjectModel, spec: Any, where: str) -> None:
    radius = object_extent(obj)
    lo, hi = limits.OBJECT_RADIUS_RANGE
    if not lo <= radius <= hi:
        raise SceneError(
            f"{where}: {2 * radius:.4g} m across (enclosing sphere radius {radius:.3g} m), "
            f"outside the accepted radius range [{lo}, {hi}] m for the hand and the grid; "
            f"{_scale_hint(radius, spec.scale)}")
    if 2 * radius < 2 * scene.grid_cell:
        raise SceneError(
            f"{where}: {2 * radius * 1000:.3g} mm across spans fewer than 2 grid cells of "
            f"{scene.grid_cell * 1000:.3g} mm; set a smaller grid_cell (at most "
            f"{radius:.3g} m)")


def _check_density(obj: ObjectModel, spec: Any, where: str) -> None:
    volume = float(obj.mesh.volume)
    density = obj.mass / volume
    lo, hi = DENSITY_RANGE
    if not lo <= density <= hi:
        raise SceneError(
            f"{where}: mass {obj.mass:.4g} kg in {volume * 1e6:.4g} cm^3 is a density of "
            f"{density:.4g} kg/m^3, outside the accepted [{lo:g}, {hi:g}]; check the mass "
            f"(mass, between {lo * volume:.3g} and {hi * volume:.3g} kg) and the mesh's units "
            "(scale)")


def _check_support(scene: Scene, obj: ObjectModel, spec: Any, verts: np.ndarray,
                   where: str) -> None:
    low = float(verts[:, 2].min())
    tol = limits.TABLE_TOLERANCE
    key = "pose" if scene.objects else "object_pose"
    rest_z = spec.pose[2] - low
    if low < -tol:
        raise SceneError(
            f"{where}: sunk {-low * 1000:.1f} mm into the table (its lowest point is at z = "
            f"{low:.4g} m; tolerance {tol * 1000:g} mm); set {key} z = {rest_z:.4g} to rest "
            "it on the table")
    if low > tol:
        raise SceneError(
            f"{where}: floats {low * 1000:.1f} mm above the table (its lowest point is at "
            f"z = {low:.4g} m; tolerance {tol * 1000:g} mm); set {key} z = {rest_z:.4g} to "
            "rest it on the table")
    c = _centroid(obj, spec.pose)
    hx, hy = scene.table.half_extents
    if abs(c[0]) > hx or abs(c[1]) > hy:
        raise SceneError(
            f"{where}: its centroid (x, y) = ({c[0]:.3g}, {c[1]:.3g}) m is not over the table "
            f"(half extents {hx:g} x {hy:g} m); move it ({key}) or enlarge table.half_extents")


def _check_view(scene: Scene, obj: ObjectModel, spec: Any, verts: np.ndarray,
                where: str) -> None:
    cam = scene.camera
    key = "pose" if scene.objects else "object_pose"
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    if np.all(np.asarray(cam.position) >= lo) and np.all(np.asarray(cam.position) <= hi):
        raise SceneError(f"{where}: the camera (camera.position {list(cam.position)}) is inside "
                         "the object's bounding box; move the camera or the object, or check "
                         "the object's size (scale)")
    c = _centroid(obj, spec.pose)
    local = camera_rotation(cam).T @ (c - np.asarray(cam.position, np.float64))
    fix = f"point camera.look_at at it ({', '.join(f'{v:.3g}' for v in c)}) or move it ({key})"
    if local[2] <= 0:
        raise SceneError(f"{where}: its centroid is behind the camera; {fix}")
    if local[2] > cam.max_range:
        raise SceneError(f"{where}: its centroid is {local[2]:.3g} m from the camera, beyond "
                         f"camera.max_range = {cam.max_range:g} m; {fix}")
    u = cam.fx * local[0] / local[2] + cam.cx
    v = cam.fy * local[1] / local[2] + cam.cy
    if not (-0.5 <= u <= cam.width - 0.5 and -0.5 <= v <= cam.height - 0.5):
        raise SceneError(f"{where}: its centroid is outside the camera's image (pixel "
                         f"({u:.0f}, {v:.0f}) of {cam.width} x {cam.height}); {fix}")


def _check_grid(scene: Scene, obj: ObjectModel, spec: Any, verts: np.ndarray,
                where: str) -> None:
    glo, ghi = np.asarray(scene.grid_lower), np.asarray(scene.grid_upper)
    c = _centroid(obj, spec.pose)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    need_lo, need_hi = np.minimum(glo, lo), np.maximum(ghi, hi)
    box = (f"grid_lower = {[round(float(v), 3) for v in need_lo]}, "
           f"grid_upper = {[round(float(v), 3) for v in need_hi]}")
    if np.any(c < glo) or np.any(c > ghi):
        raise SceneError(f"{where}: its centroid ({', '.join(f'{v:.3g}' for v in c)}) lies "
                         f"outside the grid box [{list(scene.grid_lower)}, "
                         f"{list(scene.grid_upper)}]; move it, or set {box}")
    out = float(np.max(np.concatenate([glo - lo, hi - ghi])))
    if out > scene.grid_cell:
        log.warning("%s: extends up to %.1f cm beyond the grid box, whose cells alone are "
                    "estimated (to cover it: %s)", where, out * 100, box)


def _check_physics(scene: Scene) -> None:
    """MuJoCo compiles the scene without the robot (masses, inertias, meshes)."""
    try:
        build_spec(scene).compile()
    except ValueError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SceneError(f"scene: MuJoCo cannot simulate it ({first}); check the objects' "
                         "mass and size (scale)") from None


def _check_visible(scene: Scene) -> None:
    """Each object covers at least :data:`MIN_VISIBLE_PIXELS` pixels of the noise-free view
    above the table crop (the prior and the segmentation drop the points within
    :data:`TABLE_CROP` of the table's top), after occlusion by the other objects."""
    from nbpe import sensing

    model = build_spec(scene).compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    seen = sensing.object_pixels(model, data, scene.camera, scene.n_objects,
                                 min_height=TABLE_CROP)
    for k, (spec, n) in enumerate(zip(scene.object_specs, seen, strict=True)):
        if n < MIN_VISIBLE_PIXELS:
            raise SceneError(
                f"{_where(scene, k, spec)}: the camera sees only {int(n)} pixels of it more "
                f"than {TABLE_CROP * 1000:g} mm above the table (at least {MIN_VISIBLE_PIXELS} "
                "needed: it is hidden, too flat or too small in the image); move the camera "
                "(camera.position, camera.look_at) or the object")


# --- memory ----------------------------------------------------------------------------------

_CELL_BYTES = 64
"""Bytes per grid cell: float32 log-odds and posterior, the integration's per-cell hit and
pass counters, the initial and final copies the report keeps, and temporaries."""
_PIXEL_BYTES = 256
"""Bytes per camera pixel: float64 ray directions, hit distances, normals, depth and incidence
of the ray cast, and the float32 view (points, normals, validity) with its temporaries."""
_POINT_BYTES = 64
"""Bytes per hypothesis and model point: the posed points ``[H, P, 3]`` float32 and their cell
indices of the belief, and the prior chains' copies while they anneal."""


def memory_estimate(scene: Scene, config: Any, gain_config: Any, *, spheres: int, links: int,
                    joints: int, chunk: int) -> dict[str, int]:
    """Approximate peak bytes of a run's largest buffers, by buffer.

    Args:
      scene: the scene (grid box and cell, camera image, number of objects ``K``).
      config: the ``nbpe.episode.EpisodeConfig`` (``H``, ``P``, ``T``).
      gain_config: the scorer's ``nbpe.gain.GainConfig`` (stencils, field type).
      spheres, links, joints: the robot's ``S``, ``L``, ``NJ`` (``nbpe.gain.bytes_per_action``).
      chunk: actions the scorer holds at once.
    Returns:
      ``grid`` (``G * 64``), ``camera`` (``h * w * 256``), ``belief`` (``K * H * P * 64``),
      ``scorer`` (``chunk * nbpe.gain.bytes_per_action(...)['total']``) and ``total``.
    """
    from nbpe import gain

    spec = scene.grid()
    h, w = scene.camera.image_shape
    k = scene.n_objects
    per_action = gain.bytes_per_action(
        spec, gain_config, hypotheses=config.n_hypotheses, points=config.n_points,
        timesteps=config.n_waypoints, spheres=spheres, links=links, joints=joints)["total"]
    out = {
        "grid": int(spec.num_cells) * _CELL_BYTES,
        "camera": h * w * _PIXEL_BYTES,
        "belief": k * config.n_hypotheses * config.n_points * _POINT_BYTES,
        "scorer": chunk * int(per_action),
    }
    out["total"] = sum(out.values())
    return out


_FIX = {
    "grid": "a larger grid_cell or a smaller grid box (scene keys grid_cell, grid_lower, "
            "grid_upper)",
    "camera": "a smaller image (scene keys camera.width, camera.height, camera.downsample)",
    "belief": "fewer --hypotheses or --points",
    "scorer": "fewer --hypotheses, --points or --waypoints",
}


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation: ``MemAvailable`` of ``/proc/meminfo``
    (Linux), else the free physical pages; None if neither is known."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _device_memory() -> int | None:
    """Bytes of the first accelerator's memory (None on CPU or when unknown)."""
    import jax

    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return None
    try:
        stats = dev.memory_stats() or {}
    except Exception:  # noqa: BLE001 - a backend without statistics: no device check
        return None
    limit = stats.get("bytes_limit")
    return int(limit) - int(stats.get("bytes_in_use", 0)) if limit else None


def check_memory(scene: Scene, config: Any, *, host: int | None = None,
                 device: int | None = None) -> dict[str, int]:
    """Refuse a run whose :func:`memory_estimate` exceeds the memory available.

    The robot's sizes come from the execution model of ``config`` (compiled here, no
    simulation). On CPU every buffer counts against the host's available memory; with an
    accelerator the camera counts against the host and the rest against the device's free
    memory. ``host`` / ``device`` override the measured amounts (bytes). Returns the estimate.
    Raises :class:`nbpe.limits.InputError` naming the estimate, the largest buffer and the
    size to change.
    """
    import jax

    from nbpe import robot

    model = config.execution_model(scene)
    geom = robot.RobotGeometry.from_mjmodel(model)
    # The scorer's default chunk: one action on CPU, 32 on an accelerator (nbpe.gain).
    gain_config = config.planner_config(geom)
    chunk = gain_config.chunk_size or (1 if jax.default_backend() == "cpu" else 32)
    est = memory_estimate(scene, config, gain_config, spheres=int(np.shape(geom.sphere_radius)[0]),
                          links=int(np.shape(geom.link_body)[0]),
                          joints=int(np.shape(geom.hand_lower)[0]), chunk=chunk)
    host = available_memory() if host is None else host
    device = _device_memory() if device is None else device
    pools = ([("host", host, ("grid", "camera", "belief", "scorer"))] if device is None else
             [("host", host, ("camera",)), ("device", device, ("grid", "belief", "scorer"))])
    for pool, avail, parts in pools:
        need = sum(est[p] for p in parts)
        if avail is not None and need > avail:
            worst = max(parts, key=lambda p: est[p])
            detail = ", ".join(f"{p} {_gb(est[p])}" for p in parts)
            raise limits.InputError(
                f"the run needs about {_gb(need)} of {pool} memory ({detail}) and "
                f"{_gb(avail)} is available; use {_FIX[worst]}")
    return est


def _gb(n: int) -> str:
    gb = n / 2**30
    if gb >= 100:
        return f"{gb:,.0f} GB"
    return f"{gb:.3g} GB" if n >= 2**27 else f"{n / 2**20:.3g} MB"
