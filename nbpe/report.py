"""Figures of a run, as PNG files (headless).

Every figure is drawn on a :class:`matplotlib.figure.Figure` with the Agg canvas directly, never
through ``pyplot``: nothing needs a display, no global figure state leaks between calls, and
importing this module does not change the backend of a user's interactive session.
Every function writes its PNG atomically (temp file in the same folder, then rename), creates
the parent folder, and returns the path written.

Sections: shared helpers; pose belief figures (paper Fig. 1); occupancy figures (Fig. 2d).
Add new figure functions to the section of the quantity they show.
"""

from __future__ import annotations

import functools
import io
import os
import pathlib

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from nbpe import se3
from nbpe.io import atomic_write_bytes
from nbpe.occupancy import GridSpec

_DPI = 120
_CLOUD_GREY = (0.55, 0.55, 0.55)

# -- shared helpers --------------------------------------------------------------------------


def _png_path(path: str | os.PathLike) -> pathlib.Path:
    path = pathlib.Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"path: figures are written as PNG, expected a .png name, got {path}")
    return path


def _save(fig: Figure, path: pathlib.Path) -> pathlib.Path:
    """Render ``fig`` with Agg and write it atomically to ``path``."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    return atomic_write_bytes(path, buf.getvalue())


def _points(name: str, value, *, allow_empty: bool = False) -> np.ndarray:
    arr = np.asarray(value, np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not allow_empty and arr.shape[0] == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries (pass valid points only)")
    return arr


def _subsample(points: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` rows, an even stride through the array (deterministic)."""
    if len(points) <= limit:
        return points
    return points[np.linspace(0, len(points) - 1, limit).astype(int)]


def _equal_3d(ax, lo: np.ndarray, hi: np.ndarray) -> None:
    """Equal metric scale on all three axes of a 3-D ``ax`` around the box ``[lo, hi]``."""
    centre, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-3)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def _top_axes(ax, lo: np.ndarray, hi: np.ndarray) -> None:
    pad = 0.03 * max(float(np.max(hi[:2] - lo[:2])), 1e-3)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("top view")
    ax.grid(alpha=0.3)


# -- pose belief figures ---------------------------------------------------------------------


def plot_belief_cloud(path: str | os.PathLike, cloud_points, model_points, poses,
                      weights=None, *, true_pose=None, title: str = "",
                      max_poses: int = 64, max_cloud: int = 20_000) -> pathlib.Path:
    """The scene cloud with the object model at each pose hypothesis (paper Fig. 1 style).

    Left: 3-D view with equal axes; right: top view (x-y). The cloud is grey; each pose has
    its own colour with opacity proportional to its weight (relative to the largest), and the
    heaviest hypotheses are drawn last (on top). ``true_pose`` is drawn in black.

    Args:
      path: output ``.png`` file.
      cloud_points: ``[N, 3]`` world-frame scene points (m), valid ones only (N may be 0).
      model_points: ``[P, 3]`` object surface points (m) in the object frame.
      poses: ``[K, 7]`` hypotheses, position + wxyz quaternion.
      weights: ``[K]`` non-negative weights (any scale; e.g. ``exp(log_w)``), or None for
        equal opacity.
      true_pose: ``[7]`` ground-truth pose, or None.
      title: figure title.
      max_poses: draw at most this many hypotheses, the heaviest (the title says so).
      max_cloud: draw at most this many cloud points (even stride).
    Returns:
      the path written.
    """
    path = _png_path(path)
    cloud = _subsample(_points("cloud_points", cloud_points, allow_empty=True), max_cloud)
    model = _points("model_points", model_points)
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 2 or poses.shape[1] != 7 or poses.shape[0] == 0:
        raise ValueError(f"poses must have shape (K, 7) with K >= 1, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses has non-finite entries")
    k = poses.shape[0]
    if weights is None:
        w = np.ones(k)
    else:
        w = np.asarray(weights, np.float64)
        if w.shape != (k,):
            raise ValueError(f"weights must have shape ({k},) like poses, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
            raise ValueError("weights must be finite, non-negative and not all zero")
    if max_poses < 1:
        raise ValueError(f"max_poses must be at least 1, got {max_poses}")

    # Heaviest last so that they are drawn on top; keep the max_poses heaviest.
    order = np.argsort(w, kind="stable")[-max_poses:]
    shown = np.asarray(se3.pose_apply(poses[order].astype(np.float32),
                                      model.astype(np.float32)), np.float64)  # [k', P, 3]
    alpha = 0.15 + 0.85 * w[order] / w.max()
    cmap = colormaps["tab20"] if k <= 20 else colormaps["turbo"]
    colours = cmap(order / max(k - 1, 1) if k > 20 else order % 20 / 19)
    truth = None
    if true_pose is not None:
        tp = np.asarray(true_pose, np.float64)
        if tp.shape != (7,) or not np.all(np.isfinite(tp)):
            raise ValueError(f"true_pose must be a finite (7,) pose, got shape {tp.shape}")
        truth = np.asarray(se3.pose_apply(tp.astype(np.float32), model.astype(np.float32)))

    everything = [shown.reshape(-1, 3), cloud] + ([truth] if truth is not None else [])
    allpts = np.concatenate(everything)
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)

    fig = Figure(figsize=(12, 5.6))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    if len(cloud):
        ax3.scatter(*cloud.T, s=1, color=_CLOUD_GREY, alpha=0.35, depthshade=False,
                    label="scene cloud")
        ax2.scatter(cloud[:, 0], cloud[:, 1], s=1, color=_CLOUD_GREY, alpha=0.35)
    for pts, c, a in zip(shown, colours, alpha, strict=True):
        rgba = (*c[:3], float(a))
        ax3.scatter(*pts.T, s=3, color=rgba, depthshade=False)
        ax2.scatter(pts[:, 0], pts[:, 1], s=3, color=rgba)
    if truth is not None:
        ax3.scatter(*truth.T, s=4, color="black", marker="x", depthshade=False,
                    label="true pose")
        ax2.scatter(truth[:, 0], truth[:, 1], s=4, color="black", marker="x")
    _equal_3d(ax3, lo, hi)
    _top_axes(ax2, lo, hi)
    if len(cloud) or truth is not None:
        ax3.legend(loc="upper left", fontsize=8, markerscale=4)
    note = f"{len(order)} of {k} hypotheses" if len(order) < k else f"{k} hypotheses"
    fig.suptitle(f"{title} ({note})" if title else note)
    fig.tight_layout()
    return _save(fig, path)


# -- occupancy figures -----------------------------------------------------------------------


def plot_occupancy(path: str | os.PathLike, spec: GridSpec, prob, *, min_prob: float = 0.05,
                   title: str = "", max_cells: int = 50_000) -> pathlib.Path:
    """Occupancy grid with each cell's opacity proportional to its occupancy probability
    (paper Fig. 2d style): top view (x-y) and 3-D view, cells at their centres as squares.

    Args:
      path: output ``.png`` file.
      spec: the grid geometry.
      prob: ``[G]`` occupancy probabilities ``p(m = 1)`` in ``[0, 1]``.
      min_prob: cells below this probability are not drawn (use a value above the prior psi
        to hide unobserved cells).
      title: figure title.
      max_cells: draw at most this many cells, the most probable (the title says so).
    Returns:
      the path written.
    """
    path = _png_path(path)
    if not isinstance(spec, GridSpec):
        raise ValueError(f"spec must be a GridSpec, got {type(spec).__name__}")
    p = np.asarray(prob, np.float64)
    if p.shape != (spec.num_cells,):
        raise ValueError(f"prob must have shape ({spec.num_cells},) for grid {spec.shape}, "
                         f"got {p.shape}")
    if not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1:
        raise ValueError("prob must hold probabilities in [0, 1]")
    if not 0.0 <= min_prob < 1.0:
        raise ValueError(f"min_prob must lie in [0, 1), got {min_prob}")
    if max_cells < 1:
        raise ValueError(f"max_cells must be at least 1, got {max_cells}")

    idx = np.flatnonzero(p >= min_prob)
    n_above = len(idx)
    # Order by probability (most probable drawn last, on top). Among equal probabilities (a
    # slab of unobserved cells at psi, say) order by a fixed scramble of the index, so that a
    # max_cells cut thins the slab evenly instead of cropping it at some x.
    scramble = (idx.astype(np.uint64) * np.uint64(2654435761)) % np.uint64(2**32)
    idx = idx[np.lexsort((scramble, p[idx]))][-max_cells:]
    ijk = np.stack(np.unravel_index(idx, spec.shape), axis=-1)
    centres = np.asarray(spec.lower) + (ijk + 0.5) * spec.cell
    pc = p[idx]
    norm = Normalize(0.0, 1.0)
    # Reversed viridis darkens monotonically with p, so colour and opacity tell the same story.
    cmap = colormaps["viridis_r"]
    rgba = cmap(norm(pc))
    rgba[:, 3] = pc  # opacity = probability, as in the paper's figure

    lo, hi = np.asarray(spec.lower), np.asarray(spec.upper)
    fig = Figure(figsize=(12, 5.6))
    ax2 = fig.add_subplot(1, 2, 1)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    _top_axes(ax2, lo, hi)
    _equal_3d(ax3, lo, hi)
    # Square markers about one cell wide in the top view: marker size is in points^2.
    width_pt = fig.get_figwidth() * 72 * ax2.get_position().width
    side = max(width_pt * spec.cell / max(hi[0] - lo[0], hi[1] - lo[1]) * 1.06, 0.5)
    if len(idx):
        ax2.scatter(centres[:, 0], centres[:, 1], s=side**2, c=rgba, marker="s",
                    linewidths=0)
        ax3.scatter(*centres.T, s=max(side * 0.7, 0.5) ** 2, c=rgba, marker="s",
                    linewidths=0, depthshade=False)
    box = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]],
                    [lo[0], lo[1]]])
    ax2.plot(box[:, 0], box[:, 1], color="0.4", lw=0.8)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=[ax2, ax3], shrink=0.8,
                 label="p(occupied); opacity = p")
    shown = (f"{len(idx)} most probable of {n_above} cells" if n_above > len(idx)
             else f"{n_above} cells")
    note = f"{shown} with p >= {min_prob:g}, grid {spec.shape}, {spec.cell * 1000:g} mm"
    fig.suptitle(f"{title}\n{note}" if title else note)
    return _save(fig, path)


# -- episode figures and the run folder ------------------------------------------------------

#: Documented schema of ``metrics.json``: key -> (type, meaning). Nested per-step records are
#: described by :data:`STEP_SCHEMA`. :func:`validate_metrics` checks a loaded file against both.
METRICS_SCHEMA: dict[str, tuple[type | tuple[type, ...], str]] = {
    "schema_version": (int, "version of this schema"),
    "seed": (int, "episode seed"),
    "true_pose": (list, "initial true object pose [x, y, z, qw, qx, qy, qz]"),
    "final_object_pose": (list, "object pose after the last action (it may have been pushed)"),
    "estimated_pose": (list, "highest-weight hypothesis after the last update"),
    "position_error": (float, "m, estimate vs initial true pose, at the object's centroid"),
    "rotation_error_deg": (float, "degrees, estimate vs initial true pose, modulo the "
                                  "object's symmetries (nbpe.objects.symmetries)"),
    "solved": (bool, "errors below the success bounds of the config"),
    "entropy": (list, "nats, belief entropy before the first action and after each"),
    "effective_sample_size": (list, "ESS before the first action and after each"),
    "position_error_per_step": (list, "m, after the prior and after each action"),
    "rotation_error_deg_per_step": (list, "degrees, after the prior and after each action"),
    "steps": (list, "one record per executed action, see STEP_SCHEMA"),
    "mean_object_displacement": (float, "m, mean over actions"),
    "termination": (str, "why the loop stopped"),
    "timings": (dict, "seconds per stage"),
    "integration": (dict, "depth-cloud integration counts (rays, non-finite, outside grid)"),
    "versions": (dict, "library versions, device, machine"),
    "config": (dict, "resolved episode configuration"),
    "scene": (dict, "resolved scene description"),
}
STEP_SCHEMA: dict[str, tuple[type | tuple[type, ...], str]] = {
    "index": (int, "0-based action index"),
    "primitive": (str, "spring | grasp | poke"),
    "expected_gain": (float, "nats, eq. 18 for the chosen action"),
    "realised_gain": (float, "nats, KL(posterior || prior) of the update that happened"),
    "n_valid_candidates": (int, "candidates that passed reachability and collision checks"),
    "predicted_stop_distribution": (list, "p(stop at tau), tau = 0..T (T = never stops)"),
    "stop_time": (int, "waypoint at which the executed action stopped (T = completed)"),
    "stop_reason": (str, "wrench | joint_offset | completed"),
    "n_waypoints": (int, "T"),
    "entropy_before": (float, "nats"),
    "entropy_after": (float, "nats"),
    "ess_after": (float, "effective sample size after the update"),
    "position_error_after": (float, "m"),
    "rotation_error_deg_after": (float, "degrees"),
    "object_displacement": (float, "m, object moved by this action"),
    "object_rotation_deg": (float, "degrees, object turned by this action"),
    "timings": (dict, "seconds: candidates, scoring, execution, update"),
}
_SCHEMA_VERSION = 1


def validate_metrics(metrics: dict) -> None:
    """Raise ``ValueError`` naming the first key of ``metrics`` that breaks the schema."""
    def check(d: dict, schema: dict, where: str) -> None:
        for key, (typ, _) in schema.items():
            if key not in d:
                raise ValueError(f"metrics{where}: missing key {key!r}")
            ok_types = (int, float) if typ is float else typ
            if typ is int and isinstance(d[key], bool):
                raise ValueError(f"metrics{where}.{key}: expected int, got bool")
            if not isinstance(d[key], ok_types) and not (typ is float and d[key] in
                                                          ("inf", "-inf", "nan")):
                raise ValueError(f"metrics{where}.{key}: expected {typ}, got "
                                 f"{type(d[key]).__name__}")
        extra = set(d) - set(schema)
        if extra:
            raise ValueError(f"metrics{where}: undocumented keys {sorted(extra)}")

    check(metrics, METRICS_SCHEMA, "")
    for i, s in enumerate(metrics["steps"]):
        check(s, STEP_SCHEMA, f".steps[{i}]")
    n = len(metrics["steps"])
    for key in ("entropy", "effective_sample_size", "position_error_per_step",
                "rotation_error_deg_per_step"):
        if len(metrics[key]) != n + 1:
            raise ValueError(f"metrics.{key}: expected {n + 1} entries (prior + each action), "
                             f"got {len(metrics[key])}")


def plot_episode_curves(path: str | os.PathLike, entropy, position_error, rotation_error_deg,
                        *, threshold: float | None = None, title: str = "") -> pathlib.Path:
    """Entropy and pose error against the number of executed actions (index 0 = prior)."""
    path = _png_path(path)
    entropy = np.asarray(entropy, np.float64)
    x = np.arange(entropy.size)
    fig = Figure(figsize=(10, 3.6))
    ax1, ax2 = fig.subplots(1, 2)
    ax1.plot(x, entropy, "o-", color="tab:blue")
    if threshold is not None:
        ax1.axhline(threshold, color="grey", ls="--", lw=1, label="threshold")
        ax1.legend(loc="upper right")
    ax1.set_xlabel("actions executed")
    ax1.set_ylabel("belief entropy (nats)")
    ax1.set_xticks(x)
    ax1.grid(alpha=0.3)
    ax2.plot(x, np.asarray(position_error) * 100, "o-", color="tab:green", label="position (cm)")
    ax2.plot(x, np.asarray(rotation_error_deg), "s-", color="tab:red", label="rotation (deg)")
    ax2.set_xlabel("actions executed")
    ax2.set_ylabel("error of the best hypothesis")
    ax2.set_xticks(x)
    ax2.grid(alpha=0.3)
    ax2.legend(loc="upper right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _columns(a: np.ndarray, *, dims: tuple[int, ...]) -> list[np.ndarray]:
    return [a[:, d] for d in dims]


def plot_action(path: str | os.PathLike, cloud_points, model_points, pose, wrist_path,
                stop_time: int, *, title: str = "", hand_path=None, sphere_radii=None,
                hypotheses=(), max_hypotheses: int = 3) -> pathlib.Path:
    """One action over the scene: 3-D view, top view (x-y) and side view (x-z).

    The wrist path run before the stop is blue, the part not run light grey, the stop a red
    cross; the object model at ``pose`` (the estimate) is orange. With ``hand_path [T, S, 3]``
    (sphere centres per waypoint, m) and ``sphere_radii [S]``, the hand's sphere model is
    drawn where it stopped (red; the path's end when it completed) and, for each of
    ``hypotheses`` (``(pose [7], weight, predicted stop waypoint)``, the heaviest
    ``max_hypotheses``), the object at that hypothesis and the hand where that hypothesis
    predicts the stop (one colour per hypothesis; dashed outline). A stop "in mid-air" of the
    wrist then shows the finger spheres that touched.
    """
    from matplotlib.patches import Circle

    path = _png_path(path)
    cloud = _subsample(_points("cloud_points", cloud_points, allow_empty=True), 20_000)

    def placed(p):
        out = se3.pose_apply(np.asarray(p, np.float32)[None],
                             np.asarray(_points("model_points", model_points), np.float32)[None])
        return np.asarray(out)[0]

    model = placed(pose)
    wp = np.asarray(wrist_path, np.float64)[:, :3]
    t_n = len(wp)
    t = int(np.clip(stop_time, 0, t_n))
    ran, rest = wp[: max(t, 1)], wp[max(t - 1, 0):]
    spheres: list[tuple[np.ndarray, np.ndarray, str, str, str]] = []
    hyp_models: list[tuple[np.ndarray, str]] = []
    if hand_path is not None:
        centres = np.asarray(hand_path, np.float64)
        radii = np.asarray(sphere_radii, np.float64)
        if centres.ndim != 3 or centres.shape[0] != t_n or radii.shape != centres.shape[1:2]:
            raise ValueError(f"hand_path must be [T, S, 3] = [{t_n}, S, 3] with sphere_radii "
                             f"[S], got {centres.shape} and {radii.shape}")
        colours = ("tab:green", "tab:purple", "tab:brown", "tab:olive", "tab:cyan")
        ranked = sorted(hypotheses, key=lambda h: -float(h[1]))[:max_hypotheses]
        for i, (h_pose, h_w, h_stop) in enumerate(ranked):
            c = colours[i % len(colours)]
            k = int(np.clip(h_stop, 0, t_n - 1))
            when = "never stops" if int(h_stop) >= t_n else f"stop at {int(h_stop)}"
            spheres.append((centres[k], radii, c, "--",
                            f"hypothesis {i + 1} (w {float(h_w):.2f}): {when}"))
            hyp_models.append((placed(h_pose), c))
        k = min(t, t_n - 1)
        spheres.append((centres[k], radii, "red", "-",
                        "hand at the stop" if t < t_n else "hand at the end"))
    fig = Figure(figsize=(15, 5))
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    views = ((fig.add_subplot(1, 3, 2), (0, 1), "top view (x-y)"),
             (fig.add_subplot(1, 3, 3), (0, 2), "side view (x-z)"))
    parts = [cloud, model, wp, *[m for m, _ in hyp_models], *[c for c, *_ in spheres]]
    allp = np.concatenate([p for p in parts if p.size])
    lo, hi = allp.min(0), allp.max(0)
    for ax, dims in ((ax3, (0, 1, 2)), *((a, d) for a, d, _ in views)):
        sel = functools.partial(_columns, dims=dims)
        if cloud.size:
            ax.scatter(*sel(cloud), s=0.5, color=_CLOUD_GREY, alpha=0.4)
        for m, c in hyp_models:
            ax.scatter(*sel(m), s=0.8, color=c, alpha=0.25)
        ax.scatter(*sel(model), s=1.5, color="tab:orange", alpha=0.7)
        ax.plot(*sel(rest), color="0.75", lw=2, label="not run")
        ax.plot(*sel(ran), color="tab:blue", lw=2.5, label="run")
        ax.scatter(*sel(wp[:1]), color="tab:blue", marker="o", s=30)
        if t < t_n:
            ax.scatter(*sel(wp[t:t + 1]), color="red", marker="x", s=60, label="stop")
        for centres_t, radii, c, style, label in spheres:
            if len(dims) == 3:
                ax.scatter(*sel(centres_t), s=4.0e5 * radii ** 2 / max(
                    float(np.max(hi - lo)), 0.05) ** 2, color=c, alpha=0.25, label=label)
                continue
            for j, (ctr, r) in enumerate(zip(centres_t[:, list(dims)], radii, strict=True)):
                ax.add_patch(Circle(tuple(ctr), float(r), fill=False, color=c, lw=0.8,
                                    ls=style, alpha=0.8, label=label if j == 0 else None))
    _equal_3d(ax3, lo, hi)
    for ax, dims, name in views:
        pad = 0.03 * max(float(np.max(hi - lo)), 1e-3)
        ax.set_xlim(lo[dims[0]] - pad, hi[dims[0]] + pad)
        ax.set_ylim(lo[dims[1]] - pad, hi[dims[1]] + pad)
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[dims[0]] + " (m)")
        ax.set_ylabel("xyz"[dims[1]] + " (m)")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    views[1][0].legend(loc="upper right", fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def metrics_of(result) -> dict:
    """The ``metrics.json`` content of an ``nbpe.episode.EpisodeResult``."""
    import dataclasses

    from nbpe import episode, scene

    snaps, steps = result.snapshots, result.steps
    final = result.final
    step_dicts = []
    for s in steps:
        d = {k: getattr(s, k) for k in STEP_SCHEMA}
        step_dicts.append(d)
    cfg = dataclasses.asdict(result.config)
    return {
        "schema_version": _SCHEMA_VERSION,
        "seed": int(result.seed),
        "true_pose": np.asarray(result.true_pose).tolist(),
        "final_object_pose": np.asarray(result.final_object_pose).tolist(),
        "estimated_pose": np.asarray(final.estimate).tolist(),
        "position_error": float(final.position_error),
        "rotation_error_deg": float(final.rotation_error_deg),
        "solved": bool(result.solved()),
        "entropy": [float(s.entropy) for s in snaps],
        "effective_sample_size": [float(s.ess) for s in snaps],
        "position_error_per_step": [float(s.position_error) for s in snaps],
        "rotation_error_deg_per_step": [float(s.rotation_error_deg) for s in snaps],
        "steps": step_dicts,
        "mean_object_displacement": float(np.mean([s.object_displacement for s in steps]))
        if steps else 0.0,
        "termination": result.termination,
        "timings": {k: float(v) for k, v in result.timings.items()},
        "integration": {k: int(v) for k, v in result.integration_stats.items()},
        "versions": episode.versions(),
        "config": cfg,
        "scene": scene.scene_to_dict(result.scene),
    }


def _crop_to_grid(points: np.ndarray, spec: GridSpec) -> np.ndarray:
    """The cloud points inside the occupancy grid's box: the figures show the object, not the
    whole table."""
    lo, hi = np.asarray(spec.lower), np.asarray(spec.upper)
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    return points[inside]


def write_run(out: str | os.PathLike, result, *, figures: bool = True) -> pathlib.Path:
    """Write the run folder of an episode: ``metrics.json``, ``report.md`` and PNG figures.

    Every file is written atomically, so an interrupted write leaves the previous complete file
    (or none). Returns the folder.
    """
    from nbpe.io import atomic_write_json, atomic_write_text
    from nbpe.occupancy import occupancy_probability

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = metrics_of(result)
    validate_metrics(metrics)
    figs: list[tuple[str, str]] = []
    if figures:
        snaps = result.snapshots
        cloud = _crop_to_grid(result.cloud, result.grid)
        for i, s in enumerate(snaps):
            name = "belief_prior.png" if i == 0 else f"belief_after_action_{i}.png"
            when = "from the depth view" if i == 0 else f"after action {i}"
            plot_belief_cloud(out / name, cloud, result.model_points, s.poses,
                              np.exp(s.log_w), true_pose=result.true_pose,
                              title=f"belief {when} (entropy {s.entropy:.2f} nats)")
            figs.append((name, f"belief {when}"))
        for step in result.steps:
            name = f"action_{step.index + 1}.png"
            est = snaps[min(step.index, len(snaps) - 1)].estimate
            before = snaps[min(step.index, len(snaps) - 1)]
            hyps = ()
            if step.predicted_stop is not None:
                w = np.exp(np.asarray(before.log_w, np.float64))
                hyps = [(before.poses[i], w[i], int(step.predicted_stop[i]))
                        for i in np.argsort(-w)[:3] if w[i] > 0]
            plot_action(out / name, cloud, result.model_points, est, step.wrist_path,
                        step.stop_time, hand_path=step.hand_path,
                        sphere_radii=step.sphere_radii, hypotheses=hyps,
                        title=f"action {step.index + 1}: {step.primitive}, "
                        f"stop {step.stop_reason} at {step.stop_time}/{step.n_waypoints}")
            figs.append((name, f"action {step.index + 1} ({step.primitive})"))
        plot_occupancy(out / "occupancy_prior.png", result.grid, result.posterior_initial,
                       title="occupancy posterior from the depth view (eqs. 4-5)")
        figs.append(("occupancy_prior.png", "occupancy posterior before the first action"))
        plot_occupancy(out / "occupancy_final.png", result.grid, result.posterior_final,
                       title="occupancy posterior after the last action")
        figs.append(("occupancy_final.png", "occupancy posterior after the last action"))
        plot_occupancy(out / "occupancy_measured.png", result.grid,
                       np.asarray(occupancy_probability(result.occupancy_final)),
                       title="measured grid (camera + robot sweeps)")
        figs.append(("occupancy_measured.png", "measured occupancy grid"))
        plot_episode_curves(out / "progress.png", metrics["entropy"],
                            metrics["position_error_per_step"],
                            metrics["rotation_error_deg_per_step"],
                            threshold=result.config.entropy_threshold,
                            title="entropy and pose error per action")
        figs.append(("progress.png", "entropy and pose error against actions"))
    atomic_write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "report.md", _report_md(metrics, figs))
    return out


def _report_md(m: dict, figs: list[tuple[str, str]]) -> str:
    cfg, sc = m["config"], m["scene"]
    ent = m["entropy"]
    lines = [
        "# nbpe run", "",
        f"nbpe estimated the pose of the object `{sc['object']}` from one simulated depth "
        f"view, then refined the estimate by moving a compliant robot hand through the scene: "
        f"each action was chosen for its expected information gain (where the hand touches "
        f"*and* where it does not: swept space is empty), executed in physics until the wrist "
        f"force/torque or the hand's joint offsets said it touched, and the belief updated by "
        f"what was measured. Seed {m['seed']}; {cfg['n_hypotheses']} pose hypotheses, "
        f"{cfg['n_candidates']} candidate actions per step, {cfg['n_waypoints']} waypoints per "
        f"action, at most {cfg['max_actions']} actions.", "",
        "## Result", "",
        f"- **{'solved' if m['solved'] else 'not solved'}**: the best hypothesis is "
        f"{m['position_error'] * 100:.2f} cm and {m['rotation_error_deg']:.1f} deg from the "
        f"true pose (solved: within {cfg['success_position'] * 100:.0f} cm and "
        f"{cfg['success_rotation_deg']:.0f} deg; errors modulo the object's symmetries).",
        f"- uncertainty (entropy of the belief, nats; 0 = one pose): "
        f"{' → '.join(f'{e:.2f}' for e in ent)}"
        + (f" (the loop stops below {cfg['entropy_threshold']})" if ent else ""),
        f"- the loop ended because: {m['termination']}",
        f"- the hand moved the object by {m['mean_object_displacement'] * 1000:.1f} mm per "
        "action on average (the belief assumes it stays put).",
        "", "## Actions", "",
        "Expected gain: what the planner predicted the action would teach (nats); realised "
        "gain: what the measured outcome did teach. Stop: the waypoint where the action "
        "stopped, of the action's waypoints (T/T: it ran to its end without touching); "
        "reason: `wrench` (the wrist sensed a force), `joint_offset` (the fingers were "
        "deflected), `completed`.", "",
        "| action | primitive | expected gain | realised gain | stop | reason | "
        "displacement (mm) |", "|---|---|---|---|---|---|---|",
    ]
    for s in m["steps"]:
        lines.append(f"| {s['index'] + 1} | {s['primitive']} | {s['expected_gain']:.3f} | "
                     f"{s['realised_gain']:.3f} | {s['stop_time']}/{s['n_waypoints']} | "
                     f"{s['stop_reason']} | {s['object_displacement'] * 1000:.1f} |")
    if not m["steps"]:
        lines.append("| (none) | | | | | | |")
    if figs:
        lines += ["", "## Figures", "",
                  "Belief figures: the measured cloud in grey, the object model at each pose "
                  "hypothesis in colour (opacity: its weight), the true pose in black. Action "
                  "figures: the wrist's path (blue: run, grey: not run, red cross: the stop), "
                  "the hand's spheres where it stopped (red) and where the most likely "
                  "hypotheses predicted it would stop (dashed, with those hypotheses' object "
                  "models in the same colour). Occupancy figures: the probability that each "
                  "cell is occupied, from the belief's hypotheses (posterior) or from the "
                  "camera and the hand's sweeps alone (measured).", ""]
        lines += [f"### {caption}\n\n![{caption}]({name})\n" for name, caption in figs]
    lines += ["", "Machine-readable results: [metrics.json](metrics.json).", ""]
    return "\n".join(lines)


def write_multi_run(out: str | os.PathLike, result, *, figures: bool = True) -> pathlib.Path:
    """Write the run folder of a multi-object episode (:func:`nbpe.multi.run_multi_episode`):
    ``metrics.json`` (per object: name, true and final pose, entropy and errors modulo its
    symmetries after 0, 1, ... actions; every step's record; termination, timings, versions,
    seed, resolved config) and, with ``figures``, ``progress.png`` (entropy and rotation error
    per object against the actions). Atomic writes; returns the folder."""
    import dataclasses

    from nbpe.episode import versions
    from nbpe.io import atomic_write_json

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ent = result.entropy_curves()
    pos, rot = result.position_error_sym_curves(), result.rotation_error_sym_curves()
    solved = result.solved()
    metrics = {
        "schema_version": 1, "kind": "multi_object", "seed": int(result.seed),
        "objects": [
            {"name": n, "true_pose": np.asarray(result.true_poses[k]).tolist(),
             "final_object_pose": np.asarray(result.final_object_poses[k]).tolist(),
             "entropy": ent[k].tolist(), "position_error_per_step": pos[k].tolist(),
             "rotation_error_deg_per_step": rot[k].tolist(), "solved": solved[k],
             "segment_points": int(result.segment_sizes[k])}
            for k, n in enumerate(result.names)],
        "steps": [dataclasses.asdict(s) for s in result.steps],
        "termination": result.termination, "timings": dict(result.timings),
        "versions": versions(),
        "config": {"planner": result.config.planner,
                   "episode": dataclasses.asdict(result.config.episode)},
    }
    atomic_write_json(out / "metrics.json", metrics)
    if figures:
        x = np.arange(ent.shape[1])
        fig = Figure(figsize=(10, 3.6))
        ax1, ax2 = fig.subplots(1, 2)
        for k, n in enumerate(result.names):
            ax1.plot(x, ent[k], "o-", label=n)
            ax2.plot(x, rot[k], "s-", label=n)
        for ax, label in ((ax1, "belief entropy (nats)"),
                          (ax2, "rotation error, modulo symmetries (deg)")):
            ax.set_xlabel("actions executed")
            ax.set_ylabel(label)
            ax.set_xticks(x)
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right")
        fig.suptitle(f"multi-object episode, planner {result.config.planner}")
        fig.tight_layout()
        _save(fig, out / "progress.png")
    return out
