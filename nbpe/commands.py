"""The loop with a real sensor and a real robot: ``estimate``, ``plan``, ``update``.

    measured cloud --estimate--> state folder --plan--> plan-<k>.json --(your robot)-->
    outcome.json --update--> state folder (step k + 1) --plan--> ...

Each function reads and writes a state folder (:mod:`nbpe.state`) and drives the same
:class:`nbpe.Pipeline` that ``nbpe run`` drives, with the same key streams
(:func:`nbpe.episode.episode_keys`): for a cloud the simulation rendered, and the outcomes its
executor measured, the file-driven loop gives ``nbpe run``'s beliefs.

Input checks (``StateError`` or ``nbpe.sensing.SensingError``, one line each): a camera pose
that is not a rigid transform, non-finite numbers, a cloud that looks like millimetres (its
median distance from the camera is above :data:`_MAX_RANGE_M`), no table plane, no points
above the table inside the scene's grid box, an outcome that does not answer the pending plan.

Frames: the cloud is given in the camera's optical frame (OpenCV: z forward, x right, y down)
with ``camera_pose`` (the optical frame's pose in the world), or in the world frame. The table
plane (given, or fitted by RANSAC) defines the table frame nbpe computes in (table top z = 0,
z up; the scene's grid box and robot base are in it). Plans give wrist poses in both frames.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
from typing import Any, Literal

import numpy as np

from nbpe import state as state_mod
from nbpe.state import SavedState, StateError

_MAX_RANGE_M = 20.0
"""A measured point farther than this (median over the cloud) from the camera is taken for a
cloud in millimetres: depth cameras see up to ~10 m."""

_RIGID_TOL = 1e-3
"""Tolerance of the rigidity checks: ``|R^T R - I|``, ``|det R - 1|``, ``| |q| - 1 |``."""

_MIN_OBJECT_POINTS = 10
"""Fewest cloud points above the table inside the grid box that ``estimate`` accepts."""

PLAN_FORMAT = "nbpe-plan"
OUTCOME_FORMAT = "nbpe-outcome"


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


def _matrix_to_pose7(m: np.ndarray) -> np.ndarray:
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


def _transform_view(view: Any, m: np.ndarray) -> Any:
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
    return _transform_view(view, camera_pose) if frame == "camera" else view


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


def _table_frame(view: Any, scene: Any, table_plane: Any, seed: int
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


def _check_object_points(view: Any, scene: Any, config: Any) -> int:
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


# ------------------------------------------------------------------ estimate


def estimate(out: str | pathlib.Path, *, scene: Any, config: Any, seed: int, view: Any,
             table_plane: Any = None, inputs: dict[str, Any] | None = None,
             figures: bool = True) -> SavedState:
    """The prior belief of ``scene``'s object from a measured world-frame ``view``, written
    as a new state folder ``out`` (step 0).

    The view is moved into the table frame (``table_plane``, or fitted), checked (points above
    the table inside the grid box), integrated into the occupancy grid, and the prior of eq. 1
    sampled with the key ``nbpe run`` uses for the seed (:func:`nbpe.episode.episode_keys`).
    Writes the belief, the best pose (in both frames), the spread and (``figures``)
    ``belief.png``. Returns the saved state."""
    from nbpe import belief as belief_mod
    from nbpe import episode
    from nbpe import scene as scene_mod
    from nbpe.pipeline import LoopState, Pipeline

    out = pathlib.Path(out)
    if (out / state_mod.STATE_FILE).exists():
        raise StateError(f"--out {str(out)!r}: already holds a state; give a new or empty "
                         "folder")
    t_tw, table = _table_frame(view, scene, table_plane, seed)
    view = _transform_view(view, t_tw)
    n_obj = _check_object_points(view, scene, config)
    pipe = Pipeline.from_scene(scene, config, seed=seed)
    _, k_prior, _, _ = episode.episode_keys(seed)
    log_odds, _ = pipe.integrate(view)
    b = pipe.prior_belief(view, log_odds, key=k_prior)
    world_from_table = _matrix_to_pose7(np.linalg.inv(t_tw))
    summary = _belief_summary(pipe, LoopState(belief=b, log_odds=log_odds), world_from_table)
    summary.update(table=table, object_points=n_obj, inputs=inputs or {})
    saved = state_mod.create(out, scene_dict=scene_mod.scene_to_dict(scene),
                             config_dict=state_mod.config_to_dict(config), seed=seed,
                             world_from_table=world_from_table, poses=b.poses, log_w=b.log_w,
                             log_odds=log_odds, estimate=summary)
    cloud = np.asarray(view.points)[np.asarray(view.valid)]
    from nbpe import io as nbpe_io

    nbpe_io.atomic_write_bytes(out / "cloud.npy", _npy_bytes(cloud.astype(np.float32)))
    if figures:
        from nbpe import report

        w = np.exp(np.asarray(b.log_w, np.float64))
        report.plot_belief_cloud(out / "belief.png", _crop(cloud, scene),
                                 np.asarray(pipe.world.surfaces[0].points),
                                 np.asarray(b.poses), w,
                                 title=f"prior belief: H = {config.n_hypotheses}, entropy "
                                       f"{float(belief_mod.entropy(b)):.2f} nats")
    return saved


def _crop(cloud: np.ndarray, scene: Any) -> np.ndarray:
    lo, hi = np.asarray(scene.grid_lower), np.asarray(scene.grid_upper)
    return cloud[np.all((cloud >= lo) & (cloud <= hi), axis=1)]


def _npy_bytes(arr: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _belief_summary(pipe: Any, state: Any, world_from_table: np.ndarray) -> dict[str, Any]:
    """Best pose (table and world frame), entropy, ESS, spread of a loop state."""
    from nbpe import belief as belief_mod
    from nbpe import se3

    b = state.belief
    best = np.asarray(belief_mod.best_pose(b), np.float64)
    best_world = np.asarray(se3.pose_compose(np.asarray(world_from_table, np.float32),
                                             np.asarray(best, np.float32)), np.float64)
    spread = belief_mod.pose_spread(b, pipe.world.symmetries[0])
    return {"best_pose_table": best.tolist(), "best_pose_world": best_world.tolist(),
            "entropy_nats": float(belief_mod.entropy(b)),
            "effective_sample_size": float(belief_mod.effective_sample_size(b)),
            "alive_hypotheses": int(np.sum(np.isfinite(np.asarray(b.log_w)))),
            "spread": _plain(spread)}


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    arr = np.asarray(obj)
    return arr.item() if arr.ndim == 0 else arr.tolist()


# ------------------------------------------------------------------ restore, plan, update


def restore(saved: SavedState) -> tuple[Any, Any]:
    """``(Pipeline, LoopState)`` of a saved state: the pipeline of its scene, configuration
    and seed, the belief rebuilt from its poses (the cells ``J(x)`` are a function of them)
    with the stored weights exactly."""
    import jax.numpy as jnp

    from nbpe import belief as belief_mod
    from nbpe.pipeline import LoopState, Pipeline

    pipe = Pipeline.from_scene(saved.scene(), saved.config(), seed=saved.seed)
    b = belief_mod.make_belief(jnp.asarray(saved.poses), jnp.asarray(saved.log_w),
                               pipe.world.collisions[0], pipe.world.spec)
    b = dataclasses.replace(b, log_w=jnp.asarray(saved.log_w))
    if int(np.size(saved.log_odds)) != pipe.world.spec.num_cells:
        raise StateError(f"state folder {str(saved.folder)!r}: its grid has "
                         f"{np.size(saved.log_odds)} cells, the scene's "
                         f"{pipe.world.spec.num_cells}")
    return pipe, LoopState(belief=b, log_odds=jnp.asarray(saved.log_odds))


@dataclasses.dataclass(frozen=True)
class PlannedAction:
    """What :meth:`nbpe.Pipeline.update` reads of a plan: the action (``nbpe.types.Actions``
    without the leading axis) and ``predicted_stop [H]`` (each hypothesis' stop waypoint)."""

    action: Any
    predicted_stop: Any


_ACTION_FIELDS = ("primitive", "wrist", "sigma", "q_arm", "valid")


def plan_id(fingerprint: str, step: int, arrays: dict[str, np.ndarray]) -> str:
    """16 hex digits naming a plan: a hash of the state's fingerprint, the step and the
    action's arrays."""
    h = hashlib.sha256(f"{fingerprint}:{step}".encode())
    for name in sorted(arrays):
        h.update(np.ascontiguousarray(arrays[name]).tobytes())
    return h.hexdigest()[:16]


def plan_document(pipe: Any, plan: Any, *, world_from_table: Any, step: int, pid: str,
                  entropy: float) -> dict[str, Any]:
    """The JSON a robot driver executes: per waypoint the wrist pose (world and table frame),
    the synergy value and the arm's IK joints; the primitive, the stop rule's thresholds, the
    predicted stop distribution (index ``T``: the action completes) and the expected gain."""
    from nbpe import se3

    a = plan.action
    wrist = np.asarray(a.wrist, np.float32)
    t_w = np.asarray(world_from_table, np.float32)
    wrist_world = np.asarray(se3.pose_compose(np.broadcast_to(t_w, wrist.shape), wrist))
    cfg = pipe.config.execute
    p_stop = plan.stop_distribution
    t_n = int(wrist.shape[0])
    return {
        "format": PLAN_FORMAT, "version": state_mod.FORMAT_VERSION, "plan_id": pid,
        "step": int(step), "primitive": plan.primitive, "n_waypoints": t_n,
        "expected_gain_nats": plan.expected_gain, "belief_entropy_nats": float(entropy),
        "converged": bool(entropy < pipe.config.entropy_threshold),
        "actions_left": max(int(pipe.config.max_actions) - int(step), 0),
        "valid": bool(np.asarray(a.valid)), "n_valid_candidates": int(plan.n_valid),
        "frames": {"wrist_pose": "world (the robot's) frame: x, y, z (m), qw, qx, qy, qz",
                   "wrist_pose_table": "table frame (table top z = 0), the planner's",
                   "arm_joints": "the built-in 7-joint arm, rad, base at the scene's "
                                 "robot_base (table frame)",
                   "synergy": "hand synergy (motor) value, 0 open .. 1 closed"},
        "waypoints": [{"index": t, "wrist_pose": wrist_world[t].tolist(),
                       "wrist_pose_table": wrist[t].tolist(),
                       "synergy": float(np.asarray(a.sigma)[t]),
                       "arm_joints": np.asarray(a.q_arm)[t].tolist()} for t in range(t_n)],
        "stop_rule": {"wrench_threshold_N": cfg.wrench_threshold, "lambda_m": cfg.lam,
                      "joint_offset_threshold": cfg.q_thres, "joint_sigma_rad": cfg.joint_sigma},
        "predicted_stop": {"probability": [float(v) for v in p_stop],
                           "most_likely_waypoint": int(np.argmax(p_stop)),
                           "never_stops_index": t_n},
        "outcome": {"format": OUTCOME_FORMAT, "plan_id": pid,
                    "stop_time": "waypoint of the stop in [0, T]; T if the action completed",
                    "reason": "completed | wrench | joint_offset",
                    "q_arm": "[T][7] measured arm joints per waypoint up to the stop (null "
                             "after it)",
                    "q_hand": "optional [T][NJ] measured hand joints (default: the nominal "
                              "synergy posture)",
                    "cloud": "optional path of a new cloud (same frame and camera as the "
                             "first)"},
    }


def plan_step(folder: str | pathlib.Path, *, out: str | pathlib.Path | None = None
              ) -> dict[str, Any]:
    """Plan the next action of the state in ``folder``: sample and score candidates with the
    key stream of ``nbpe run``'s step ``k``, choose by the configured planner, commit the plan
    (``plan-<k>.json``/``.npz``; a plan already pending is replaced) and, with ``out``, also
    write the JSON there. Returns the plan document."""
    import jax

    from nbpe import belief as belief_mod
    from nbpe import episode

    saved = state_mod.load(folder)
    pipe, loop = restore(saved)
    _, _, k_plan, k_choose = episode.episode_keys(saved.seed)
    k = saved.step
    plan = pipe.plan(loop, key=jax.random.fold_in(k_plan, k),
                     choice_key=jax.random.fold_in(k_choose, k))
    if plan.n_valid == 0:
        raise StateError(f"state folder {str(saved.folder)!r}: no candidate action is valid "
                         "(reachable and collision-free) at this step")
    arrays = {name: np.asarray(getattr(plan.action, name)) for name in _ACTION_FIELDS}
    arrays["predicted_stop"] = np.asarray(plan.predicted_stop)
    pid = plan_id(saved.meta["fingerprint"], k, arrays)
    doc = plan_document(pipe, plan, world_from_table=saved.world_from_table, step=k, pid=pid,
                        entropy=float(belief_mod.entropy(loop.belief)))
    state_mod.save_plan(saved, doc, arrays)
    if out is not None:
        from nbpe import io as nbpe_io

        nbpe_io.atomic_write_json(out, doc)
    return doc


def outcome_document(plan_doc: dict[str, Any], outcome: Any) -> dict[str, Any]:
    """The outcome JSON for ``plan_doc`` from an :class:`nbpe.Outcome` (what a robot driver
    writes; rows after the stop become null)."""
    t = int(outcome.stop_time)

    def rows(a: np.ndarray) -> list[Any]:
        a = np.asarray(a, np.float64)
        return [a[i].tolist() if i <= t and np.all(np.isfinite(a[i])) else None
                for i in range(len(a))]

    return {"format": OUTCOME_FORMAT, "plan_id": plan_doc["plan_id"], "stop_time": t,
            "reason": str(outcome.reason), "q_arm": rows(outcome.q_arm),
            "q_hand": rows(outcome.q_hand)}


def _outcome_from_document(doc: dict[str, Any], arrays: dict[str, np.ndarray], pipe: Any,
                           where: str) -> Any:
    from nbpe import robot
    from nbpe.pipeline import Outcome

    t_n = int(arrays["q_arm"].shape[0])
    n_hand = int(np.shape(pipe.world.params.E)[0])
    for key in ("stop_time", "reason", "q_arm"):
        if key not in doc:
            raise StateError(f"{where}: lacks {key!r}")
    try:
        stop = int(doc["stop_time"])
    except (TypeError, ValueError):
        raise StateError(f"{where}: stop_time must be an integer, got "
                         f"{doc['stop_time']!r}") from None

    def matrix(name: str, width: int) -> np.ndarray:
        rows = doc[name]
        if not isinstance(rows, list) or not rows or len(rows) > t_n:
            raise StateError(f"{where}: {name} must be a list of 1 to T = {t_n} rows")
        out = np.full((t_n, width), np.nan)
        for i, row in enumerate(rows):
            if row is None:
                continue
            try:
                r = np.asarray(row, np.float64)
            except (TypeError, ValueError):
                raise StateError(f"{where}: {name}[{i}] is not numbers") from None
            if r.shape != (width,):
                raise StateError(f"{where}: {name}[{i}] has {r.size} values, expected {width}")
            out[i] = r
        return out

    q_arm = matrix("q_arm", 7)
    if doc.get("q_hand") is None:
        import jax.numpy as jnp

        q_hand = np.asarray(robot.hand_posture(pipe.world.params,
                                               jnp.asarray(arrays["primitive"]),
                                               jnp.asarray(arrays["sigma"])), np.float64)
    else:
        q_hand = matrix("q_hand", n_hand)
    return Outcome(stop_time=stop, reason=str(doc["reason"]), q_arm=q_arm, q_hand=q_hand)


def _actions(arrays: dict[str, np.ndarray]) -> Any:
    import jax.numpy as jnp

    from nbpe.types import Actions

    return Actions(**{name: jnp.asarray(arrays[name]) for name in _ACTION_FIELDS})


def update_step(folder: str | pathlib.Path, outcome: str | pathlib.Path | dict[str, Any], *,
                cloud_view: Any = None, _before_commit: Any = None) -> SavedState:
    """Fold the robot's measured ``outcome`` (a dict or a JSON file: the pending plan's id,
    stop waypoint and reason, the measured joints) into the state in ``folder``: eqs. 8-9's
    Bayes update and pruning (:meth:`nbpe.Pipeline.update`), then, with ``cloud_view`` (a
    world-frame ``DepthView``) or the outcome's ``"cloud"``, the new view's free-space evidence.
    Commits step ``k + 1`` (``StateError`` for a stale or malformed outcome or a belief every
    hypothesis of which the outcome contradicts; the state is then unchanged)."""
    from nbpe import belief as belief_mod
    from nbpe.pipeline import realised_gain

    saved = state_mod.load(folder)
    where = "outcome"
    if not isinstance(outcome, dict):
        where = f"outcome {str(outcome)!r}"
        try:
            outcome = json.loads(pathlib.Path(outcome).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise StateError(f"{where}: cannot read ({exc})") from exc
        if not isinstance(outcome, dict):
            raise StateError(f"{where}: expected a JSON object")
    doc, arrays = state_mod.load_plan(saved)
    pending = saved.pending_plan
    if outcome.get("plan_id") != pending["id"]:
        raise StateError(f"{where}: answers plan {outcome.get('plan_id')!r}, but the state "
                         f"waits for plan {pending['id']!r} (step {saved.step}); a stale or "
                         "mixed-up outcome is not applied")
    pipe, loop = restore(saved)
    out = _outcome_from_document(outcome, arrays, pipe, where)
    planned = PlannedAction(action=_actions(arrays), predicted_stop=arrays["predicted_stop"])
    try:
        new = pipe.update(loop, planned, out)
    except ValueError as exc:
        raise StateError(f"{where}: {exc}") from exc
    if cloud_view is None and outcome.get("cloud"):
        inputs = saved.meta["estimate"].get("inputs", {})
        pose = pose_matrix(inputs.get("camera_pose_matrix", np.eye(4).tolist()))
        cloud_view = read_cloud_view(outcome["cloud"], camera_pose=pose,
                                     frame=inputs.get("cloud_frame", "world"),
                                     scale=float(inputs.get("cloud_scale", 1.0)))
    if cloud_view is not None:
        new = _fold_view(pipe, new, cloud_view, saved)
    try:
        belief_mod.check_belief(new.belief)
    except belief_mod.BeliefCollapsed:
        raise StateError(f"{where}: contradicts every hypothesis of the belief (stop "
                         f"{out.stop_time}, {out.reason}); the state is unchanged at step "
                         f"{saved.step}: re-estimate from a new cloud") from None
    summary = _belief_summary(pipe, new, saved.world_from_table)
    record = {"step": saved.step, "plan_id": pending["id"], "primitive": doc["primitive"],
              "expected_gain_nats": doc["expected_gain_nats"], "stop_time": out.stop_time,
              "reason": out.reason, "n_waypoints": doc["n_waypoints"],
              "realised_gain_nats": realised_gain(new.belief.log_w, loop.belief.log_w),
              "new_cloud": cloud_view is not None, **summary}
    return state_mod.save_update(saved, poses=new.belief.poses, log_w=new.belief.log_w,
                                 log_odds=new.log_odds, record=record,
                                 _before_commit=_before_commit)


def _fold_view(pipe: Any, state: Any, view: Any, saved: SavedState) -> Any:
    """Integrate a new world-frame view into the grid and reweight the belief by the change
    of the free-space evidence it brings (eqs. 2-3 for that view alone)."""
    import jax.numpy as jnp

    from nbpe import belief as belief_mod
    from nbpe.pipeline import LoopState

    t_tw = np.linalg.inv(pose_matrix(saved.world_from_table, what="world_from_table"))
    view = _transform_view(view, t_tw)
    log_odds, _ = pipe.integrate(view, state.log_odds)
    sensor = pipe.config.sensor
    delta = (belief_mod.occupancy_log_ratio(log_odds, sensor)
             - belief_mod.occupancy_log_ratio(state.log_odds, sensor))
    b = state.belief
    g = delta.shape[0]
    ok = (b.cells >= 0) & (b.cells < g)
    lik = jnp.sum(jnp.where(ok, delta[jnp.clip(b.cells, 0, g - 1)], 0.0), axis=1)
    b = dataclasses.replace(b, log_w=belief_mod.log_normalize(b.log_w + lik))
    b = belief_mod.prune(b, threshold=pipe.config.prune_threshold)
    return LoopState(belief=b, log_odds=log_odds)


# ------------------------------------------------------------------ command line


def _numbers(text: str | None, n: int, flag: str) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.replace(" ", "").split(",") if v)
    except ValueError:
        raise StateError(f"{flag}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(np.isfinite(vals)):
        raise StateError(f"{flag}: expected {n} finite comma-separated numbers, got {text!r}")
    return vals


def cli_estimate(args: Any) -> int:
    """``nbpe estimate``: parse, check every input, then :func:`estimate`."""
    from nbpe import episode, sensing
    from nbpe import scene as scene_mod

    if args.robot is not None:
        from nbpe import robot_file

        robot_file.check_robot_file(args.robot)
    sc = scene_mod.load_scene(args.scene) if args.scene else scene_mod.default_scene()
    if args.object:
        sc = dataclasses.replace(sc, object=args.object, mass=None)
    if sc.n_objects > 1:
        raise StateError("nbpe estimate takes a scene with one object")
    seed = sc.seed if args.seed is None else int(args.seed)
    overrides = {"n_hypotheses": args.hypotheses, "n_points": args.points,
                 "n_candidates": args.candidates, "n_waypoints": args.waypoints,
                 "prior_steps": args.prior_steps, "max_actions": args.max_actions,
                 "entropy_threshold": args.entropy_threshold,
                 "measurement": args.measurement}
    config = episode.auto_config(**{k: v for k, v in overrides.items() if v is not None})
    from nbpe import preflight

    preflight.check_memory(sc, config)
    if args.camera_pose is not None:
        pose = pose_matrix(args.camera_pose)
    else:
        pose = pose_matrix(np.asarray(sensing.camera_pose(sc.camera), np.float64),
                           what="the scene's camera pose")
    frame = args.cloud_frame or ("camera" if args.camera_pose is not None else "world")
    plane = _numbers(args.table_plane, 4, "--table-plane")
    inputs: dict[str, Any] = {"camera_pose_matrix": pose.tolist(), "cloud_frame": frame,
                              "cloud_scale": args.cloud_scale}
    if args.cloud is not None:
        inputs["cloud"] = str(args.cloud)
        view = read_cloud_view(args.cloud, camera_pose=pose, frame=frame,
                               scale=args.cloud_scale)
    else:
        intr = _numbers(args.intrinsics, 4, "--intrinsics")
        if intr is None:
            raise StateError("--depth needs --intrinsics fx,fy,cx,cy")
        inputs.update(depth=str(args.depth), intrinsics=list(intr), cloud_frame="camera")
        view = read_depth_view(args.depth, camera_pose=pose, intrinsics=intr,
                               depth_scale=args.depth_scale)
    from nbpe.cli import enable_compile_cache

    enable_compile_cache()
    saved = estimate(args.out, scene=sc, config=config, seed=seed, view=view,
                     table_plane=plane, inputs=inputs, figures=not args.no_figures)
    est = saved.meta["estimate"]
    best = ", ".join(f"{v:.4f}" for v in est["best_pose_world"])
    print(f"nbpe: best pose (world) {best}; entropy {est['entropy_nats']:.2f} nats, "
          f"{est['alive_hypotheses']} hypotheses alive")
    print(f"nbpe: state folder {saved.folder} (step 0); next: nbpe plan {saved.folder}")
    return 0


def cli_plan(args: Any) -> int:
    """``nbpe plan``: :func:`plan_step`, then one line per result."""
    from nbpe.cli import enable_compile_cache

    enable_compile_cache()
    doc = plan_step(args.state, out=args.out)
    saved = state_mod.load(args.state)
    where = args.out or saved.folder / saved.pending_plan["json"]
    print(f"nbpe: step {doc['step']}: {doc['primitive']}, expected gain "
          f"{doc['expected_gain_nats']:.3f} nats, most likely stop at waypoint "
          f"{doc['predicted_stop']['most_likely_waypoint']} of {doc['n_waypoints']}")
    print(f"nbpe: plan {doc['plan_id']} written to {where}")
    return 0


def cli_update(args: Any) -> int:
    """``nbpe update``: :func:`update_step` with the outcome file (and ``--cloud``)."""
    from nbpe.cli import enable_compile_cache

    enable_compile_cache()
    view = None
    if args.cloud is not None:
        saved = state_mod.load(args.state)
        inputs = saved.meta["estimate"].get("inputs", {})
        view = read_cloud_view(args.cloud, camera_pose=pose_matrix(
            inputs.get("camera_pose_matrix", np.eye(4).tolist())),
            frame=inputs.get("cloud_frame", "world"),
            scale=float(inputs.get("cloud_scale", 1.0)))
    saved = update_step(args.state, args.outcome, cloud_view=view)
    last = saved.meta["history"][-1]
    print(f"nbpe: step {saved.step}: stop {last['stop_time']} ({last['reason']}), realised "
          f"gain {last['realised_gain_nats']:.3f} nats, entropy {last['entropy_nats']:.2f} "
          f"nats")
    return 0
