"""Depth camera: pinhole intrinsics, MuJoCo ray casting, Kinect noise, point clouds.

Optical frame (OpenCV convention): the camera looks along its +z, x points right in the image
and y down; pixel ``(u, v)`` (column, row) sees the ray ``((u - cx) / fx, (v - cy) / fy, 1)``.
:func:`camera_pose` gives this frame's pose in the world (position + wxyz quaternion). The
MuJoCo camera ``"depth_camera"`` that ``nbpe.scene.build_spec`` adds is the same frame rotated
by 180 degrees about x (MuJoCo cameras look along -z with y up).

Several objects (a scene with ``[[objects]]``): :func:`capture_objects` returns the view and
one label per point, the object it belongs to, from :func:`segment_view` (table-plane removal
and connected components of the remaining points; see there for what comes from the
simulator); :func:`object_view` keeps one object's points.

Depth images are ``[h, w]`` arrays of depth along the optical axis (m). ``inf`` marks a ray
that hit nothing within range, ``NaN`` a return the sensor dropped (noise model); both become
``valid = False`` in a :class:`nbpe.types.DepthView`. Invalid entries of a view hold finite
placeholders (point = sensor origin, normal = 0) so batched code never meets NaN; mask them
with ``valid``.
"""

from __future__ import annotations

import functools
import io
import logging
import os
import pathlib
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from nbpe import limits, se3
from nbpe.scene import CameraSpec, Scene, build_model, camera_rotation, object_body
from nbpe.types import DepthView

log = logging.getLogger(__name__)

Array = jax.Array

# Kinect v1 disparity geometry for quantisation (Khoshelham & Elberink 2012): IR focal length
# (px), projector-camera baseline (m) and 1/8 px disparity steps.
KINECT_FOCAL_PX = 580.0
KINECT_BASELINE_M = 0.075
KINECT_SUBPIXEL = 8.0

CLOUD_SUFFIXES: tuple[str, ...] = (".ply", ".pcd", ".xyz", ".txt")
"""File types :func:`load_cloud` reads."""


class SensingError(limits.InputError):
    """A point cloud or depth input that cannot be used; the message names it."""


class Intrinsics(NamedTuple):
    """Pinhole intrinsics of the rendered (downsampled) image, pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


def intrinsics(camera: CameraSpec) -> Intrinsics:
    """Intrinsics after downsampling by ``camera.downsample``. Pixel centres are kept
    consistent: full-resolution pixel ``c`` maps to ``(c + 0.5) / d - 0.5``."""
    d = camera.downsample
    h, w = camera.image_shape
    return Intrinsics(width=w, height=h, fx=camera.fx / d, fy=camera.fy / d,
                      cx=(camera.cx + 0.5) / d - 0.5, cy=(camera.cy + 0.5) / d - 0.5)


def camera_pose(spec: CameraSpec) -> Array:
    """Pose ``[7]`` (float32, position + wxyz quaternion) of the optical frame in the world:
    +z along the view direction, x right, y down (OpenCV)."""
    rot = jnp.asarray(camera_rotation(spec), jnp.float32)
    return se3.make_pose(jnp.asarray(spec.position, jnp.float32), se3.mat_to_quat(rot))


def pixel_rays(camera: CameraSpec) -> np.ndarray:
    """Optical-frame ray directions ``[h * w, 3]`` float64 with unit z component, row-major
    over the image (index ``v * w + u``): a point on ray ``r`` at depth ``z`` is ``z * r``."""
    k = intrinsics(camera)
    v, u = np.meshgrid(np.arange(k.height, dtype=np.float64),
                       np.arange(k.width, dtype=np.float64), indexing="ij")
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1).reshape(-1, 3)


def render_depth(model: mujoco.MjModel, data: mujoco.MjData, camera: CameraSpec, *,
                 geomgroup: tuple[int, ...] = (1, 1, 0, 0, 0, 0),
                 with_incidence: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Noise-free depth image by ray casting every pixel with one ``mujoco.mj_multiRay`` call.

    Args:
      model, data: the MuJoCo model and a state whose geom poses are current
        (``mj_forward`` or ``mj_kinematics`` has run); ``data`` is not modified.
      camera: the camera (pose and intrinsics; the model's own camera is not used).
      geomgroup: which of the 6 geom groups the camera sees. The default sees the table
        (group 0) and the object (group 1) but not the robot (groups 2-3).
      with_incidence: also return the incidence angle of each ray.
    Returns:
      ``depth [h, w]`` float64 metres along the optical axis, ``inf`` where nothing was hit
      within ``camera.max_range``; with ``with_incidence`` also ``incidence [h, w]`` float64,
      the angle (rad) between the ray and the surface normal (NaN where nothing was hit).
    """
    depth, incidence, _ = _cast(model, data, camera, geomgroup)
    return (depth, incidence) if with_incidence else depth


def _cast(model: mujoco.MjModel, data: mujoco.MjData, camera: CameraSpec,
          geomgroup: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One ``mj_multiRay`` over every pixel: ``(depth, incidence, geomid)``, each ``[h, w]``
    (see :func:`render_depth`; ``geomid`` -1 where nothing was hit)."""
    if len(geomgroup) != mujoco.mjNGROUP:
        raise ValueError(f"render_depth: geomgroup needs {mujoco.mjNGROUP} entries, "
                         f"got {len(geomgroup)}")
    rays = pixel_rays(camera)
    # Unit-z rays make mj_multiRay's distance (in units of the ray vector) the optical depth.
    vec = rays @ camera_rotation(camera).T
    n = vec.shape[0]
    geomid = np.zeros(n, np.int32)
    dist = np.zeros(n, np.float64)
    normal = np.zeros(3 * n, np.float64)
    longest = float(np.linalg.norm(vec, axis=1).max())
    mujoco.mj_multiRay(model, data, np.asarray(camera.position, np.float64),
                       np.ascontiguousarray(vec).ravel(), np.asarray(geomgroup, np.uint8), 1, -1,
                       geomid, dist, normal, n, camera.max_range * longest)
    hit = (geomid >= 0) & (dist >= 0) & (dist <= camera.max_range)
    h, w = camera.image_shape
    depth = np.where(hit, dist, np.inf).reshape(h, w)
    unit = vec / np.linalg.norm(vec, axis=1, keepdims=True)
    cos = np.abs(np.sum(unit * normal.reshape(n, 3), axis=1))
    incidence = np.where(hit, np.arccos(np.clip(cos, 0.0, 1.0)), np.nan).reshape(h, w)
    return depth, incidence, np.where(hit, geomid, -1).reshape(h, w)


def object_pixels(model: mujoco.MjModel, data: mujoco.MjData, camera: CameraSpec,
                  n_objects: int, *, min_height: float = 0.0) -> np.ndarray:
    """``[K]`` int: pixels of the noise-free view (:func:`render_depth`'s rays) whose first hit
    is object ``k`` at a point higher than ``min_height`` (m) above the table's top (z = 0):
    how much of each object the camera can see, after occlusion by the table and the other
    objects. Used to refuse a scene whose object would leave the prior no points."""
    depth, _, geomid = _cast(model, data, camera, (1, 1, 0, 0, 0, 0))
    rays = pixel_rays(camera) @ camera_rotation(camera).T  # world directions, optical z = 1
    flat = depth.reshape(-1)
    z = camera.position[2] + np.where(np.isfinite(flat), flat, 0.0) * rays[:, 2]
    owner = object_of_geom(model, n_objects)[geomid.reshape(-1)]  # -1 (no geom) -> -1
    seen = (owner >= 0) & np.isfinite(flat) & (z > min_height)
    return np.bincount(owner[seen], minlength=n_objects)[:n_objects]


def kinect_sigma(depth: Array, incidence: Array | None = None) -> Array:
    """Axial noise standard deviation (m) of a Kinect v1 (Nguyen, Izadi & Lovell 2012).

    ``sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2`` with ``z`` in metres (fitted for about
    0.5-3 m). With ``incidence`` (rad, angle between ray and surface normal) the
    angle-dependent term ``0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2`` of the same paper
    is added (it matters only near grazing; theta is clipped below pi/2).
    """
    z = jnp.asarray(depth, jnp.float32)
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    if incidence is not None:
        theta = jnp.clip(jnp.nan_to_num(jnp.asarray(incidence, jnp.float32)), 0.0, 1.55)
        sigma = sigma + 0.0001 / jnp.sqrt(jnp.maximum(z, 1e-3)) * theta**2 / (
            jnp.pi / 2 - theta) ** 2
    return sigma


def kinect_noise(depth: np.ndarray, *, key: Array, incidence: np.ndarray | None = None,
                 dropout: float = 0.0, grazing_deg: float | None = None,
                 quantize: bool = False) -> np.ndarray:
    """A Kinect-like measurement of a noise-free depth image.

    Model, applied to every finite pixel:
      1. axial Gaussian noise with standard deviation :func:`kinect_sigma` (depth, and angle
         if ``incidence`` is given); lateral noise is not modelled;
      2. optional disparity quantisation: disparity ``f b / z`` (f = 580 px, b = 0.075 m)
         rounded to 1/8 px, i.e. depth steps of about ``z^2 / 348`` m;
      3. missing returns (``NaN``): each pixel independently with probability ``dropout``,
         and every pixel whose incidence angle exceeds ``grazing_deg`` (needs ``incidence``).
    Pixels that were ``inf`` (no surface) stay ``inf``.

    Args:
      depth: ``[h, w]`` noise-free depth (m).
      key: PRNG key; the same key gives the same noise.
      incidence: ``[h, w]`` angle (rad) between ray and surface normal, e.g. from
        ``render_depth(..., with_incidence=True)``.
      dropout: probability in [0, 1) of a random missing return.
      grazing_deg: incidence angle (degrees) beyond which the sensor returns nothing.
      quantize: apply disparity quantisation.
    Returns:
      ``[h, w]`` float32 noisy depth (m).
    """
    depth = np.asarray(depth)
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"kinect_noise: dropout must lie in [0, 1), got {dropout}")
    if grazing_deg is not None and incidence is None:
        raise ValueError("kinect_noise: grazing_deg needs the incidence angles")
    if incidence is not None and np.shape(incidence) != depth.shape:
        raise ValueError(f"kinect_noise: incidence shape {np.shape(incidence)} differs from "
                         f"depth shape {depth.shape}")
    inc = None if incidence is None else jnp.asarray(incidence, jnp.float32)
    grazing = np.inf if grazing_deg is None else np.deg2rad(float(grazing_deg))
    out = _kinect_noise(jnp.asarray(depth, jnp.float32), key, inc, jnp.float32(dropout),
                        jnp.float32(grazing), quantize=bool(quantize))
    return np.asarray(out)


@functools.partial(jax.jit, static_argnames=("quantize",))
def _kinect_noise(depth: Array, key: Array, incidence: Array | None, dropout: Array,
                  grazing: Array, *, quantize: bool) -> Array:
    k_noise, k_drop = jax.random.split(key)
    finite = jnp.isfinite(depth)
    z = jnp.where(finite, depth, 1.0)
    noisy = z + kinect_sigma(z, incidence) * jax.random.normal(k_noise, depth.shape)
    if quantize:
        scale = KINECT_SUBPIXEL * KINECT_FOCAL_PX * KINECT_BASELINE_M
        noisy = scale / jnp.maximum(jnp.round(scale / jnp.maximum(noisy, 1e-6)), 1.0)
    drop = jax.random.uniform(k_drop, depth.shape) < dropout
    if incidence is not None:
        drop |= jnp.nan_to_num(incidence, nan=0.0) > grazing
    return jnp.where(finite, jnp.where(drop, jnp.nan, noisy), depth)


def _tangent(p: Array, z: Array, ok: Array, axis: int, tol: Array) -> tuple[Array, Array]:
    """Tangent ``[h, w, 3]`` along image ``axis`` and whether it exists ``[h, w]``: the
    one-sided difference (forward or backward) with the smaller depth step, among neighbours
    that are valid and closer than ``tol`` in depth (larger steps are silhouette edges)."""
    def shifted(a: Array, s: int, fill) -> Array:
        pad = [(0, 0)] * a.ndim
        pad[axis] = (1, 1)
        a = jnp.pad(a, pad, constant_values=fill)
        n = a.shape[axis] - 2
        return jax.lax.slice_in_dim(a, 1 + s, 1 + s + n, axis=axis)

    fwd = shifted(p, 1, 0.0) - p
    bwd = p - shifted(p, -1, 0.0)
    dz_f = jnp.abs(shifted(z, 1, 0.0) - z)
    dz_b = jnp.abs(shifted(z, -1, 0.0) - z)
    ok_f = ok & shifted(ok, 1, False) & (dz_f <= tol)
    ok_b = ok & shifted(ok, -1, False) & (dz_b <= tol)
    use_f = ok_f & (~ok_b | (dz_f <= dz_b))
    t = jnp.where(use_f[..., None], fwd, jnp.where(ok_b[..., None], bwd, 0.0))
    return t, ok_f | ok_b


def _depth_to_view(depth: Array, camera: CameraSpec) -> DepthView:
    k = intrinsics(camera)
    rot = jnp.asarray(camera_rotation(camera), jnp.float32)
    origin = jnp.asarray(camera.position, jnp.float32)
    rays = jnp.asarray(pixel_rays(camera), jnp.float32).reshape(k.height, k.width, 3)
    z = jnp.asarray(depth, jnp.float32)
    ok = jnp.isfinite(z) & (z > 0)
    z = jnp.where(ok, z, 0.0)
    p = rays * z[..., None]  # optical frame
    # Neighbours more than 8 pixel footprints apart in depth (a surface steeper than ~83
    # degrees to the ray) are treated as belonging to different surfaces.
    tol = 8.0 * z / min(k.fx, k.fy)
    t_u, ok_u = _tangent(p, z, ok, 1, tol)
    t_v, ok_v = _tangent(p, z, ok, 0, tol)
    n = jnp.cross(t_u, t_v)
    norm = jnp.linalg.norm(n, axis=-1, keepdims=True)
    to_sensor = -rays / jnp.linalg.norm(rays, axis=-1, keepdims=True)
    has = ok_u & ok_v & (norm[..., 0] > 1e-12)
    n = jnp.where(has[..., None], n / jnp.maximum(norm, 1e-12), to_sensor)
    # Orient towards the sensor (the optical-frame origin).
    n = jnp.where(jnp.sum(n * to_sensor, -1, keepdims=True) < 0, -n, n)
    points = p.reshape(-1, 3) @ rot.T + origin
    normals = n.reshape(-1, 3) @ rot.T
    valid = ok.reshape(-1)
    return DepthView(origin=origin, points=jnp.where(valid[:, None], points, origin),
                     normals=jnp.where(valid[:, None], normals, 0.0), valid=valid)


_depth_to_view_jit = jax.jit(_depth_to_view, static_argnames=("camera",))


def depth_to_view(depth: np.ndarray | Array, camera: CameraSpec) -> DepthView:
    """World-frame point cloud of a depth image.

    Args:
      depth: ``[h, w]`` depth along the optical axis (m); non-finite or non-positive pixels
        are invalid.
      camera: the camera that took it (``h, w = camera.image_shape``).
    Returns:
      ``DepthView`` with ``N = h * w`` entries in row-major pixel order: ``points [N, 3]``
      (m, world), ``normals [N, 3]`` (unit, world, towards the sensor) estimated from the
      cross product of image-space tangents (one-sided differences that avoid depth jumps;
      the reversed viewing ray where a pixel has no usable neighbours), ``valid [N]``,
      ``origin [3]`` = camera position.
    """
    shape = camera.image_shape
    if np.shape(depth) != shape:
        raise ValueError(f"depth_to_view: depth has shape {np.shape(depth)}, the camera "
                         f"renders {shape}")
    return _depth_to_view_jit(jnp.asarray(depth, jnp.float32), camera)


def capture(scene: Scene, model: mujoco.MjModel | None = None, *, key: Array,
            data: mujoco.MjData | None = None) -> DepthView:
    """Render the scene's depth camera, apply its noise model, return the point cloud.

    Args:
      scene: the scene (camera settings, and the model to build if ``model`` is None).
      model: a compiled model of the scene (e.g. with the robot attached); built if None.
      key: PRNG key for the noise.
      data: the state to render; default: a fresh ``MjData`` at the model's initial pose.
    """
    if model is None:
        model = build_model(scene)
    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
    cam = scene.camera
    depth, incidence = render_depth(model, data, cam, with_incidence=True)
    if cam.noise:
        depth = kinect_noise(depth, key=key, incidence=incidence, dropout=cam.dropout,
                             grazing_deg=cam.grazing_deg, quantize=cam.quantize)
    return depth_to_view(depth, cam)


def object_of_geom(model: mujoco.MjModel, n_objects: int) -> np.ndarray:
    """``[ngeom + 1]`` int32: the scene object (``0 .. K-1``) each geom belongs to, -1 for
    every other geom (table, robot); the last entry (index -1) is -1 for "no geom"."""
    out = np.full(model.ngeom + 1, -1, np.int32)
    for k in range(n_objects):
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, object_body(k))
        if body < 0:
            raise ValueError(f"model has no body {object_body(k)!r} for object {k} "
                             f"(nbpe.scene.build_spec)")
        out[:-1][model.geom_bodyid == body] = k
    return out


def segment_view(view: DepthView, truth: np.ndarray, n_objects: int, *,
                 table_z: float = 0.0, table_crop: float = 0.005, link_radius: float = 0.012,
                 min_points: int = 20) -> np.ndarray:
    """One object label per point of a view of several objects on a table.

    Segmentation is geometric: points within ``table_crop`` of the known table plane
    ``z = table_z`` (or below it) are table; the rest are linked when closer than
    ``link_radius`` (``cKDTree.query_pairs``) and split into connected components
    (``scipy.sparse.csgraph``); components of fewer than ``min_points`` points are dropped as
    clutter. **Simulation shortcut:** each component is then *named* (matched to one of the known
    objects) by the majority of ``truth``, the ray caster's per-pixel object ids
    (:func:`capture_objects`), standing in for an object recogniser; the ids never split or
    merge components. Objects whose views touch (closer than ``link_radius``) therefore fall
    into one component and only the majority object gets it; the other gets no points.

    Args:
      view: ``N`` points (world frame).
      truth: ``[N]`` int, the object each pixel's ray hit (-1: table, robot or nothing).
      n_objects: number of objects ``K``.
      table_z, table_crop: table plane height and the band above it that counts as table (m).
      link_radius: largest gap (m) inside one object's points.
      min_points: smallest component kept.
    Returns:
      ``[N]`` int32: object index ``0 .. K-1`` of each point, -1 for table, clutter and
      invalid points.
    """
    pts = np.asarray(view.points, np.float64)
    truth = np.asarray(truth).reshape(-1)
    if truth.shape != (pts.shape[0],):
        raise ValueError(f"segment_view: truth must be [N] = [{pts.shape[0]}], got "
                         f"{truth.shape}")
    if not link_radius > 0:
        raise ValueError(f"segment_view: link_radius must be positive, got {link_radius}")
    keep = np.asarray(view.valid, bool) & np.all(np.isfinite(pts), axis=1)
    keep &= pts[:, 2] > table_z + table_crop
    idx = np.flatnonzero(keep)
    labels = np.full(pts.shape[0], -1, np.int32)
    if idx.size == 0:
        return labels
    pairs = cKDTree(pts[idx]).query_pairs(link_radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(idx.size, idx.size))
    n_comp, comp = connected_components(graph, directed=False)
    for c in range(n_comp):
        members = idx[comp == c]
        if members.size < min_points:
            continue
        ids = truth[members]
        ids = ids[(ids >= 0) & (ids < n_objects)]
        if ids.size == 0:
            continue
        labels[members] = int(np.bincount(ids, minlength=n_objects).argmax())
    return labels


def object_view(view: DepthView, labels: Array | np.ndarray, k: int) -> DepthView:
    """The view with only object ``k``'s points valid (``labels`` from :func:`segment_view`);
    same ``N``, so every object's view has the same static shape."""
    mask = jnp.asarray(view.valid, bool) & (jnp.asarray(labels) == k)
    return DepthView(origin=view.origin, points=jnp.where(mask[:, None], view.points,
                                                          view.origin),
                     normals=jnp.where(mask[:, None], view.normals, 0.0), valid=mask)


def capture_objects(scene: Scene, model: mujoco.MjModel | None = None, *, key: Array,
                    data: mujoco.MjData | None = None, table_crop: float = 0.005,
                    link_radius: float = 0.012, min_points: int = 20
                    ) -> tuple[DepthView, np.ndarray]:
    """:func:`capture` plus one object label per point (:func:`segment_view`).

    The same ray cast and the same noise as :func:`capture` (same ``key``, same view); the
    per-pixel object ids of the noise-free cast name the components (the simulation shortcut
    documented in :func:`segment_view`).

    Returns:
      ``(view, labels [N] int32)``: object index per point, -1 for table, clutter, invalid.
    """
    if model is None:
        model = build_model(scene)
    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
    cam = scene.camera
    depth, incidence, geomid = _cast(model, data, cam, (1, 1, 0, 0, 0, 0))
    if cam.noise:
        depth = kinect_noise(depth, key=key, incidence=incidence, dropout=cam.dropout,
                             grazing_deg=cam.grazing_deg, quantize=cam.quantize)
    view = depth_to_view(depth, cam)
    truth = object_of_geom(model, scene.n_objects)[geomid.reshape(-1)]
    labels = segment_view(view, truth, scene.n_objects, table_crop=table_crop,
                          link_radius=link_radius, min_points=min_points)
    return view, labels


def load_cloud(path: str | os.PathLike, *, origin, k: int = 12) -> DepthView:
    """Load a measured point cloud with its sensor origin.

    Formats: PLY (ASCII or binary, via trimesh; vertex positions are used, faces ignored), PCD
    (ASCII ``DATA ascii`` only; parsed here), XYZ/TXT (one point per line, the first three
    whitespace- or comma-separated columns; ``#`` comments).

    Points with a NaN or inf coordinate are kept as ``valid = False`` (the count is logged).
    Normals are estimated by PCA over the ``k`` nearest valid neighbours
    (``scipy.spatial.cKDTree``) and oriented towards ``origin``.

    Args:
      path: the file.
      origin: ``[3]`` sensor position (m), same frame as the points.
      k: neighbours for the normal estimate (>= 3).
    Returns:
      ``DepthView`` with ``N`` = number of points in the file.
    Raises:
      SensingError: missing/unreadable file, no points, or no finite point.
    """
    path = pathlib.Path(path)
    where = f"point cloud {str(path)!r}"
    origin = np.asarray(origin, np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise SensingError(f"{where}: origin must be 3 finite numbers, got {origin.tolist()}")
    if k < 3:
        raise SensingError(f"{where}: k must be >= 3 neighbours, got {k}")
    if not path.is_file():
        raise SensingError(f"{where}: file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".ply":
            import trimesh

            with open(path, "rb") as f:
                pts = trimesh.exchange.ply.load_ply(f)["vertices"]
        elif suffix == ".pcd":
            pts = _read_pcd(path)
        elif suffix in (".xyz", ".txt"):
            text = path.read_text(encoding="utf-8").replace(",", " ")
            with warnings.catch_warnings():  # an empty file is reported below, not warned
                warnings.simplefilter("ignore", UserWarning)
                pts = np.loadtxt(io.StringIO(text), comments="#", ndmin=2, dtype=np.float64)
            if pts.size and pts.shape[1] < 3:
                raise ValueError(f"need 3 columns, found {pts.shape[1]}")
            pts = pts[:, :3] if pts.size else np.zeros((0, 3))
        else:
            raise SensingError(f"{where}: unsupported type {suffix!r} "
                               f"(use one of {', '.join(CLOUD_SUFFIXES)})")
        pts = np.asarray(pts, np.float64).reshape(-1, 3)  # ragged rows of a truncated file
    except SensingError:
        raise
    except Exception as exc:  # noqa: BLE001 - any parser failure means "unreadable"
        raise SensingError(f"{where}: cannot read ({exc})") from exc
    if len(pts) == 0:
        raise SensingError(f"{where}: contains no points")
    valid = np.all(np.isfinite(pts), axis=1)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise SensingError(f"{where}: none of its {len(pts)} points is finite")
    if n_valid < len(pts):
        log.info("%s: %d of %d points are not finite (valid=False)", where,
                 len(pts) - n_valid, len(pts))
    normals = np.zeros_like(pts)
    normals[valid] = _pca_normals(pts[valid], origin, k)
    pts = np.where(valid[:, None], pts, origin)
    return DepthView(origin=jnp.asarray(origin, jnp.float32), points=jnp.asarray(pts, jnp.float32),
                     normals=jnp.asarray(normals, jnp.float32), valid=jnp.asarray(valid))


def _pca_normals(pts: np.ndarray, origin: np.ndarray, k: int) -> np.ndarray:
    """Unit normals ``[n, 3]``: smallest principal axis of each point's k-neighbourhood,
    oriented towards ``origin``; the direction to ``origin`` where there are < 3 points."""
    to_origin = origin - pts
    to_origin /= np.maximum(np.linalg.norm(to_origin, axis=1, keepdims=True), 1e-12)
    if len(pts) < 3:
        return to_origin
    kk = min(k, len(pts))
    _, idx = cKDTree(pts).query(pts, k=kk)
    nb = pts[idx] - pts[idx].mean(axis=1, keepdims=True)  # [n, k, 3]
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = vecs[:, :, 0]
    flip = np.sum(normals * to_origin, axis=1) < 0
    return np.where(flip[:, None], -normals, normals)


def _read_pcd(path: pathlib.Path) -> np.ndarray:
    """x, y, z columns ``[n, 3]`` of an ASCII PCD file (PCL's format, version 0.7)."""
    lines = path.read_text(encoding="utf-8").splitlines()
    header: dict[str, list[str]] = {}
    body = 0
    for i, line in enumerate(lines):
        parts = line.strip().split()
        if not parts or parts[0].startswith("#"):
            continue
        header[parts[0].upper()] = parts[1:]
        if parts[0].upper() == "DATA":
            body = i + 1
            break
    else:
        raise ValueError("no DATA line in the PCD header")
    if header["DATA"][:1] != ["ascii"]:
        raise ValueError(f"DATA {' '.join(header['DATA'])} is not supported, only 'ascii' "
                         "(convert with pcl_convert_pcd_ascii_binary)")
    fields = header.get("FIELDS", [])
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    if len(counts) != len(fields):
        raise ValueError("FIELDS and COUNT have different lengths")
    offsets = np.concatenate([[0], np.cumsum(counts)])
    try:
        cols = [int(offsets[fields.index(c)]) for c in ("x", "y", "z")]
    except ValueError as exc:
        raise ValueError(f"FIELDS {fields} lack x, y or z") from exc
    text = "\n".join(lines[body:])
    if not text.strip():
        return np.zeros((0, 3))
    table = np.loadtxt(io.StringIO(text), ndmin=2, dtype=np.float64)
    if table.shape[1] != int(offsets[-1]):
        raise ValueError(f"data rows have {table.shape[1]} values, the header declares "
                         f"{int(offsets[-1])}")
    data = table[:, cols]
    declared = header.get("POINTS")
    if declared and int(declared[0]) != len(data):
        raise ValueError(f"POINTS says {declared[0]} but {len(data)} rows follow")
    return data
