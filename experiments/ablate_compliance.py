"""Compliance ablation: the SoftHand against the same hand made rigid (issue 7, item 3).

Conditions (``nbpe.episode.EpisodeConfig.hand``):
  * ``soft``: the compliant SoftHand; the planner's stop model lets fingers touch and deflect
    up to the joint-offset threshold (eq. 10) before the action stops;
  * ``rigid``: the same hand, geometry and synergy closure with its finger joints made rigid
    in physics (``nbpe.robot.stiffen_hand``), and every hand sphere rigid in the planner's
    model: a touch anywhere stops on the wrench threshold (eq. 11), like a rigid gripper with
    an F/T sensor.
Over objects x seeds (default the five built-in objects, 3 seeds; ``--quick``: the mug, 2
seeds, the small ``quick`` sizes). One trial = one closed-loop episode, appended to
``<out>/trials.jsonl`` the moment it ends (write then rename); a rerun resumes and never
repeats a finished trial.

Metrics per episode: object displacement per action (mean and max, m; rotation in degrees),
actions until the belief entropy fell below ``--entropy-threshold`` (``max_actions`` when it
never did; ``reached_threshold`` says which), final pose error, success (pose within 1 cm /
15 deg of the true initial pose), and how the executed actions stopped (wrench, joint offset,
completed). Writes ``summary.md`` / ``summary.json`` per (hand, object) and
``summary_by_hand.*`` over all objects (mean and 95% t interval over seeds), ``curves*.png``
(entropy and pose error against actions per condition) and ``displacement*.png`` (object
displacement per action, mean and max, per condition).

    python experiments/ablate_compliance.py --quick              # 4 episodes, a few CPU minutes
    python experiments/ablate_compliance.py --objects mug box --seeds 3
    python experiments/ablate_compliance.py --objects mug box --primitives spring+grasp
    python experiments/ablate_compliance.py                      # 5 objects x 2 hands x 3 seeds
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import _sweep
import numpy as np

HANDS = ("soft", "rigid")
ALL_PRIMITIVES = "spring+grasp+poke"
METRICS = ("displacement_mean", "displacement_max", "rotation_deg_mean", "rotation_deg_max",
           "actions_to_threshold", "reached_threshold", "n_actions", "entropy_final",
           "position_error_final", "rotation_error_deg_final", "solved", "stops_wrench",
           "stops_joint_offset", "stops_completed", "wall_s")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    from nbpe.objects import BUILTIN_OBJECTS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    _sweep.add_common_args(ap, name="ablate_compliance")
    for action in ap._actions:  # this sweep's seed defaults differ from the shared help text
        if action.dest == "seeds":
            action.help = "seeds per condition (default 3; 2 with --quick)"
    ap.add_argument("--objects", nargs="+", choices=BUILTIN_OBJECTS, default=None,
                    help=f"objects (default all: {' '.join(BUILTIN_OBJECTS)}; mug with --quick)")
    ap.add_argument("--hands", nargs="+", choices=HANDS, default=list(HANDS),
                    help="hand conditions (default both)")
    ap.add_argument("--occlusion", choices=tuple(_sweep.OCCLUSION_CAMERAS), default="full",
                    help="occlusion level (camera placement; default full: the mug's handle "
                         "hidden)")
    ap.add_argument("--primitives", default=ALL_PRIMITIVES,
                    help=f"primitives the planner may use, '+'-joined (default {ALL_PRIMITIVES}; "
                         "poke locks the fist in both hands, so spring+grasp isolates the "
                         "compliance)")
    args = ap.parse_args(argv)
    bad = [p for p in args.primitives.split("+") if p not in ALL_PRIMITIVES.split("+")]
    if bad or not args.primitives:
        ap.error(f"--primitives: {args.primitives!r} is not a '+'-joined subset of "
                 f"{ALL_PRIMITIVES}")
    mode = _sweep.mode_of(args)
    args.objects = args.objects or (["mug"] if mode != "full" else list(BUILTIN_OBJECTS))
    if args.seeds is None:
        args.seeds = 3 if mode == "full" else 2 if mode == "quick" else 1
    if args.seeds < 1:
        ap.error(f"--seeds: must be >= 1, got {args.seeds}")
    return args


def trials_of(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every hand x object x seed; seeds outermost, hands innermost, so a partial sweep holds
    matched soft/rigid pairs. ``primitives`` is a trial parameter only when restricted (the
    default's trial ids stay those of logs written before the flag existed)."""
    extra = {} if args.primitives == ALL_PRIMITIVES else {"primitives": args.primitives}
    return [dict(hand=hand, object=obj, occlusion=args.occlusion, seed=seed, **extra)
            for seed in range(args.seeds) for obj in args.objects for hand in args.hands]


def actions_to_threshold(entropy: Sequence[float], threshold: float, max_actions: int
                         ) -> tuple[int, bool]:
    """Actions executed until the entropy curve (index 0 = prior) first fell below
    ``threshold``, and whether it did; ``(max_actions, False)`` if it never did (censored)."""
    for k, e in enumerate(entropy):
        if e < threshold:
            return k, True
    return max_actions, False


def compliance_record(result, *, entropy_threshold: float) -> dict[str, Any]:
    """``_sweep.episode_record`` plus the compliance metrics of the module docstring."""
    rec = _sweep.episode_record(result)
    steps = result.steps
    rot = [float(s.object_rotation_deg) for s in steps]
    k, reached = actions_to_threshold(rec["entropy"], entropy_threshold,
                                      result.config.max_actions)
    reasons = [s.stop_reason for s in steps]
    rec.update(
        hand=result.config.hand,
        rotation_deg=rot,
        actions_to_threshold=k, reached_threshold=float(reached),
        stops_wrench=reasons.count("wrench"), stops_joint_offset=reasons.count("joint_offset"),
        stops_completed=reasons.count("completed"),
    )
    return _per_action(rec)


_PER_ACTION = ("displacement_mean", "displacement_max", "rotation_deg_mean", "rotation_deg_max")


def _per_action(rec: dict[str, Any]) -> dict[str, Any]:
    """The per-action displacement metrics from the record's per-action lists; ``None`` (left
    out of the summaries) for an episode that executed no action, whose displacement is not
    a measurement of any action."""
    disp = np.asarray(rec["displacement"], float)
    rot = np.asarray(rec.get("rotation_deg", []), float)
    if disp.size == 0:
        return {**rec, **dict.fromkeys(_PER_ACTION)}
    return {**rec, "displacement_mean": float(disp.mean()), "displacement_max": float(disp.max()),
            "rotation_deg_mean": float(rot.mean()), "rotation_deg_max": float(rot.max())}


def run_one(params: Mapping[str, Any], sizes: Mapping[str, int], *,
            entropy_threshold: float) -> dict[str, Any]:
    """One trial: the episode of ``params`` (hand, object, occlusion, seed) with ``sizes``."""
    from nbpe import episode

    t0 = time.perf_counter()
    scene = _sweep.make_scene(object=params["object"], occlusion=params["occlusion"])
    cfg = episode.auto_config(
        backend="cpu", **sizes, entropy_threshold=entropy_threshold, hand=params["hand"],
        primitives=tuple(params.get("primitives", ALL_PRIMITIVES).split("+")))
    result = episode.run_episode(scene, cfg, seed=int(params["seed"]), progress=False)
    rec = compliance_record(result, entropy_threshold=entropy_threshold)
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def plot_displacement(out: pathlib.Path, records: Sequence[Mapping[str, Any]],
                      group_by: Sequence[str], *, title: str, suffix: str = ""
                      ) -> pathlib.Path:
    """``displacement<suffix>.png``: object displacement per action (mean over the episode's
    actions, and the largest), per condition: mean and 95% interval over seeds, in mm."""
    from matplotlib.figure import Figure

    from nbpe.trials import mean_ci95

    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault(", ".join(str(r["params"][g]) for g in group_by), []).append(r)
    labels = sorted(groups)
    fig = Figure(figsize=(max(7, 0.9 * len(labels) + 4), 4.4))
    axes = fig.subplots(1, 2)
    x = np.arange(len(labels))
    colors = ["tab:blue" if "soft" in lab else "tab:red" for lab in labels]
    for ax, key, name in zip(axes, ("displacement_mean", "displacement_max"),
                             ("mean displacement per action (mm)",
                              "largest displacement of an action (mm)"), strict=True):
        ys_of = {lab: [r[key] * 1000 for r in groups[lab] if r[key] is not None]
                 for lab in labels}
        stats = [mean_ci95(ys_of[lab]) for lab in labels]
        m = np.asarray([s[0] for s in stats])
        err = np.abs(np.asarray([[s[0] - s[1], s[2] - s[0]] for s in stats]).T)
        ax.bar(x, m, yerr=err, capsize=3, color=colors)
        for i, lab in enumerate(labels):  # the seeds themselves: intervals of 2-3 are wide
            ys = ys_of[lab]
            ax.plot(np.full(len(ys), i), ys, "k.", alpha=0.6)
        ax.set_xticks(x, labels, rotation=45, ha="right", fontsize=8)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"{title}: object displacement\n(bars: mean and 95% interval over seeds; "
                 "dots: seeds)", fontsize=10)
    fig.tight_layout()
    path = out / f"displacement{suffix}.png"
    _sweep._save(fig, path)
    return path


def run_sweep(trials: Sequence[Mapping[str, Any]], args: argparse.Namespace
              ) -> list[dict[str, Any]]:
    """Run (or resume) ``trials``; write the summaries and figures; return all records."""
    from nbpe.io import atomic_write_json, atomic_write_text
    from nbpe.trials import format_table, summarize

    sizes = _sweep.sizes_of(args)
    out = _sweep.out_of(args)
    title = "ablate_compliance"
    records = [_per_action(r) for r in _sweep.run_logged(
        trials, run_one, out=out, sizes=sizes, entropy_threshold=args.entropy_threshold,
        label=title, progress=not args.no_progress)]
    env = _sweep.environment(sizes, _sweep.mode_of(args))
    head = (f"# {title}: soft vs rigid hand\n\n{len(records)} trials; sizes {sizes}; entropy "
            f"threshold {args.entropy_threshold} nats; occlusion {args.occlusion}; primitives "
            f"{args.primitives}; device "
            f"{env['device']}, jax {env['jax']}, machine {env['machine']} "
            f"({env['cpu_count']} CPUs)\n\n"
            "Cells: mean [95% t interval] over seeds. Displacement in m (per action: mean over "
            "the episode's actions, max = its largest action; episodes without an action are "
            "left out of these four columns), rotations and rotation errors "
            "in deg, position error in m, times in s; actions_to_threshold counts max_actions "
            "for episodes that never reached the threshold (reached_threshold = fraction that "
            "did); stops_* = actions per episode that stopped on each rule.\n\n")
    tables = []
    for keys, suffix in ((("hand", "object"), ""), (("hand",), "_by_hand")):
        rows = summarize(records, keys, METRICS)
        table = format_table(rows)
        tables.append(table)
        atomic_write_text(out / f"summary{suffix}.md", head + table)
        atomic_write_json(out / f"summary{suffix}.json",
                          {"environment": env, "group_by": list(keys), "metrics": list(METRICS),
                           "entropy_threshold": args.entropy_threshold, "rows": rows})
        if not args.no_figures and records:
            # plot_sweep cannot skip a missing displacement; its displacement figure is
            # redrawn below, so the placeholder 0 never shows.
            _sweep.plot_sweep(out, [{**r, "displacement_max": r["displacement_max"] or 0.0}
                                    for r in records],
                              keys, title=f"{title} by {', '.join(keys)}", suffix=suffix)
            # Replaces plot_sweep's max-only displacement figure with mean and max per action.
            plot_displacement(out, records, keys, title=title, suffix=suffix)
    print("\n".join(tables))
    print(f"wrote {out}/trials.jsonl, summary*.md, summary*.json"
          + ("" if args.no_figures else ", curves*.png, displacement*.png"))
    return records


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    if not math.isfinite(args.entropy_threshold) or args.entropy_threshold < 0:
        raise SystemExit(f"--entropy-threshold must be finite and >= 0, got "
                         f"{args.entropy_threshold}")
    run_sweep(trials_of(args), args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
