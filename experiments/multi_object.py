"""Scenes with several known objects: joint-gain planning against simpler planners.

Scenes (``--scenes``): ``mug+box`` (mug and box side by side, 16 cm apart) and
``mug+bottle+bowl`` (three objects in a triangle, the bottle behind); the camera is the
default one (the mug's handle hidden). One belief per object, one shared occupancy grid
(``nbpe.multi.run_multi_episode``). Conditions (``--conditions``, planner/measurement):

  * ``joint_gain/free_space``: the expected joint information gain over all objects, with the
    paper's free-space measurement model (the joint factorises);
  * ``joint_gain/free_space_and_contact``: the same with the stop time as evidence (the exact
    non-factorising joint of ``nbpe.joint.joint_gain_contact``, exact marginal updates);
  * ``own_gain/<measurement>``: the objects in turn, each step maximising one object's own gain
    (the single-object planner applied object by object);
  * ``random/free_space``: a uniformly random valid candidate.

All draw from the same candidates (``n_candidates // K`` aimed at each object). One trial
= one episode per scene, planner and seed, appended to ``<out>/trials.jsonl`` the moment it
ends (write then rename); a rerun resumes. Writes ``summary.md`` / ``summary.json`` (mean and
95% interval over seeds), ``curves.png`` (joint entropy = sum of the objects' entropies, mean
position and rotation error over the objects, modulo each object's symmetries, against
actions), ``displacement.png`` (largest
displacement of any object) and ``per_object.png`` (each object's entropy per planner).

    python experiments/multi_object.py --quick              # 10 episodes, a few CPU minutes
    python experiments/multi_object.py --seeds 5 --scenes mug+box
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import _sweep
import numpy as np

# Object placements per scene: (object, x, y) upright on the table, identity yaw.
SCENES: dict[str, tuple[tuple[str, float, float], ...]] = {
    "mug+box": (("mug", 0.0, 0.08), ("box", 0.0, -0.08)),
    "mug+bottle+bowl": (("mug", -0.02, 0.1), ("bottle", 0.1, 0.0), ("bowl", -0.02, -0.1)),
}
CONDITIONS = ("joint_gain/free_space", "own_gain/free_space", "random/free_space",
              "joint_gain/free_space_and_contact", "own_gain/free_space_and_contact")
PLANNERS = ("joint_gain", "own_gain", "random")
METRICS = ("n_actions", "entropy_final", "entropy_drop", "position_error_sym_final",
           "rotation_error_deg_sym_final", "solved", "realised_gain_total", "displacement_max",
           "scoring_s_mean", "wall_s")
_GRID_MARGIN = 0.04  # m of free space around the objects' bounds inside the grid box


def make_scene(name: str):
    """The multi-object scene ``name`` (:data:`SCENES`), its grid box the objects' bounds plus
    a margin (5 mm cells)."""
    from nbpe import scene as scene_mod

    if name not in SCENES:
        raise ValueError(f"scene must be one of {tuple(SCENES)}, got {name!r}")
    specs, lo, hi = [], np.full(3, np.inf), np.full(3, -np.inf)
    for obj, x, y in SCENES[name]:
        spec = scene_mod.ObjectSpec(obj, pose=(x, y, 0.0, 1.0, 0.0, 0.0, 0.0))
        b_lo, b_hi = spec.load().mesh.bounds
        lo = np.minimum(lo, b_lo + [x, y, 0.0])
        hi = np.maximum(hi, b_hi + [x, y, 0.0])
        specs.append(spec)
    lo, hi = lo - _GRID_MARGIN, hi + _GRID_MARGIN
    lo[2] = scene_mod.Scene().grid_lower[2]  # the table: nothing to see below it
    return scene_mod.Scene(objects=tuple(specs), grid_lower=tuple(float(v) for v in lo),
                           grid_upper=tuple(float(v) for v in hi))


def multi_record(result) -> dict[str, Any]:
    """Flat, JSON-able record of one ``MultiEpisodeResult``: joint curves (entropy summed over
    the objects = the joint entropy of independent beliefs; errors averaged, modulo each
    object's symmetries), per-object curves, and the step log."""
    ent = result.entropy_curves()  # [K, n + 1]
    pos = result.position_error_curves()
    rot = result.rotation_error_curves()
    pos_s = result.position_error_sym_curves()
    rot_s = result.rotation_error_sym_curves()
    steps = result.steps
    disp = [max(s.displacements) for s in steps]
    scoring = [s.timings.get("scoring_s", float("nan")) for s in steps]
    return {
        "objects": list(result.names),
        "segment_sizes": list(result.segment_sizes),
        "entropy": ent.sum(axis=0).tolist(),
        # The figures' error curves: modulo each object's symmetries (a box turned by 180
        # degrees, a bottle spun about its axis are not errors); the plain ones as *_plain.
        "position_error": pos_s.mean(axis=0).tolist(),
        "rotation_error_deg": rot_s.mean(axis=0).tolist(),
        "position_error_plain": pos.mean(axis=0).tolist(),
        "rotation_error_deg_plain": rot.mean(axis=0).tolist(),
        "entropy_per_object": ent.tolist(),
        "position_error_plain_per_object": pos.tolist(),
        "rotation_error_deg_plain_per_object": rot.tolist(),
        "position_error_sym_per_object": pos_s.tolist(),
        "rotation_error_deg_sym_per_object": rot_s.tolist(),
        "primitives_executed": [s.primitive for s in steps],
        "aimed_at": [s.aimed_at for s in steps],
        "stop_times": [s.stop_time for s in steps],
        "stop_reasons": [s.stop_reason for s in steps],
        "expected_joint_gain": [s.expected_joint_gain for s in steps],
        "expected_own_gains": [s.expected_own_gains for s in steps],
        "realised_gains": [s.realised_gains for s in steps],
        "displacement": disp,
        "displacements_per_object": [s.displacements for s in steps],
        "n_actions": len(steps),
        "entropy_final": float(ent[:, -1].sum()),
        "entropy_drop": float(ent[:, 0].sum() - ent[:, -1].sum()),
        "position_error_plain_final": float(pos[:, -1].mean()),
        "rotation_error_deg_plain_final": float(rot[:, -1].mean()),
        "position_error_sym_final": float(pos_s[:, -1].mean()),
        "rotation_error_deg_sym_final": float(rot_s[:, -1].mean()),
        "solved": float(np.mean(result.solved())),
        "solved_plain": float(np.mean(result.solved(symmetric=False))),
        "realised_gain_total": float(sum(sum(s.realised_gains) for s in steps)),
        "displacement_max": float(max(disp)) if disp else 0.0,
        "scoring_s_mean": float(np.mean(scoring)) if scoring else None,
        "termination": result.termination,
    }


def run_one(params: Mapping[str, Any], sizes: Mapping[str, int], *,
            entropy_threshold: float) -> dict[str, Any]:
    """One trial: the episode of ``params`` (scene, planner, measurement, seed) with
    ``sizes``."""
    from nbpe import episode, multi

    t0 = time.perf_counter()
    cfg = multi.MultiConfig(
        episode=episode.auto_config(backend="cpu", **sizes,
                                    entropy_threshold=entropy_threshold),
        planner=params["planner"])
    cfg = dataclasses.replace(cfg, episode=dataclasses.replace(
        cfg.episode, measurement=params.get("measurement", "free_space")))
    result = multi.run_multi_episode(make_scene(params["scene"]), cfg,
                                     seed=int(params["seed"]), progress=False)
    rec = multi_record(result)
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def plot_per_object(out: pathlib.Path, records: Sequence[Mapping[str, Any]]) -> pathlib.Path:
    """``per_object.png``: one panel per scene and measurement, each object's mean entropy
    against actions (colour), one line style per planner."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    panels = sorted({(r["params"]["scene"], r["params"].get("measurement", "free_space"))
                     for r in records})
    fig = Figure(figsize=(6 * len(panels), 4.2))
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    styles = {"joint_gain": "-", "own_gain": "--", "random": ":"}
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    for ax, (sc, meas) in zip(axes, panels, strict=True):
        for planner in PLANNERS:
            rs = [r for r in records if r["params"]["scene"] == sc
                  and r["params"].get("measurement", "free_space") == meas
                  and r["params"]["planner"] == planner]
            if not rs:
                continue
            names = rs[0]["objects"]
            n = max(len(r["entropy"]) for r in rs)
            for k, name in enumerate(names):
                c = np.asarray([list(r["entropy_per_object"][k])
                                + [r["entropy_per_object"][k][-1]]
                                * (n - len(r["entropy_per_object"][k])) for r in rs])
                ax.plot(np.arange(n), c.mean(axis=0), ls=styles.get(planner, "-"), marker="o",
                        color=colours[k % len(colours)], alpha=0.8, label=f"{planner}: {name}")
        ax.set_title(f"{sc}, {meas}")
        ax.set_xlabel("actions executed")
        ax.set_ylabel("belief entropy (nats)")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("multi_object: each object's entropy, mean over seeds")
    fig.tight_layout()
    path = out / "per_object.png"
    _sweep._save(fig, path)
    return path


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    _sweep.add_common_args(ap, name="multi_object")
    ap.add_argument("--scenes", nargs="+", choices=tuple(SCENES), default=list(SCENES),
                    help="scenes (default all)")
    ap.add_argument("--conditions", nargs="+", choices=CONDITIONS, default=list(CONDITIONS),
                    help="planner/measurement conditions (default all)")
    args = ap.parse_args(argv)
    if args.tiny and args.conditions == list(CONDITIONS):
        args.conditions = ["joint_gain/free_space", "joint_gain/free_space_and_contact"]
    if args.tiny and args.scenes == list(SCENES):
        args.scenes = ["mug+box"]
    return args


def trials_of(args: argparse.Namespace) -> list[dict]:
    """Every scene x condition x seed; the seed loop is outermost so a partial sweep covers
    every condition."""
    return [dict(scene=sc, planner=c.split("/")[0], measurement=c.split("/")[1], seed=seed)
            for seed in range(_sweep.n_seeds(args)) for sc in args.scenes
            for c in args.conditions]


def main(argv: list[str] | None = None) -> int:
    from nbpe.io import atomic_write_json, atomic_write_text
    from nbpe.trials import format_table, summarize

    args = _parse(argv)
    sizes = _sweep.sizes_of(args)
    out = _sweep.out_of(args)
    try:
        records = _sweep.run_logged(trials_of(args), run_one, out=out, sizes=sizes,
                                    entropy_threshold=args.entropy_threshold,
                                    label="multi_object", progress=not args.no_progress)
    except ValueError as e:  # a log of another setting: one line, no traceback
        raise SystemExit(str(e)) from None
    group_by = ("scene", "planner", "measurement")
    rows = summarize(records, group_by, METRICS)
    table = format_table(rows)
    env = _sweep.environment(sizes, _sweep.mode_of(args))
    head = (f"# multi_object\n\n{len(records)} trials; sizes {sizes} (n_candidates is the "
            f"total over the objects); device {env['device']}, jax {env['jax']}, machine "
            f"{env['machine']} ({env['cpu_count']} CPUs)\n\nCells: mean [95% t interval] "
            "over seeds. entropy = sum over the objects (nats); errors = mean over the "
            "objects (m / deg) modulo each object's symmetries (nbpe.se3.pose_error_sym); "
            "solved = fraction of objects within 1 cm / 15 deg (same errors); "
            "displacement = largest of any object in any action (m); times in s.\n\n")
    atomic_write_text(out / "summary.md", head + table)
    atomic_write_json(out / "summary.json", {"environment": env, "group_by": list(group_by),
                                             "metrics": list(METRICS), "rows": rows})
    if not args.no_figures and records:
        _sweep.plot_sweep(out, records, group_by, title="multi_object")
        plot_per_object(out, records)
    print(table)
    print(f"wrote {out}/trials.jsonl, summary.md, summary.json"
          + ("" if args.no_figures else ", curves.png, displacement.png, per_object.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
