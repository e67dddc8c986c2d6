"""Measured input in nbpe's frames: camera poses checked for rigidity, clouds and depth
images read into world-frame views, the table plane (given or fitted by RANSAC) and the table
frame nbpe computes in, and the checks that catch a wrong frame or unit.

Frames: a cloud is given in the camera's optical frame (OpenCV: z forward, x right, y down)
with ``camera_pose`` (the optical frame's pose in the world), or in the world frame. The table
plane defines the *table frame* (table top z = 0, z up): :func:`table_from_world`.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any, Literal

import numpy as np

from nbpe.state import StateError

_MAX_RANGE_M = 20.0
"""A measured point farther than this (median over the cloud) from the camera is taken for a
cloud in millimetres: depth cameras see up to ~10 m."""

_RIGID_TOL = 1e-3
"""Tolerance of the rigidity checks: ``|R^T R - I|``, ``|det R - 1|``, ``| |q| - 1 |``."""

_MIN_OBJECT_POINTS = 10
"""Fewest cloud points above the table inside the grid box that ``estimate`` accepts."""



# ------------------------------------------------------------------ poses and frames


def pose_matrix(text_or_values: Any, *, what: str = "camera pose") -> np.ndarray:
    """``[4, 4]`` rigid transform from 7 numbers ``x,y,z,qw,qx,qy,qz`` (a comma-separated
    string or a sequence) or a 4x4 matrix (a sequence, or a ``.npy``/``.txt``/``.json`` file
    of 16 or 7 numbers). ``StateError`` unless finite and rigid: a quaternion of norm 1, or
    ``R^T R = I``, ``det R = 1`` and last row ``0 0 0 1`` (to :data:`_RIGID_TOL`)."""
    value = text_or_values
    if isinstance(value, str | pathlib.Path) and pathlib.Path(value).suffix.lower() in (
            ".npy", ".txt", ".json"):
        path = pathlib.Path(value)
        if not path.is_file():
            raise StateError(f"{what} {str(path)!r}: file not found")
        try:
            if path.suffix.lower() == ".npy":
                value = np.load(path, allow_pickle=False)
            elif path.suffix.lower() == ".json":
                value = json.loads(path.read_text(encoding="utf-8"))
            else:
                value = np.loadtxt(path, ndmin=1).ravel()
        except (OSError, ValueError) as exc:
            raise StateError(f"{what} {str(path)!r}: cannot read ({exc})") from exc
    elif isinstance(value, str):
        try:
            value = [float(v) for v in value.replace(" ", "").split(",") if v]
        except ValueError:
            raise StateError(f"{what}: expected 7 comma-separated numbers x,y,z,qw,qx,qy,qz "
                             f"or a 4x4 matrix file, got {value!r}") from None
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise StateError(f"{what}: not numbers") from None
    if not np.all(np.isfinite(arr)):
        raise StateError(f"{what}: has NaN or infinite entries")
    if arr.size == 7:
        q = arr.ravel()[3:]
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > _RIGID_TOL:
            raise StateError(f"{what}: quaternion (qw, qx, qy, qz) has norm {norm:.6g}, not 1: "
                             "not a rotation")
        return _pose7_to_matrix(arr.ravel())
    if arr.size != 16:
        raise StateError(f"{what}: expected 7 numbers or a 4x4 matrix, got {arr.size} numbers")
    m = arr.reshape(4, 4)
    r = m[:3, :3]
    ortho = float(np.abs(r.T @ r - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if ortho > _RIGID_TOL or abs(det - 1.0) > _RIGID_TOL or \
            not np.allclose(m[3], [0, 0, 0, 1], atol=_RIGID_TOL):
        raise StateError(f"{what}: not a rigid transform (|R^T R - I| = {ortho:.3g}, det R = "
                         f"{det:.4g}, last row {m[3].tolist()}); give a rotation + translation")
    return m


def _pose7_to_matrix(p: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(p[3:], np.float64) / np.linalg.norm(p[3:])
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = p[:3]
    return m


def matrix_to_pose7(m: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(m[:3, :3], np.float64).ravel())
    return np.concatenate([m[:3, 3], q])


def fit_table_plane(points: np.ndarray, *, seed: int = 0, threshold: float = 0.005,
                    iterations: int = 256) -> tuple[np.ndarray, float, float]:
    """The dominant plane of ``points [N, 3]`` by RANSAC (3-point samples, inliers within
    ``threshold`` m, least-squares refit on the inliers): ``(n [3] unit, d, inlier
    fraction)`` with ``n . x + d = 0``. Deterministic for a seed."""
    pts = np.asarray(points, np.float64)
    if len(pts) < 3:
        raise StateError(f"table plane: {len(pts)} points are too few to fit a plane")
    rng = np.random.default_rng(seed)
    sample = pts if len(pts) <= 20_000 else pts[rng.choice(len(pts), 20_000, replace=False)]
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        count = int(np.sum(np.abs(sample @ n - n @ a) < threshold))
        if count > best_count:
            best, best_count = (n, -float(n @ a)), count
    if best is None:
        raise StateError("table plane: the points are collinear; no plane fits")
    n, d = best
    inl = pts[np.abs(pts @ n + d) < threshold]
    centre = inl.mean(0)
    _, _, vt = np.linalg.svd(inl - centre, full_matrices=False)
    n = vt[2] * np.sign(vt[2] @ n)
    d = -float(n @ centre)
    frac = float(np.mean(np.abs(pts @ n + d) < threshold))
    return n, d, frac


def table_from_world(normal: Any, offset: float, origin: Any) -> np.ndarray:
    """``[4, 4]`` transform into the table frame of the plane ``normal . x + offset = 0``: the
    smallest rotation taking the normal (flipped to the side of ``origin``, the camera) to +z,
    and the shift that puts the plane at z = 0. The identity for the plane z = 0."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    d = float(offset) / float(np.linalg.norm(normal))
    if n @ np.asarray(origin, np.float64) + d < 0:
        n, d = -n, -d
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(n, z)
    s, c = float(np.linalg.norm(axis)), float(n @ z)
    if s < 1e-12:
        if c < 0:
            raise StateError("table plane: its normal points away from the camera")
        r = np.eye(3)
    else:
        k = axis / s
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        r = np.eye(3) + s * kx + (1 - c) * kx @ kx
    m = np.eye(4)
    m[:3, :3] = r
    m[2, 3] = d
    return m


def transform_view(view: Any, m: np.ndarray) -> Any:
    """``view`` with points, normals and origin mapped by the rigid ``m`` (unchanged for the
    identity, bit for bit)."""
    if np.array_equal(m, np.eye(4)):
        return view
    import jax.numpy as jnp

    r, t = m[:3, :3], m[:3, 3]
    pts = np.asarray(view.points, np.float64) @ r.T + t
    nrm = np.asarray(view.normals, np.float64) @ r.T
    origin = np.asarray(view.origin, np.float64) @ r.T + t
    return dataclasses.replace(view, points=jnp.asarray(pts, jnp.float32),
                               normals=jnp.asarray(nrm, jnp.float32),
                               origin=jnp.asarray(origin, jnp.float32))


# ------------------------------------------------------------------ reading measurements


def read_cloud_view(path: str | pathlib.Path, *, camera_pose: np.ndarray,
                    frame: Literal["camera", "world"], scale: float = 1.0) -> Any:
    """A measured cloud file as a world-frame ``DepthView``. Normals come from the file when a
    PLY has ``nx, ny, nz`` (oriented towards the camera), else by PCA
    (``nbpe.sensing.load_cloud``). Rows with NaN are kept as invalid points (a depth camera's
    missing returns); a point with only some coordinates NaN is refused."""
    import jax.numpy as jnp

    from nbpe import sensing

    path = pathlib.Path(path)
    origin_cam = np.zeros(3) if frame == "camera" else camera_pose[:3, 3]
    view = sensing.load_cloud(path, origin=origin_cam)
    raw = np.asarray(view.points, np.float64)
    valid = np.asarray(view.valid)
    normals = np.asarray(view.normals)
    if path.suffix.lower() == ".ply":
        normals, raw, valid = _ply_normals(path, normals, raw, valid)
    if scale != 1.0:
        raw = raw * scale
    _check_scale(raw[valid], origin_cam, path)
    if scale != 1.0 or path.suffix.lower() == ".ply":
        view = dataclasses.replace(
            view, points=jnp.asarray(np.where(valid[:, None], raw, origin_cam), jnp.float32),
            normals=jnp.asarray(normals, jnp.float32), valid=jnp.asarray(valid))
    return transform_view(view, camera_pose) if frame == "camera" else view


def write_cloud_ply(path: str | pathlib.Path, view: Any) -> pathlib.Path:
    """Write a ``DepthView`` as a binary PLY with ``x y z nx ny nz`` (float32, its frame):
    every entry in order, invalid ones as NaN points, so :func:`read_cloud_view` gives back the
    same view (points, normals, valid mask) bit for bit. Written atomically."""
    from nbpe import io as nbpe_io

    valid = np.asarray(view.valid)
    pts = np.where(valid[:, None], np.asarray(view.points, np.float32), np.nan)
    nrm = np.where(valid[:, None], np.asarray(view.normals, np.float32), 0.0)
    rec = np.zeros(len(pts), dtype=[(c, "<f4") for c in ("x", "y", "z", "nx", "ny", "nz")])
    for i, c in enumerate("xyz"):
        rec[c] = pts[:, i]
        rec["n" + c] = nrm[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(pts)}\n"
              + "".join(f"property float {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz"))
              + "end_header\n").encode("ascii")
    return nbpe_io.atomic_write_bytes(path, header + rec.tobytes())


def _ply_normals(path: pathlib.Path, normals: np.ndarray, pts: np.ndarray, valid: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import trimesh

    with open(path, "rb") as f:
        data = trimesh.exchange.ply.load_ply(f)
    raw = np.asarray(data["vertices"], np.float64).reshape(-1, 3)
    partial = np.any(~np.isfinite(raw), 1) & np.any(np.isfinite(raw), 1)
    if np.any(partial):
        raise StateError(f"point cloud {str(path)!r}: {int(partial.sum())} points have some "
                         "but not all coordinates NaN (a damaged file?)")
    fn = data.get("vertex_normals")
    if fn is None or np.shape(fn) != raw.shape:
        return normals, pts, valid
    fn = np.asarray(fn, np.float64)
    ok = valid & np.all(np.isfinite(fn), 1) & (np.linalg.norm(fn, axis=1) > 0.5)
    return np.where(ok[:, None], fn, normals), pts, valid


def _check_scale(points: np.ndarray, origin: np.ndarray, path: Any) -> None:
    if not len(points):
        return
    median = float(np.median(np.linalg.norm(points - origin, axis=1)))
    if median > _MAX_RANGE_M:
        raise StateError(f"point cloud {str(path)!r}: median distance from the camera is "
                         f"{median:.4g}, which looks like millimetres (that would be "
                         f"{median / 1000:.3g} m); pass --cloud-scale 0.001")


def read_depth_view(path: str | pathlib.Path, *, camera_pose: np.ndarray,
                    intrinsics: tuple[float, float, float, float],
                    depth_scale: float | None = None) -> Any:
    """A depth image (``.npy`` of metres, or a 16-bit ``.png``) with pinhole intrinsics
    ``(fx, fy, cx, cy)`` (px) as a world-frame ``DepthView`` (normals from the image, as the
    simulated camera's). ``depth_scale``: metres per stored unit (default 0.001 for integer
    images, i.e. millimetres; 1 for floating point)."""
    from nbpe import scene as scene_mod
    from nbpe import sensing

    path = pathlib.Path(path)
    where = f"depth image {str(path)!r}"
    if not path.is_file():
        raise StateError(f"{where}: file not found")
    try:
        if path.suffix.lower() == ".npy":
            depth = np.load(path, allow_pickle=False)
        elif path.suffix.lower() == ".png":
            from PIL import Image

            with Image.open(path) as im:
                depth = np.asarray(im)
        else:
            raise StateError(f"{where}: unsupported type {path.suffix!r} (use .npy or .png)")
    except StateError:
        raise
    except Exception as exc:  # noqa: BLE001 - any reader failure means "unreadable"
        raise StateError(f"{where}: cannot read ({exc})") from exc
    if depth.ndim != 2:
        raise StateError(f"{where}: expected a single-channel [h, w] image, got {depth.shape}")
    if depth_scale is None:
        depth_scale = 0.001 if np.issubdtype(depth.dtype, np.integer) else 1.0
    z = depth.astype(np.float64) * depth_scale
    z[~(z > 0)] = np.inf  # 0 and NaN: no return
    fin = z[np.isfinite(z)]
    if fin.size == 0:
        raise StateError(f"{where}: no pixel has a depth")
    if float(np.median(fin)) > _MAX_RANGE_M:
        raise StateError(f"{where}: median depth {float(np.median(fin)):.4g} m looks like "
                         "millimetres; pass --depth-scale 0.001")
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    r = camera_pose[:3, :3]
    h, w = depth.shape
    try:
        cam = scene_mod.CameraSpec(position=tuple(camera_pose[:3, 3]),
                                   look_at=tuple(camera_pose[:3, 3] + r[:, 2]),
                                   up=tuple(-r[:, 1]), width=w, height=h, fx=fx, fy=fy, cx=cx,
                                   cy=cy, downsample=1, noise=False, max_range=1e6)
    except ValueError as exc:
        raise StateError(f"--intrinsics: {exc}") from exc
    return sensing.depth_to_view(z, cam)


def table_frame(view: Any, scene: Any, table_plane: Any, seed: int
                 ) -> tuple[np.ndarray, dict[str, Any]]:
    """``table_from_world [4, 4]`` and a summary, from ``table_plane`` (4 numbers a, b, c, d
    of ``a x + b y + c z + d = 0``) or a RANSAC fit."""
    pts = np.asarray(view.points, np.float64)[np.asarray(view.valid)]
    origin = np.asarray(view.origin, np.float64)
    if table_plane is not None:
        p = np.asarray(table_plane, np.float64).ravel()
        if p.shape != (4,) or not np.all(np.isfinite(p)) or np.linalg.norm(p[:3]) < 1e-9:
            raise StateError(f"--table-plane: expected 4 finite numbers a,b,c,d with (a,b,c) "
                             f"not zero, got {p.tolist()}")
        n, d, how = p[:3], float(p[3]), "given"
        frac = float(np.mean(np.abs(pts @ (n / np.linalg.norm(n)) + d / np.linalg.norm(n))
                             < 0.005))
    else:
        n, d, frac = fit_table_plane(pts, seed=seed)
        how = "fitted (RANSAC)"
        if frac < 0.1:
            raise StateError(f"table plane: the largest plane in the cloud holds only "
                             f"{100 * frac:.1f}% of its points; no table is visible — give "
                             "--table-plane a,b,c,d")
    m = table_from_world(n, d, origin)
    nn = n / np.linalg.norm(n)
    info = {"plane": [*map(float, nn), d / float(np.linalg.norm(n))], "source": how,
            "inlier_fraction": frac}
    return m, info


def check_object_points(view: Any, scene: Any, config: Any) -> int:
    pts = np.asarray(view.points, np.float64)[np.asarray(view.valid)]
    lo, hi = np.asarray(scene.grid_lower), np.asarray(scene.grid_upper)
    above = pts[:, 2] > config.prior.table_z + config.prior.table_crop
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    n = int(np.sum(above & inside))
    if n < _MIN_OBJECT_POINTS:
        raise StateError(
            f"cloud: {n} of its {len(pts)} points lie above the table inside the work box "
            f"{lo.tolist()} .. {hi.tolist()} m (table frame); {int(above.sum())} lie above the "
            "table anywhere. Check the camera pose (--camera-pose, --cloud-frame), the units "
            "and the scene's grid_lower/grid_upper")
    return n
