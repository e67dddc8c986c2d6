"""Figures of a run, as PNG files (headless).

Every figure is drawn on a :class:`matplotlib.figure.Figure` with the Agg canvas directly, never
through ``pyplot``: nothing needs a display, no global figure state leaks between calls, and
importing this module does not change the backend of a user's interactive session.
Every function writes its PNG atomically (temp file in the same folder, then rename), creates
the parent folder, and returns the path written.

Sections: shared helpers; pose belief figures (paper Fig. 1); occupancy figures (Fig. 2d);
episode figures (entropy and errors per action, one action's outcome).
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


# -- episode figures -------------------------------------------------------------------------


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


def plot_turn_search(path: str | os.PathLike, offsets_deg, check, view, grid, score, *,
                     kept: tuple[int, int], offset_deg: float, title: str = "") -> pathlib.Path:
    """The turn search of the reported pose (``nbpe.turn_search``): each term and the score
    (``TurnSearchResult.log_lik``: the terms the search includes) against the turn (deg),
    the run of turns averaged shaded and the chosen turn marked. Turns beyond the reach
    (score ``-inf``) are left blank."""
    path = _png_path(path)
    x = np.asarray(offsets_deg, np.float64)
    terms = {"physics' stops": np.asarray(check, np.float64),
             "view (eq. 1)": np.asarray(view, np.float64),
             "grid (eqs. 2-3)": np.asarray(grid, np.float64)}
    total = np.asarray(score, np.float64)
    fig = Figure(figsize=(7, 3.8))
    ax = fig.subplots()
    for (name, y), style in zip(terms.items(), ("o-", "s--", "^--"), strict=True):
        ax.plot(x, np.where(np.isfinite(y), y, np.nan), style, ms=3, lw=1, label=name)
    ax.plot(x, np.where(np.isfinite(total), total, np.nan), "k-", lw=2, label="score")
    lo, hi = kept
    ax.axvspan(x[lo] - 0.5 * (x[1] - x[0]) if x.size > 1 else x[lo] - 0.5,
               x[hi] + 0.5 * (x[1] - x[0]) if x.size > 1 else x[hi] + 0.5,
               color="tab:green", alpha=0.12, label="turns averaged")
    ax.axvline(offset_deg, color="tab:green", lw=1.5, label=f"chosen turn {offset_deg:+.1f} deg")
    ax.set_xlabel("turn about the vertical from the estimate (deg)")
    ax.set_ylabel("log-likelihood (nats)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    if title:
        ax.set_title(title)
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
