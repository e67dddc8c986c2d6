"""Shared plumbing of the episode sweeps (``ablate_primitives.py``, ``ablate_planners.py``).

One trial = one closed-loop episode (``nbpe.episode.run_episode``) of one condition and one
seed. Trials are run and logged by ``nbpe.trials.run_trials`` (one JSON line per finished trial,
write then rename, resume on rerun); this module only builds scenes and configurations from
the flags, turns an ``EpisodeResult`` into a flat record, and writes the summary table
(markdown + JSON) and the figures next to the log.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import os
import pathlib
import platform
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

# Sizes per mode. "full" is the CPU default of ``nbpe run``; "quick" keeps an episode at ~20-60 s
# on a 2-core CPU; "tiny" exists for the resume test only (numbers are meaningless).
SIZES: dict[str, dict[str, int]] = {
    "full": dict(n_hypotheses=256, n_points=300, n_candidates=512, n_waypoints=32,
                 prior_steps=200, max_actions=5),
    "quick": dict(n_hypotheses=32, n_points=120, n_candidates=16, n_waypoints=12,
                  prior_steps=60, max_actions=2),
    "tiny": dict(n_hypotheses=8, n_points=40, n_candidates=4, n_waypoints=6,
                 prior_steps=10, max_actions=1),
}
_SIZE_FLAGS = {"n_hypotheses": "--hypotheses", "n_points": "--points",
               "n_candidates": "--candidates", "n_waypoints": "--waypoints",
               "prior_steps": "--prior-steps", "max_actions": "--max-actions"}

# Camera placements for the occlusion levels: the mug's handle (the discriminating feature)
# points +x, so a camera on +x sees all of it, one on +y about half, the default one on -x none.
OCCLUSION_CAMERAS: dict[str, tuple[float, float, float]] = {
    "none": (0.6, 0.0, 0.4),
    "half": (0.0, 0.6, 0.4),
    "full": (-0.6, 0.0, 0.4),
}


_GRID_MARGIN = 0.06  # m of free space kept around the object's bounds inside the grid box


RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def add_common_args(ap: argparse.ArgumentParser, *, name: str) -> None:
    """Flags every episode sweep has: mode, seeds, output folder and size overrides."""
    # Every sweep script parses its arguments first: compiled programs then persist, so a
    # resumed (or repeated) sweep does not compile again.
    from nbpe.compile_cache import enable_compile_cache

    enable_compile_cache()
    ap.add_argument("--quick", action="store_true",
                    help="tiny sizes and a small slice of the conditions (a few CPU minutes)")
    ap.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # resume test only
    ap.add_argument("--seeds", type=int, default=None,
                    help="seeds per condition (default 5; 1 with --quick)")
    ap.add_argument("--out", default=None,
                    help=f"results folder (log, summary, figures; default "
                         f"experiments/results/{name}/<mode>, mode = full or quick)")
    ap.set_defaults(default_out=str(RESULTS / name))
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    for name, flag in _SIZE_FLAGS.items():
        ap.add_argument(flag, type=int, default=None, dest=name,
                        help=f"override {name} (full default {SIZES['full'][name]})")
    ap.add_argument("--entropy-threshold", type=float, default=0.3,
                    help="stop an episode below this belief entropy (nats)")


def mode_of(args: argparse.Namespace) -> str:
    return "tiny" if args.tiny else "quick" if args.quick else "full"


def out_of(args: argparse.Namespace) -> pathlib.Path:
    """The results folder: ``--out``, else one folder per mode so sizes never mix in a log."""
    return pathlib.Path(args.out or pathlib.Path(args.default_out) / mode_of(args))


def sizes_of(args: argparse.Namespace) -> dict[str, int]:
    """The episode sizes for the mode, with any size flag applied."""
    sizes = dict(SIZES[mode_of(args)])
    for name in _SIZE_FLAGS:
        v = getattr(args, name)
        if v is not None:
            if v < 1:
                raise ValueError(f"{_SIZE_FLAGS[name]} must be a positive integer, got {v}")
            sizes[name] = v
    return sizes


def n_seeds(args: argparse.Namespace) -> int:
    n = args.seeds if args.seeds is not None else (1 if mode_of(args) != "full" else 5)
    if n < 1:
        raise ValueError(f"--seeds must be >= 1, got {n}")
    return n


def make_scene(*, object: str = "mug", mass: float | None = None, scale: float = 1.0,
               occlusion: str = "full"):
    """The default scene with the object, mass (kg), size and camera placement replaced.

    The grid box is the default one grown, where needed, to the object's bounds plus a margin
    (the default box leaves the mug about 7 cm on each side), so it keeps covering large or
    scaled objects; the cell size stays the default 5 mm.
    """
    from nbpe import scene as scene_mod

    if occlusion not in OCCLUSION_CAMERAS:
        raise ValueError(f"occlusion must be one of {tuple(OCCLUSION_CAMERAS)}, got "
                         f"{occlusion!r}")
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    s = dataclasses.replace(scene_mod.default_scene(), object=object, mass=mass,
                            scale=float(scale))
    lo, hi = s.load_object().mesh.bounds  # object frame; the true pose is the identity
    lo = np.minimum(np.asarray(s.grid_lower), lo - _GRID_MARGIN)
    hi = np.maximum(np.asarray(s.grid_upper), hi + _GRID_MARGIN)
    lo[2] = s.grid_lower[2]  # the table: nothing to see below it
    return dataclasses.replace(
        s, grid_lower=tuple(float(v) for v in lo), grid_upper=tuple(float(v) for v in hi),
        camera=dataclasses.replace(s.camera, position=OCCLUSION_CAMERAS[occlusion]))


def episode_record(result) -> dict[str, Any]:
    """Flat, JSON-able record of one ``EpisodeResult`` (curves indexed by actions, 0 = prior)."""
    snaps, steps = result.snapshots, result.steps
    disp = [s.object_displacement for s in steps]
    scoring = [s.timings.get("scoring_s", float("nan")) for s in steps]
    return {
        "entropy": [s.entropy for s in snaps],
        "position_error": [s.position_error for s in snaps],
        "rotation_error_deg": [s.rotation_error_deg for s in snaps],
        "primitives_executed": [s.primitive for s in steps],
        "stop_reasons": [s.stop_reason for s in steps],
        "expected_gain": [s.expected_gain for s in steps],
        "realised_gain": [s.realised_gain for s in steps],
        "displacement": disp,
        "n_actions": len(steps),
        "entropy_final": snaps[-1].entropy,
        "entropy_drop": snaps[0].entropy - snaps[-1].entropy,
        "position_error_final": snaps[-1].position_error,
        "rotation_error_deg_final": snaps[-1].rotation_error_deg,
        "displacement_total": float(np.sum(disp)) if disp else 0.0,
        "displacement_max": float(np.max(disp)) if disp else 0.0,
        "scoring_s_mean": float(np.mean(scoring)) if scoring else None,
        "solved": float(result.solved()),
        "termination": result.termination,
    }


METRICS = ("n_actions", "entropy_final", "entropy_drop", "position_error_final",
           "rotation_error_deg_final", "displacement_max", "solved", "scoring_s_mean", "wall_s")


def run_one(params: Mapping[str, Any], sizes: Mapping[str, int], *,
            entropy_threshold: float) -> dict[str, Any]:
    """One trial: the episode of ``params`` (scene keys, planner, measurement, primitives,
    seed) with ``sizes``; returns its record plus its wall time."""
    from nbpe import episode

    t0 = time.perf_counter()
    scene = make_scene(object=params.get("object", "mug"), mass=params.get("mass"),
                       scale=params.get("scale", 1.0), occlusion=params.get("occlusion", "full"))
    prims = tuple(params.get("primitives", "spring+grasp+poke").split("+"))
    cfg = episode.auto_config(
        backend="cpu", **sizes, entropy_threshold=entropy_threshold,
        planner=params.get("planner", "information_gain"),
        measurement=params.get("measurement", "free_space"), primitives=prims)
    result = episode.run_episode(scene, cfg, seed=int(params["seed"]), progress=False)
    rec = episode_record(result)
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def environment(sizes: Mapping[str, int], mode: str) -> dict[str, Any]:
    import jax

    return {"machine": platform.node(), "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "device": str(jax.devices()[0]),
            "jax": jax.__version__, "mode": mode, "sizes": dict(sizes)}


def _label(row: Mapping[str, Any], group_by: Sequence[str]) -> str:
    return ", ".join(str(row[g]) for g in group_by)


def _padded_curves(records: Sequence[Mapping[str, Any]], key: str) -> np.ndarray:
    """``[n, K+1]`` curves, an episode that stopped early holding its last value."""
    n = max(len(r[key]) for r in records)
    return np.asarray([list(r[key]) + [r[key][-1]] * (n - len(r[key])) for r in records],
                      np.float64)


def _save(fig, path: pathlib.Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from nbpe.io import atomic_write_bytes

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


def plot_sweep(out: pathlib.Path, records: Sequence[Mapping[str, Any]],
               group_by: Sequence[str], *, title: str, suffix: str = "") -> list[pathlib.Path]:
    """``curves.png`` (mean entropy and position/rotation error against actions, one line per
    condition) and ``displacement.png`` (largest object displacement per condition, mean and
    95% interval over seeds)."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    from nbpe.trials import mean_ci95

    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault(_label(r["params"], group_by), []).append(r)
    labels = sorted(groups)
    fig = Figure(figsize=(14, 4.2))
    axes = fig.subplots(1, 3)
    styles = [(m, ls) for ls in ("-", "--", ":") for m in "osv^Dx*P"]
    for i, lab in enumerate(labels):
        rs = groups[lab]
        marker, ls = styles[i % len(styles)]
        for ax, key, scale in zip(axes, ("entropy", "position_error", "rotation_error_deg"),
                                  (1.0, 100.0, 1.0), strict=True):
            c = _padded_curves(rs, key).mean(axis=0) * scale
            # Marker and dash differ per condition: identical curves stay distinguishable.
            ax.plot(np.arange(c.size), c, marker=marker, ls=ls, alpha=0.8, label=lab)
    for ax, name in zip(axes, ("belief entropy (nats)", "position error (cm)",
                               "rotation error (deg)"), strict=True):
        ax.set_xlabel("actions executed")
        ax.set_ylabel(name)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{title}: mean over seeds")
    fig.tight_layout()
    curves = out / f"curves{suffix}.png"
    _save(fig, curves)

    fig = Figure(figsize=(max(6, 0.5 * len(labels) + 3), 4.2))
    ax = fig.subplots()
    stats = [mean_ci95(r["displacement_max"] * 1000 for r in groups[lab]) for lab in labels]
    m = np.asarray([s[0] for s in stats])
    err = np.abs(np.asarray([[s[0] - s[1], s[2] - s[0]] for s in stats]).T)
    ax.bar(np.arange(len(labels)), m, yerr=err, capsize=3, color="tab:orange")
    ax.set_xticks(np.arange(len(labels)), labels, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("largest object displacement (mm)")
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(f"{title}: displacement per condition (mean, 95% interval)")
    fig.tight_layout()
    disp = out / f"displacement{suffix}.png"
    _save(fig, disp)
    return [curves, disp]


def run_logged(trials: Sequence[Mapping[str, Any]], run_one: Callable[..., dict[str, Any]], *,
               out: pathlib.Path, sizes: Mapping[str, Any], entropy_threshold: float,
               label: str, progress: bool, stamp: Mapping[str, Any] | None = None
               ) -> list[dict[str, Any]]:
    """Run (or resume) ``trials`` through ``out/trials.jsonl``: each finished trial's record
    ``run_one(params, sizes, entropy_threshold=...)`` is appended the moment it ends, stamped
    with its setting (``sizes`` and the threshold) and ``stamp``. Returns every record.

    Raises:
      ValueError: the log holds trials of another setting (trial ids name the condition and
        seed, not the sizes: resuming would mix them silently).
    """
    from nbpe.trials import TrialLog, run_trials

    out.mkdir(parents=True, exist_ok=True)
    log = TrialLog(out / "trials.jsonl")
    setting = {**sizes, "entropy_threshold": entropy_threshold}
    other = [r["trial_id"] for r in log.load() if r.get("setting") != setting]
    if other:
        raise ValueError(f"--out {out}: its log holds {len(other)} trial(s) run with other "
                         f"settings (other sizes or options) than {setting} (e.g. "
                         f"{other[0]}); use another --out")

    def fn(params: Mapping[str, Any]) -> dict[str, Any]:
        rec = run_one(params, sizes, entropy_threshold=entropy_threshold)
        return {"setting": setting, **(stamp or {}), **rec}

    return run_trials(trials, fn, log, label=label, progress=progress)


def run_sweep(trials: Sequence[Mapping[str, Any]], args: argparse.Namespace, *,
              group_by: Sequence[str], title: str,
              marginals: Sequence[Sequence[str]] = ()) -> list[dict[str, Any]]:
    """Run (or resume) ``trials``, then write ``summary.md``, ``summary.json`` and figures.

    ``marginals``: further groupings (subsets of ``group_by``, averaging over the other
    factors), each written as ``summary_by_<keys>.md/.json`` and ``curves_by_<keys>.png`` /
    ``displacement_by_<keys>.png``: readable where the full grid has too many conditions.
    """
    from nbpe.io import atomic_write_json, atomic_write_text
    from nbpe.trials import format_table, summarize

    sizes = sizes_of(args)
    out = out_of(args)
    records = run_logged(trials, run_one, out=out, sizes=sizes,
                         entropy_threshold=args.entropy_threshold, label=title,
                         progress=not args.no_progress)
    rows = summarize(records, group_by, METRICS)
    table = format_table(rows)
    env = environment(sizes, mode_of(args))
    head = (f"# {title}\n\n{len(records)} trials; sizes {sizes}; device {env['device']}, "
            f"jax {env['jax']}, machine {env['machine']} ({env['cpu_count']} CPUs)\n\n"
            "Cells: mean [95% t interval] over seeds. Errors in m / deg, displacement in m, "
            "times in s.\n\n")
    atomic_write_text(out / "summary.md", head + table)
    atomic_write_json(out / "summary.json", {"environment": env, "group_by": list(group_by),
                                             "metrics": list(METRICS), "rows": rows})
    if not args.no_figures and records:
        plot_sweep(out, records, group_by, title=title)
    for keys in marginals:
        suffix = "_by_" + "_".join(keys)
        m_rows = summarize(records, keys, METRICS)
        atomic_write_text(out / f"summary{suffix}.md", head.replace(
            "over seeds", f"over seeds and every factor but {', '.join(keys)}")
            + format_table(m_rows))
        atomic_write_json(out / f"summary{suffix}.json",
                          {"environment": env, "group_by": list(keys),
                           "metrics": list(METRICS), "rows": m_rows})
        if not args.no_figures and records:
            plot_sweep(out, records, keys, title=f"{title} by {', '.join(keys)}",
                       suffix=suffix)
    print(table)
    print(f"wrote {out}/trials.jsonl, summary.md, summary.json"
          + ("" if args.no_figures else ", curves.png, displacement.png"))
    return records
