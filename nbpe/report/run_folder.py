"""The run folder: ``metrics.json`` (its documented schema and the check of a loaded file),
``report.md`` and the figures of an episode (:func:`write_run`) or of a multi-object run
(:func:`write_multi_run`)."""

from __future__ import annotations

import os
import pathlib

import numpy as np
from matplotlib.figure import Figure

from nbpe.occupancy import GridSpec
from nbpe.report.figures import (
    _save,
    plot_action,
    plot_belief_cloud,
    plot_episode_curves,
    plot_occupancy,
    plot_turn_search,
)

#: Documented schema of ``metrics.json``: key -> (type, meaning). Nested per-step records are
#: described by :data:`STEP_SCHEMA`. :func:`validate_metrics` checks a loaded file against both.
METRICS_SCHEMA: dict[str, tuple[type | tuple[type, ...], str]] = {
    "schema_version": (int, "version of this schema"),
    "seed": (int, "episode seed"),
    "true_pose": (list, "initial true object pose [x, y, z, qw, qx, qy, qz]"),
    "final_object_pose": (list, "object pose after the last action (it may have been pushed)"),
    "estimated_pose": (list, "the reported estimate after the last update "
                             "(EpisodeConfig.estimator; refined by the turn search when on)"),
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
    "turn_search": ((dict, type(None)), "EpisodeConfig.turn_search's refinement of the "
                    "estimate: offset_deg, kept_deg (the turns averaged), replays, wall_s, "
                    "reach_deg (the largest turn searched), skipped (why it did not run, or "
                    "null); null when off"),
    "rest": ((dict, type(None)), "EpisodeConfig.rest's settling of the estimate on the table: "
             "settled (bool), tilt_deg (from the nearest stable face), gap_m (the upright "
             "estimate's lowest point above the table), why (null, or why it was not settled); "
             "null when off"),
    "view_fit": ((dict, type(None)), "EpisodeConfig.view_fit at the reported estimate: "
                 "n_points (the view's points taken as the object's), far_fraction (of them "
                 "farther than the tolerance from the model's surface), median and p95 (m), "
                 "explained (bool: false means the model does not explain the view, and no stop "
                 "rule stopped the loop on it); null when off"),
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
_SCHEMA_VERSION = 4  # 3: "rest"; 4: "view_fit"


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
    ts = result.turn_search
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
        "turn_search": None if ts is None else ts.summary(),
        "rest": None if result.settled is None else {
            "settled": bool(result.settled.settled), "tilt_deg": float(result.settled.tilt_deg),
            "gap_m": float(result.settled.gap), "why": result.settled.why},
        "view_fit": None if result.view_fit is None else result.view_fit.as_dict(),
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
        ts = result.turn_search
        if ts is not None and ts.skipped is None:
            plot_turn_search(out / "turn_search.png", ts.offsets_deg, ts.check, ts.view,
                             ts.grid, ts.log_lik, kept=ts.kept, offset_deg=ts.offset_deg,
                             title=f"turn search: {ts.replays} replays, estimate turned "
                                   f"{ts.offset_deg:+.1f} deg")
            figs.append(("turn_search.png", "the turn search of the reported pose"))
    atomic_write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "report.md", _report_md(metrics, figs))
    return out


def _rest_lines(rest: dict | None) -> list[str]:
    """The report's line on the settling of the estimate (none when it was off)."""
    if rest is None:
        return []
    if not rest["settled"]:
        return [f"- the estimate was not settled on the table: {rest['why']}."]
    return [f"- the estimate was settled on the table: turned upright by "
            f"{rest['tilt_deg']:.1f} deg onto its nearest stable face and moved "
            f"{-rest['gap_m'] * 1000:+.1f} mm vertically onto the table top."]


def _turn_search_lines(ts: dict | None) -> list[str]:
    """The report's line on the turn search (none when it was off)."""
    if ts is None:
        return []
    if ts["skipped"] is not None:
        return [f"- the turn search of the estimate did not run: {ts['skipped']}."]
    lo, hi = ts["kept_deg"]
    return [f"- the estimate was turned by {ts['offset_deg']:+.1f} deg about the vertical: "
            f"the mean of the turns from {lo:+.0f} to {hi:+.0f} deg that physics' replays of "
            f"every action ({ts['replays']} replays, {ts['wall_s']:.0f} s), the view and the "
            "grid agree with best."]


def _view_fit_lines(fit: dict | None) -> list[str]:
    """The report's line on how well the model explains the view (none when it was off)."""
    if fit is None or fit["n_points"] == 0:
        return []
    share = (f"{100 * fit['far_fraction']:.1f} % of the object's {fit['n_points']} view points "
             f"lie over the tolerance from the model at the estimate (median distance "
             f"{1000 * fit['median']:.1f} mm)")
    if fit["explained"]:
        return [f"- the model explains the view: {share}."]
    return [f"- **the model does not explain the view**: {share}, so no stop rule took the pose "
            "as known. Is the mesh the object's (its scale, its shape), and is the object "
            "alone in the view?"]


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
        f"- **{'solved' if m['solved'] else 'not solved'}**: the estimate is "
        f"{m['position_error'] * 100:.2f} cm and {m['rotation_error_deg']:.1f} deg from the "
        f"true pose (solved: within {cfg['success_position'] * 100:.0f} cm and "
        f"{cfg['success_rotation_deg']:.0f} deg; errors modulo the object's symmetries).",
        f"- uncertainty (entropy of the belief, nats; 0 = one pose): "
        f"{' → '.join(f'{e:.2f}' for e in ent)}"
        + (f" (the loop stops below {cfg['entropy_threshold']})" if ent else ""),
        f"- the loop ended because: {m['termination']}",
        *_rest_lines(m.get("rest")),
        *_turn_search_lines(m["turn_search"]),
        *_view_fit_lines(m.get("view_fit")),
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
