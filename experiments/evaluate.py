"""Evaluation of the default run over seeds (issue #6, "Checks").

One trial = one closed-loop episode (``nbpe.episode.run_episode``) on the built-in default scene
(``nbpe.scene.default_scene``: the mug upright with its handle hidden from the camera) with the
CPU default sizes of ``nbpe run``, for one seed. Each finished trial is appended to
``<out>/trials.jsonl`` at once (``nbpe.trials``: write then rename), so a killed run resumes
without rerunning finished seeds.

Writes next to the log:
  * ``summary.md`` / ``summary.json``: the success rate (the estimate within ``1 cm`` and
    ``15 deg`` of the true pose after the episode, which executes at most ``max_actions`` = 5
    actions), actions to success, final errors, object displacement, entropy before and after,
    the belief weight near the true pose, and the wall time per run (mean and 95% interval over
    seeds), one row per seed, and the two checks of the issue stated with their numbers;
  * ``curves.png``: entropy, position error, rotation error and the weight near the true pose
    against the number of actions, one line per seed.

Wall time: the trials of one process share JAX's compiled functions, so the first trial of a
process includes compilation (``first_in_process``) and the others do not; both are reported.

    python experiments/evaluate.py                 # 10 seeds, CPU default sizes (10-15 min)
    python experiments/evaluate.py --quick         # 2 seeds, tiny sizes (numbers meaningless)
    python experiments/evaluate.py --seeds 3 --out /tmp/eval
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import _sweep
import numpy as np

# Full: exactly the CPU defaults of ``nbpe run`` (``nbpe.episode.auto_config(backend="cpu")``).
# Quick: small enough for a test (each episode takes seconds once compiled).
SIZES: dict[str, dict[str, int]] = {
    "full": dict(_sweep.SIZES["full"]),
    "quick": dict(n_hypotheses=16, n_points=60, n_candidates=8, n_waypoints=8, prior_steps=20,
                  max_actions=2),
}
_SIZE_FLAGS = {"n_hypotheses": "--hypotheses", "n_points": "--points",
               "n_candidates": "--candidates", "n_waypoints": "--waypoints",
               "prior_steps": "--prior-steps", "max_actions": "--max-actions"}
RESULTS = pathlib.Path(__file__).resolve().parent / "results" / "evaluate"

# The scenes an evaluation can run (``--setting``): the default one; each built-in object with
# its distinguishing side hidden from the camera (``occlusion="full"``: the camera on -x, the
# feature on +x) or in view (``"none"``); and objects of our own making (eval_objects.py).
SETTINGS: dict[str, dict[str, Any]] = {
    "default": {},
    "mug_visible": dict(object="mug", occlusion="none"),
    **{f"{o}_hidden": dict(object=o, occlusion="full")
       for o in ("bottle", "box", "bowl", "drill")},
    "knob_hidden": dict(own="knob_cylinder", occlusion="full"),
    "knob_visible": dict(own="knob_cylinder", occlusion="none"),
    "thin_plate": dict(own="thin_plate", occlusion="half"),
    "tall_bottle": dict(own="tall_bottle", occlusion="full"),
    "notched_box_hidden": dict(own="notched_box", occlusion="full"),
    "d_puck_hidden": dict(own="d_puck", occlusion="full"),
    "l_bracket": dict(own="l_bracket", occlusion="half"),
}

# Tight success (the mission's bounds) beside the loose one of ``EpisodeConfig``.
TIGHT_POSITION = 0.005     # m
TIGHT_ROTATION_DEG = 5.0
# A belief is "confident" below this entropy (nats) or with its pose spread under the
# configured spread criterion; confident and wrong (> 1 cm or > 15 deg) must never happen.
CONFIDENT_NATS = 0.5

METRICS = ("success", "success_tight", "success_prior", "success_tight_prior",
           "actions_to_success", "actions_to_success_tight", "n_actions", "position_error_final",
           "rotation_error_deg_final", "mean_displacement", "displacement_max",
           "entropy_initial", "entropy_final", "gain_ratio", "stops_outside",
           "confident_wrong", "ess_initial", "true_mass_initial", "true_mass_final", "wall_s")

# Set once per process: the first trial it runs compiles the jitted functions.
_STATE = {"trials_run": 0}


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--quick", action="store_true",
                    help="2 seeds at tiny sizes (a check that the script works, in seconds)")
    ap.add_argument("--seeds", type=int, default=None,
                    help="number of seeds 0..N-1 (default 10; 2 with --quick)")
    ap.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--out", default=None,
                    help="results folder (default experiments/results/evaluate/<full|quick>)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--no-figures", action="store_true", help="skip the figure")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: summarise the trials already in --out's log (e.g. the "
                         "merged log of eval_pool.py's workers)")
    for name, flag in _SIZE_FLAGS.items():
        ap.add_argument(flag, type=int, default=None, dest=name,
                        help=f"override {name} (full default {SIZES['full'][name]})")
    ap.add_argument("--measurement",
                    choices=("free_space", "free_space_and_contact", "calibrated"), default=None,
                    help="measurement model (default: nbpe run's, free_space)")
    ap.add_argument("--contact-window", type=int, default=None,
                    help="EpisodeConfig.contact_window (with free_space_and_contact)")
    ap.add_argument("--finger-stop", choices=("touch", "joint_offset"), default=None,
                    help="EpisodeConfig.finger_stop (default: nbpe run's, touch)")
    ap.add_argument("--collision-scale", type=float, default=None,
                    help="EpisodeConfig.collision_scale (default: nbpe run's, 0.95)")
    ap.add_argument("--sphere-margin", type=float, default=None,
                    help="EpisodeConfig.sphere_margin in m (default: nbpe run's, 0.005)")
    ap.add_argument("--free-space-margin", type=float, default=None,
                    help="EpisodeConfig.free_space_margin in m: the measured sweep's spheres "
                         "shrunk for the free space (default: nbpe run's)")
    ap.add_argument("--free-space-test", choices=("cells", "surface"), default=None,
                    help="EpisodeConfig.free_space_test: a hypothesis' cell is measured free "
                         "where its centre (cells) or its own surface (surface) was swept")
    ap.add_argument("--entropy-threshold", type=float, default=0.3,
                    help="stop an episode below this belief entropy (nats; nbpe run's default)")
    ap.add_argument("--setting", choices=tuple(SETTINGS), default="default",
                    help="the scene (default: nbpe run's default scene); see SETTINGS")
    ap.add_argument("--planner", choices=("information_gain", "random", "touch_only",
                                          "ignore_stop"), default=None,
                    help="EpisodeConfig.planner (default: nbpe run's, information_gain)")
    ap.add_argument("--refine", nargs="?", const="all", default=None,
                    choices=("all", "prior", "no", "checks"),
                    help="resample-move after the prior and every update ('all', the bare "
                         "flag), after the prior only ('prior': RefineConfig.after_updates "
                         "False), after every update under the physics check's replays "
                         "('checks': RefineConfig.check_evidence), or never ('no'; default: "
                         "nbpe run's)")
    ap.add_argument("--physics-check", action=argparse.BooleanOptionalAction, default=None,
                    help="replay each action in physics at the top hypotheses "
                         "(EpisodeConfig.physics_check; default: nbpe run's)")
    ap.add_argument("--check-stops", choices=("waypoint", "step"), default=None,
                    help="the physics check compares the stops at the waypoint or at the "
                         "physics step (PhysicsCheck.sub_waypoint; default: nbpe run's)")
    ap.add_argument("--check-unchecked", choices=("kinematic", "agree"), default=None,
                    help="the hypotheses the physics check does not replay: weighed at their "
                         "kinematic stop, or spared (PhysicsCheck.unchecked; default: nbpe "
                         "run's, agree)")
    ap.add_argument("--check-sigma", type=float, default=None,
                    help="PhysicsCheck.sigma, waypoints (default: nbpe run's)")
    ap.add_argument("--check-signature", type=_signature, default=None,
                    metavar="DEG[,EPS[,TURN]]",
                    help="compare where the hand was pushed at the stop (the F/T wrench's and "
                         "joints' direction) with the replays', width DEG and floor EPS, each "
                         "hypothesis' term the mean over it turned by +-TURN deg, in the "
                         "physics check and the turn search (PhysicsCheck / TurnSearch."
                         "signature_sigma_deg, _eps, _turn_deg; 0: off; default: nbpe run's)")
    ap.add_argument("--check-neighbours", type=_neighbours, default=None, metavar="MM,DEG",
                    help="replay a hypothesis whose replay disagrees with the robot in kind "
                         "at its neighbours shifted by MM and turned by DEG "
                         "(PhysicsCheck.neighbour_position / neighbour_rotation_deg; 0,0: "
                         "none; default: nbpe run's)")
    ap.add_argument("--physics-planning", type=_physics_planning, default=None,
                    metavar="N,K[,stops]",
                    help="re-rank the fast model's N best candidates by physics replays at the "
                         "K heaviest hypotheses (their stops and, with the check's signature "
                         "on, where the hand is pushed; N,K,stops: the stops alone), or "
                         "(N,kinematic) by their kinematic stops at every hypothesis "
                         "(EpisodeConfig.physics_planning; 0: off; default: nbpe run's)")
    ap.add_argument("--view-free-space", action=argparse.BooleanOptionalAction, default=None,
                    help="weigh the prior's hypotheses by the view's free space at its pixels "
                         "(EpisodeConfig.view_free_space; default: nbpe run's)")
    ap.add_argument("--mode-planning", type=_mode_planning, default=None,
                    metavar="W[,DEG[,M]]",
                    help="add W x each candidate's expected information about the belief's "
                         "mode to its score, the modes DEG deg apart (default 30), at most M "
                         "(default 8) (EpisodeConfig.mode_planning = gain.ModePlanning(weight=W, "
                         "split=belief.ModeSplit(DEG, max_modes=M)); 0: off; default: nbpe "
                         "run's)")
    ap.add_argument("--sdf-planning", type=int, default=None, metavar="N",
                    help="score the fast model's N best candidates again with the cell-free "
                         "stop (the object's signed distance at the hand's and the wrist's "
                         "covering spheres; EpisodeConfig.sdf_planning; 0: off; default: nbpe "
                         "run's)")
    ap.add_argument("--sweep-directions", type=int, default=None, metavar="K",
                    help="draws of (approach, roll, aimed hand point) per candidate, the one "
                         "whose hand sweeps the most disagreement kept "
                         "(ActionConfig.sweep_directions; default: nbpe run's)")
    ap.add_argument("--oversample", type=int, default=None, metavar="N",
                    help="draw and build N x A candidates and score the first A valid "
                         "(ActionConfig.oversample; default: nbpe run's)")
    ap.add_argument("--prior-overlap", choices=("matmul", "fused"), default=None,
                    help="how the prior's exact eq. 1 overlap is computed "
                         "(PriorConfig.overlap_form; default: nbpe run's)")
    ap.add_argument("--push-check", action=argparse.BooleanOptionalAction, default=None,
                    help="replay the chosen action at the heaviest hypotheses and refuse it "
                         "while it would push the object (EpisodeConfig.push_check; default: "
                         "nbpe run's)")
    ap.add_argument("--estimator", choices=("best", "densest", "mode_mean"), default=None,
                    help="the reported pose (EpisodeConfig.estimator; default: nbpe run's)")
    ap.add_argument("--turn-search", action=argparse.BooleanOptionalAction, default=None,
                    help="refine the reported pose by the turn about the vertical that physics' "
                         "replays of the executed actions agree with best "
                         "(EpisodeConfig.turn_search; default: nbpe run's)")
    ap.add_argument("--turn-modes", type=_positive_int, default=None, metavar="M",
                    help="the turn search also searches up to M - 1 other modes of the belief "
                         "and reports the one whose best turn scores highest "
                         "(TurnSearch.modes; 1: the estimate's alone; default: nbpe run's)")
    ap.add_argument("--turn-edge", action=argparse.BooleanOptionalAction, default=None,
                    help="while the turn search's best turn lies on the edge of the turns "
                         "searched, search one step further (TurnSearch.follow_edge; "
                         "default: nbpe run's)")
    ap.add_argument("--rest", action=argparse.BooleanOptionalAction, default=None,
                    help="settle the reported pose on the table, on its nearest stable face, "
                         "before the turn search (the estimate alone, unless with "
                         "--rest-hypotheses); --no-rest: neither (EpisodeConfig.rest; "
                         "default: nbpe run's, both)")
    ap.add_argument("--rest-hypotheses", action=argparse.BooleanOptionalAction, default=None,
                    help="with --rest, also settle the prior's hypotheses on the table "
                         "(RestConfig.hypotheses)")
    ap.add_argument("--relocalise", choices=("reset", "transport", "mixture"), default=None,
                    help="after a detected motion: build the belief again or move it "
                         "(MotionConfig.relocalise; default: nbpe run's)")
    ap.add_argument("--spread-stop", action=argparse.BooleanOptionalAction, default=None,
                    help="stop once the pose spread is small (default: nbpe run's)")
    ap.add_argument("--gentle", action=argparse.BooleanOptionalAction, default=None,
                    help="--no-gentle: the fixed 3 N wrench threshold, no speed limit and no "
                         "start-contact check (EpisodeConfig.gentle = None, "
                         "GainConfig.max_start_contact = None; default: nbpe run's)")
    args = ap.parse_args(argv)
    if args.seeds is None:
        args.seeds = 2 if args.quick else 10
    if args.seeds < 1:
        ap.error(f"--seeds: must be >= 1, got {args.seeds}")
    if args.first_seed < 0:
        ap.error(f"--first-seed: must be >= 0, got {args.first_seed}")
    for name, flag in _SIZE_FLAGS.items():
        v = getattr(args, name)
        if v is not None and v < 1:
            ap.error(f"{flag}: must be a positive integer, got {v}")
    if args.contact_window is not None and args.contact_window < 0:
        ap.error(f"--contact-window: must be >= 0, got {args.contact_window}")
    if args.collision_scale is not None and not 0.0 < args.collision_scale <= 1.0:
        ap.error(f"--collision-scale: must lie in (0, 1], got {args.collision_scale}")
    if args.sphere_margin is not None and not 0.0 <= args.sphere_margin <= 0.02:
        ap.error(f"--sphere-margin: must lie in [0, 0.02] m, got {args.sphere_margin}")
    if args.free_space_margin is not None and not 0.0 <= args.free_space_margin <= 0.01:
        ap.error(f"--free-space-margin: must lie in [0, 0.01] m, got {args.free_space_margin}")
    if not (math.isfinite(args.entropy_threshold) and args.entropy_threshold >= 0):
        ap.error(f"--entropy-threshold: must be finite and >= 0, got {args.entropy_threshold}")
    return args


def mode_of(args: argparse.Namespace) -> str:
    return "quick" if args.quick else "full"


def _positive_int(text: str) -> int:
    """A positive integer (``--turn-modes``)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _mode_planning(text: str) -> str:
    """``W[,DEG[,M]]``: a weight >= 0, a separation in (0, 180] deg, a positive count; kept as
    text, the log's parameter."""
    parts = text.split(",")
    try:
        w = float(parts[0])
        deg = float(parts[1]) if len(parts) > 1 else 30.0
        m = int(parts[2]) if len(parts) > 2 else 8
    except ValueError:
        w = -1.0
    if len(parts) > 3 or not (math.isfinite(w) and w >= 0) or w > 0 and not (
            0 < deg <= 180 and m >= 1):
        raise argparse.ArgumentTypeError(f"expected W[,DEG[,M]] (W >= 0, 0 < DEG <= 180, "
                                         f"M >= 1), got {text!r}")
    return text


def _physics_planning(text: str) -> str:
    """``N,K`` (two positive integers), ``N,K,stops``, ``N,kinematic`` or ``0``; kept as
    text, the log's parameter."""
    parts = text.split(",")
    if len(parts) == 3 and parts[2] == "stops" and parts[1] != "kinematic":
        parts = parts[:2]
    if text != "0" and (len(parts) != 2 or not all(
            p.isdigit() and int(p) > 0 for p in (parts[:1] if parts[-1] == "kinematic"
                                                  else parts))):
        raise argparse.ArgumentTypeError(f"expected N,K (positive integers), N,K,stops, "
                                         f"N,kinematic or 0, got {text!r}")
    return text


def _signature(text: str) -> str:
    """``--check-signature DEG[,EPS[,TURN]]``: validated, kept as text (it travels with the
    sizes)."""
    try:
        vals = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DEG[,EPS[,TURN]], got {text!r}") from None
    if not 1 <= len(vals) <= 3 or not vals[0] >= 0 or (len(vals) >= 2 and not 0 < vals[1] < 1) \
            or (len(vals) == 3 and not 0 <= vals[2] <= 30):
        raise argparse.ArgumentTypeError(f"expected DEG >= 0, 0 < EPS < 1 and 0 <= TURN <= 30, "
                                         f"got {text!r}")
    return text


def _signature_values(text: Any, check: Any) -> dict[str, float]:
    """The ``signature_*`` fields of a ``--check-signature`` value; what it leaves out is
    ``check``'s (logs made before the floor could be given hold a number)."""
    parts = [float(p) for p in str(text).split(",")]
    out = {"signature_sigma_deg": parts[0],
           "signature_eps": float(getattr(check, "signature_eps", 0.2)),
           "signature_turn_deg": float(getattr(check, "signature_turn_deg", 0.0))}
    for name, v in zip(("signature_eps", "signature_turn_deg"), parts[1:], strict=False):
        out[name] = v
    return out


def _neighbours(text: str) -> str:
    """``MM,DEG`` (two finite numbers >= 0); kept as text, the log's parameter."""
    try:
        mm, deg = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MM,DEG (two numbers), got {text!r}") \
            from None
    if not (math.isfinite(mm) and math.isfinite(deg) and mm >= 0 and deg >= 0):
        raise argparse.ArgumentTypeError(f"expected MM,DEG >= 0, got {text!r}")
    return text


def sizes_of(args: argparse.Namespace) -> dict[str, int]:
    sizes = dict(SIZES[mode_of(args)])
    for name in _SIZE_FLAGS:
        if getattr(args, name) is not None:
            sizes[name] = int(getattr(args, name))
    # Model options other than nbpe run's defaults travel with the sizes: they are overrides
    # of the same configuration, and a log made with other ones is refused like other sizes.
    for name in ("measurement", "contact_window", "finger_stop", "collision_scale",
                 "sphere_margin", "free_space_margin", "free_space_test", "planner", "refine",
                 "spread_stop", "physics_check", "check_stops", "check_unchecked", "check_sigma",
                 "check_signature", "check_neighbours", "physics_planning", "sdf_planning",
                 "mode_planning", "view_free_space", "push_check",
                 "relocalise", "estimator", "sweep_directions", "oversample", "prior_overlap",
                 "gentle", "turn_search", "turn_modes", "turn_edge", "rest", "rest_hypotheses"):
        if getattr(args, name, None) is not None:
            sizes[name] = getattr(args, name)
    return sizes


def trials_of(args: argparse.Namespace) -> list[dict[str, Any]]:
    return [dict(scene=args.setting, seed=s)
            for s in range(args.first_seed, args.first_seed + args.seeds)]


def scene_of(setting: str) -> Any:
    """The scene of a ``SETTINGS`` entry."""
    from nbpe import scene as scene_mod

    spec = dict(SETTINGS[setting])
    if not spec:
        return scene_mod.default_scene()
    own = spec.pop("own", None)
    if own is not None:
        import eval_objects

        spec.update(eval_objects.object_args(own))
    return _sweep.make_scene(**spec)


def config_of(sizes: Mapping[str, Any], entropy_threshold: float) -> Any:
    """The episode configuration: the CPU defaults with ``sizes`` and options applied."""
    from nbpe import belief, episode, refine

    opts = dict(sizes)
    switches = {}
    if "refine" in opts:
        when = opts.pop("refine")
        when = {True: "all", False: "no"}.get(when, when)  # logs made with the boolean flag
        switches["refine"] = None if when == "no" else refine.RefineConfig(
            after_updates=when != "prior", check_evidence=when == "checks")
    signature = opts.pop("check_signature", None)
    if signature is not None:
        base = episode.EpisodeConfig()
        if base.turn_search is not None and opts.get("turn_search", True):
            opts.pop("turn_search", None)
            switches["turn_search"] = dataclasses.replace(
                base.turn_search, **_signature_values(signature, base.turn_search))
        opts["check_signature"] = signature  # for the physics check below
    if {"physics_check", "check_stops", "check_unchecked", "check_sigma",
            "check_neighbours", "check_signature"} & set(opts):
        from nbpe import physics_check

        check = episode.EpisodeConfig().physics_check or physics_check.PhysicsCheck()
        if "check_stops" in opts:
            check = dataclasses.replace(check, sub_waypoint=opts.pop("check_stops") == "step")
        if "check_unchecked" in opts:
            check = dataclasses.replace(check, unchecked=opts.pop("check_unchecked"))
        if "check_sigma" in opts:
            check = dataclasses.replace(check, sigma=float(opts.pop("check_sigma")))
        if "check_signature" in opts:
            check = dataclasses.replace(check,
                                        **_signature_values(opts.pop("check_signature"), check))
        if "check_neighbours" in opts:
            mm, deg = (float(p) for p in opts.pop("check_neighbours").split(","))
            check = dataclasses.replace(check, neighbour_position=float(mm) / 1000.0,
                                        neighbour_rotation_deg=float(deg))
        switches["physics_check"] = check if opts.pop("physics_check", True) else None
    if "push_check" in opts:
        from nbpe import physics_check

        switches["push_check"] = physics_check.PushCheck() if opts.pop("push_check") else None
    if "physics_planning" in opts:
        from nbpe import physics_check

        n_k = opts.pop("physics_planning")
        n, k, only = (n_k.split(",") + ["", ""])[:3]
        switches["physics_planning"] = None if n_k == "0" else (
            physics_check.PhysicsPlanning(int(n), stops="kinematic") if k == "kinematic"
            else physics_check.PhysicsPlanning(int(n), int(k), signature=only != "stops"))
    if "view_free_space" in opts:
        switches["view_free_space"] = belief.ViewFreeSpace() if opts.pop("view_free_space") \
            else None
    if "mode_planning" in opts:
        from nbpe import gain

        parts = str(opts.pop("mode_planning")).split(",")
        weight = float(parts[0])
        split = belief.ModeSplit(float(parts[1]) if len(parts) > 1 else 30.0,
                                 max_modes=int(parts[2]) if len(parts) > 2 else 8)
        switches["mode_planning"] = gain.ModePlanning(weight=weight, split=split) \
            if weight > 0 else None
    if "sdf_planning" in opts:
        from nbpe import sdf

        n = int(opts.pop("sdf_planning"))
        if n < 0:
            raise SystemExit(f"--sdf-planning must be >= 0, got {n}")
        switches["sdf_planning"] = sdf.SdfPlanning(candidates=n) if n else None
    if {"sweep_directions", "oversample"} & set(opts):
        acts = episode.EpisodeConfig().actions
        for name in ("sweep_directions", "oversample"):
            if name in opts:
                acts = dataclasses.replace(acts, **{name: int(opts.pop(name))})
        switches["actions"] = acts
    if "prior_overlap" in opts:
        switches["prior"] = dataclasses.replace(episode.EpisodeConfig().prior,
                                                overlap_form=opts.pop("prior_overlap"))
    if "relocalise" in opts:
        from nbpe import motion

        switches["look_again"] = motion.MotionConfig(relocalise=opts.pop("relocalise"))
    if "turn_search" in opts:
        from nbpe import turn_search

        switches["turn_search"] = turn_search.TurnSearch() if opts.pop("turn_search") else None
    search_fields = {field: kind(opts.pop(name)) for name, field, kind in (
        ("turn_modes", "modes", int), ("turn_edge", "follow_edge", bool)) if name in opts}
    if search_fields:
        search = switches.get("turn_search", episode.EpisodeConfig().turn_search)
        if search is not None:
            switches["turn_search"] = dataclasses.replace(search, **search_fields)
    if "rest" in opts or "rest_hypotheses" in opts:
        from nbpe import resting

        hyp = bool(opts.pop("rest_hypotheses", False))
        switches["rest"] = resting.RestConfig(hypotheses=hyp) if opts.pop("rest", hyp) else None
    if "spread_stop" in opts:
        switches["spread_stop"] = belief.SpreadCriterion() if opts.pop("spread_stop") else None
    if "gentle" in opts and not opts.pop("gentle"):
        from nbpe import gain

        switches["gentle"] = None
        switches["gain"] = gain.GainConfig(max_start_contact=None)
    return episode.auto_config(backend="cpu", **opts, **switches,
                               entropy_threshold=entropy_threshold)


def _true_mass(poses: np.ndarray, log_w: np.ndarray, true_pose: np.ndarray, *,
               max_pos: float, max_rot_deg: float) -> float:
    """Belief weight on hypotheses within ``max_pos`` (m) and ``max_rot_deg`` of the true pose.

    ``poses [H, 7]`` (position + wxyz), ``log_w [H]`` normalised; ``true_pose [7]``.
    """
    w = np.exp(np.asarray(log_w, np.float64))
    pos = np.linalg.norm(poses[:, :3] - true_pose[None, :3], axis=1)
    q = poses[:, 3:] / np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    qt = true_pose[3:] / np.linalg.norm(true_pose[3:])
    # Angle between unit quaternions: 2 acos |<q, q_t>| (q and -q are the same rotation).
    rot = np.degrees(2.0 * np.arccos(np.clip(np.abs(q @ qt), 0.0, 1.0)))
    near = (pos < max_pos) & (rot < max_rot_deg)
    return float(np.sum(np.where(near, w, 0.0)))


def is_confident(final: Any, config: Any, fit: Any) -> bool:
    """Whether the loop's belief ``final`` (a snapshot) claims to know the pose: its entropy
    below ``CONFIDENT_NATS`` or its pose spread below ``config.spread_stop``, and the model
    explaining the view at its estimate (``fit``: ``nbpe.view_fit.ViewFit``, or None when the
    check was off)."""
    crit = config.spread_stop
    spread_met = crit is not None and final.position_spread < crit.position \
        and final.rotation_spread_deg < crit.rotation_deg
    return bool((final.entropy < CONFIDENT_NATS or spread_met)
                and (fit is None or fit.explained))


# Rotation-error bins (deg) of :func:`weight_by_error`: at the truth, the mode's width, another
# turn or handle angle, and the object turned over.
ERROR_BINS_DEG = (5.0, 15.0, 45.0, 135.0)


def weight_by_error(poses: np.ndarray, log_w: np.ndarray, true_pose: np.ndarray,
                    symmetry: Any) -> dict[str, Any]:
    """Where a belief's weight lies against the true pose, modulo the object's symmetries: the
    weight in each rotation-error bin (``ERROR_BINS_DEG``: 0-5, 5-15, 15-45, 45-135, 135-180
    deg) and the weight more than 1 cm off at the centroid. Why: a weighted pose spread that
    stays wide says that some weight is far from the mode, not whether it sits at another
    handle angle, upside down or just beside the truth."""
    import jax.numpy as jnp

    from nbpe import se3

    w = np.exp(np.asarray(log_w, np.float64))
    pos, rot = se3.pose_error_sym(jnp.asarray(true_pose, jnp.float32)[None],
                                  jnp.asarray(poses, jnp.float32), symmetry)
    rot = np.degrees(np.asarray(rot, np.float64))
    edges = (0.0, *ERROR_BINS_DEG, np.inf)
    return {"rotation_bins_deg": list(ERROR_BINS_DEG),
            "by_rotation": [float(np.sum(w[(rot >= lo) & (rot < hi)]))
                            for lo, hi in zip(edges[:-1], edges[1:], strict=True)],
            "position_over_1cm": float(np.sum(w[np.asarray(pos) > 0.01]))}


def tilt_error_deg(estimate: np.ndarray, true_pose: np.ndarray) -> float:
    """The estimate's tilt against the true pose (deg): the angle between the world's vertical
    seen in the true body frame and in the estimated one. A turn about the vertical leaves it
    at 0; the rotation error beyond it is the turn. ``estimate``, ``true_pose`` ``[7]``
    (position + wxyz)."""
    from scipy.spatial.transform import Rotation

    def up_in_body(pose: np.ndarray) -> np.ndarray:
        w, x, y, z = np.asarray(pose, np.float64)[3:7]
        return Rotation.from_quat([x, y, z, w]).inv().apply([0.0, 0.0, 1.0])

    c = float(np.clip(np.dot(up_in_body(estimate), up_in_body(true_pose)), -1.0, 1.0))
    return float(np.degrees(np.arccos(c)))


def actions_to_success(position_error: Sequence[float], rotation_error_deg: Sequence[float],
                       *, max_pos: float, max_rot_deg: float) -> int | None:
    """First number of executed actions from which the estimate stays within the success
    bounds until the end of the episode (0: the prior already is and stays); None if the final
    estimate is not within them."""
    ok = [p < max_pos and r < max_rot_deg
          for p, r in zip(position_error, rotation_error_deg, strict=True)]
    if not ok or not ok[-1]:
        return None
    k = len(ok) - 1
    while k > 0 and ok[k - 1]:
        k -= 1
    return k


def evaluation_record(result: Any) -> dict[str, Any]:
    """Flat, JSON-able record of one ``EpisodeResult`` (curves indexed by actions, 0 = prior)."""
    rec = _sweep.episode_record(result)
    cfg = result.config
    true = np.asarray(result.true_pose, np.float64)
    # Against the object's pose at each snapshot, modulo its symmetries (the episode's
    # true_mass); records of episodes without it fall back to the initial pose, no symmetry.
    mass = [s.true_mass if np.isfinite(s.true_mass) else
            _true_mass(s.poses, s.log_w, true, max_pos=cfg.success_position,
                       max_rot_deg=cfg.success_rotation_deg) for s in result.snapshots]
    k = actions_to_success(rec["position_error"], rec["rotation_error_deg"],
                           max_pos=cfg.success_position, max_rot_deg=cfg.success_rotation_deg)
    disp = rec["displacement"]
    tight = [p < TIGHT_POSITION and r < TIGHT_ROTATION_DEG
             for p, r in zip(rec["position_error"], rec["rotation_error_deg"], strict=True)]
    loose = [p < cfg.success_position and r < cfg.success_rotation_deg
             for p, r in zip(rec["position_error"], rec["rotation_error_deg"], strict=True)]
    k_tight = actions_to_success(rec["position_error"], rec["rotation_error_deg"],
                                 max_pos=TIGHT_POSITION, max_rot_deg=TIGHT_ROTATION_DEG)
    final = result.snapshots[-1]
    from nbpe import objects

    symmetry = objects.symmetries(result.scene.load_objects()[0])
    fit = result.view_fit
    confident = is_confident(final, cfg, fit)
    expected = float(np.sum(rec["expected_gain"])) if result.steps else 0.0
    outside = [float(np.sum(s.predicted_stop_distribution[max(0, s.stop_time - 1):
                                                          s.stop_time + 2])) < 1e-3
               for s in result.steps]
    # The same against the stops the physics check weighed the hypotheses by (each at its
    # replay or kinematic stop; None where no check ran).
    outside_checked = [None if s.checked_stop_distribution is None else float(
        np.sum(s.checked_stop_distribution[max(0, s.stop_time - 1):s.stop_time + 2])) < 1e-3
        for s in result.steps]
    rec.update({
        "success_tight": float(tight[-1] and len(result.steps) <= cfg.max_actions),
        "success_prior": float(loose[0]),
        "success_tight_prior": float(tight[0]),
        "actions_to_success_tight": k_tight,
        "gain_ratio": float(np.sum(rec["realised_gain"]) / expected) if expected > 0 else None,
        "stop_outside": outside,
        "stops_outside": float(np.mean(outside)) if outside else None,
        "stop_outside_checked": outside_checked,
        "confident": float(confident),
        "confident_wrong": float(confident and not loose[-1]),
        "position_spread": [s.position_spread for s in result.snapshots],
        "rotation_spread_deg": [s.rotation_spread_deg for s in result.snapshots],
        "ess_before_move": [None if math.isnan(s.ess_before_move) else s.ess_before_move
                            for s in result.steps],
        # The second look (EpisodeConfig.look_again): whether a motion was detected after each
        # action (None: no second look), beside the true displacement ``displacement``.
        "motion_detected": [s.motion_detected for s in result.steps],
        # The physics check's replays: the share of the replayed weight whose stop agreed with
        # the observed one, per action (None: no check).
        "physics_agreement": [None if math.isnan(s.physics_checked_mass)
                              or s.physics_checked_mass <= 0
                              else s.physics_agreeing_mass / s.physics_checked_mass
                              for s in result.steps],
        "ess": [s.ess for s in result.snapshots],
        # The physics re-ranking's expected information of each chosen action (None: off).
        # Candidates refused per action because the robot's start penetrated the object.
        "blocked_starts": [s.blocked_starts for s in result.steps],
        "push_refused": [s.push_refused for s in result.steps],
        "physics_expected_gain": [None if math.isnan(s.physics_expected_gain)
                                  else s.physics_expected_gain for s in result.steps],
        # --mode-planning: each chosen action's expected and realised information about the
        # belief's mode (nats) and the modes' weights before it (None: off).
        "mode_gain_expected": [None if math.isnan(s.mode_gain_expected)
                               else s.mode_gain_expected for s in result.steps],
        "mode_gain_realised": [None if math.isnan(s.mode_gain_realised)
                               else s.mode_gain_realised for s in result.steps],
        "mode_mass": [s.mode_mass for s in result.steps],
        "true_mass": mass,
        "true_mass_initial": mass[0],
        "true_mass_final": mass[-1],
        "weight_by_error_initial": weight_by_error(result.snapshots[0].poses,
                                                   result.snapshots[0].log_w, true, symmetry),
        "weight_by_error_final": weight_by_error(final.poses, final.log_w, true, symmetry),
        "view_fit": None if fit is None else fit.as_dict(),
        "entropy_initial": rec["entropy"][0],
        "ess_initial": result.snapshots[0].ess,
        "success": float(result.solved() and len(result.steps) <= cfg.max_actions),
        "actions_to_success": k,
        "mean_displacement": float(np.mean(disp)) if disp else 0.0,
        # The observed stop (waypoint index; T = the action completed) and the probability
        # the planner gave that outcome: how often its model anticipated what happened.
        "stop_times": [s.stop_time for s in result.steps],
        "n_waypoints": cfg.n_waypoints,
        "p_predicted_observed_stop": [
            float(s.predicted_stop_distribution[s.stop_time])
            if 0 <= s.stop_time < len(s.predicted_stop_distribution) else None
            for s in result.steps],
        # Probability the planner gave to stopping at or before the observed stop: ~0 means
        # the hand stopped earlier than every hypothesis predicted (no free-space evidence).
        "p_predicted_stop_by_observed": [
            float(np.sum(s.predicted_stop_distribution[:s.stop_time + 1]))
            for s in result.steps],
        "stage_timings": dict(result.timings),
        # The reported estimate per snapshot and the true pose (position + wxyz), and the
        # estimate's tilt against it (deg): what of the rotation error is not a turn about
        # the vertical.
        "true_pose": true.tolist(),
        "estimates": [np.asarray(s.estimate, np.float64).tolist() for s in result.snapshots],
        "tilt_error_deg": [tilt_error_deg(s.estimate, true) for s in result.snapshots],
        # EpisodeConfig.rest: the final estimate's tilt from its nearest stable orientation
        # and its gap to the table before settling, and whether it was settled.
        "settled": None if result.settled is None else {
            "settled": result.settled.settled, "tilt_deg": result.settled.tilt_deg,
            "gap_mm": result.settled.gap * 1000.0, "why": result.settled.why},
        # EpisodeConfig.turn_search: the turn it moved the estimate by, and its cost.
        "turn_search": None if result.turn_search is None else {
            **result.turn_search.summary(),
            # Each turn's terms, so that other rules can be judged from the same run.
            "offsets_deg": result.turn_search.offsets_deg.tolist(),
            "check": result.turn_search.check.tolist(),
            "view": result.turn_search.view.tolist(), "grid": result.turn_search.grid.tolist()},
        # TurnSearch.modes > 1: whether another mode explained the touches about as well
        # (EpisodeResult.ambiguous; None where no other mode was searched).
        "ambiguous": None if result.turn_search is None or result.config.turn_search.modes <= 1
        else bool(result.ambiguous()),
        "ambiguous_nats": None if result.config.turn_search is None
        else result.config.turn_search.switch_nats,
        # Both estimators' errors per snapshot (whichever the episode reports): the tight
        # success of each, from one run.
        "errors_by_estimator": {name: [list(s.errors[name]) if name in s.errors else None
                                       for s in result.snapshots]
                                for name in result.snapshots[-1].errors},
        "success_tight_by_estimator": {
            name: float(result.snapshots[-1].errors[name][0] < TIGHT_POSITION
                        and result.snapshots[-1].errors[name][1] < TIGHT_ROTATION_DEG
                        and len(result.steps) <= cfg.max_actions)
            for name in result.snapshots[-1].errors},
    })
    return rec


def run_one(params: Mapping[str, Any], sizes: Mapping[str, int], *,
            entropy_threshold: float) -> dict[str, Any]:
    """One trial: the default scene, the CPU configuration with ``sizes``, seed ``params``."""
    from nbpe import episode

    first = _STATE["trials_run"] == 0
    t0 = time.perf_counter()
    cfg = config_of(sizes, entropy_threshold)
    result = episode.run_episode(scene_of(params.get("scene", "default")), cfg,
                                 seed=int(params["seed"]), progress=False)
    rec = evaluation_record(result)
    rec["wall_s"] = time.perf_counter() - t0
    rec["first_in_process"] = first
    _STATE["trials_run"] += 1
    return rec


def _git_commit() -> str:
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, text=True,
                              capture_output=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, text=True, capture_output=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if not head:  # not a git checkout (e.g. an exported tree)
        return "unknown"
    return head + (" (uncommitted changes)" if dirty else "")


def _fmt(v: Any, scale: float = 1.0, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v * scale:.{digits}g}"


MOVED = 0.005  # m: a push above this must be detected by the second look


def _motion_line(records: Sequence[Mapping[str, Any]]) -> str:
    """The second look against the simulator's truth: pushes above ``MOVED`` detected, and
    detections without one."""
    pairs = [(d, m) for r in records
             for d, m in zip(r["displacement"], r.get("motion_detected") or [], strict=False)
             if m is not None]
    if not pairs:
        return "- second look: off"
    big = [m for d, m in pairs if d > MOVED]
    false = sum(bool(m) for d, m in pairs if d <= MOVED)
    return (f"- second look: pushes above {MOVED * 1000:g} mm detected **{sum(big)}/{len(big)}**;"
            f" detections without one {false}/{len(pairs) - len(big)}")


def _ambiguity_line(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """The summary's line on the turn search over several modes (``--turn-modes``): the seeds
    where another mode scored within ``ambiguous_nats`` of the reported one, and how many of
    them ended outside 5 mm / 5 deg; nothing where no seed searched other modes."""
    marked = [r for r in records if r.get("ambiguous") is not None]
    if not marked:
        return []
    amb = [r for r in marked if r["ambiguous"]]
    wrong = [r for r in marked if not r["success_tight"]]
    return [f"- another mode within {marked[0].get('ambiguous_nats')} nats of the reported one "
            f"at the end (the turn search over the belief's modes): **{len(amb)}/{len(marked)}** "
            f"seeds, {sum(not r['success_tight'] for r in amb)} of them not within 5 mm / 5 "
            f"deg; {sum(bool(r['ambiguous']) for r in wrong)} of the {len(wrong)} seeds not "
            f"within 5 mm / 5 deg flagged"]


def summary_text(records: Sequence[Mapping[str, Any]], env: Mapping[str, Any]) -> str:
    """``summary.md``: the checks, the aggregate table and one row per seed."""
    from nbpe.trials import format_table, mean_ci95, summarize

    n = len(records)
    succ = [r for r in records if r["success"]]
    disp = mean_ci95(r["mean_displacement"] for r in records)
    max_actions = env["sizes"]["max_actions"]
    def count(key: str) -> int:
        return int(sum(bool(r.get(key)) for r in records))

    outside = [x for r in records for x in r.get("stop_outside", [])]
    outside_checked = [x for r in records for x in r.get("stop_outside_checked") or []
                       if x is not None]
    ratios = [r["gain_ratio"] for r in records if r.get("gain_ratio") is not None]
    tight_k = [r["actions_to_success_tight"] for r in records
               if r.get("actions_to_success_tight") is not None]
    setting = records[0]["params"].get("scene", "default") if records else "default"
    lines = [
        f"# evaluate: {setting}, over seeds\n",
        f"{n} seeds; sizes {env['sizes']}; entropy threshold {env['entropy_threshold']}; "
        f"device {env['device']}, jax {env['jax']}, machine {env['machine']} "
        f"({env['cpu_count']} CPUs); code {env['commit']}\n",
        "## Checks\n",
        f"- within 5 mm and 5 deg: **{count('success_tight')}/{n}** after the last action "
        f"(at most {max_actions}), {count('success_tight_prior')}/{n} after the prior; "
        f"actions to get there (solved seeds): "
        f"{_fmt(float(np.mean(tight_k)) if tight_k else None)}",
        f"- within 1 cm and 15 deg: **{len(succ)}/{n}** after the last action, "
        f"{count('success_prior')}/{n} after the prior",
        f"- confident (entropy < {CONFIDENT_NATS} nats or pose spread under the stop "
        f"criterion) and wrong (> 1 cm or > 15 deg): **{count('confident_wrong')}** seeds "
        f"({count('confident')} confident)",
        f"- realised / expected gain of the chosen actions: "
        f"{_fmt(float(np.mean(ratios)) if ratios else None)} (mean over seeds); stops "
        f"outside every hypothesis' predicted window (+-1 waypoint): "
        f"{sum(outside)}/{len(outside)} by the planner's fast model, "
        f"{sum(outside_checked)}/{len(outside_checked)} by the physics check's stops "
        f"(replayed or kinematic)",
        _motion_line(records),
        *_ambiguity_line(records),
        f"- mean object displacement per action: **{disp[0] * 1000:.2f} mm** "
        f"[95% interval {disp[1] * 1000:.2f}, {disp[2] * 1000:.2f}]; largest single "
        f"displacement {max(r['displacement_max'] for r in records) * 1000:.1f} mm",
        "",
        "## Mean [95% t interval] over seeds\n",
        "Errors in m / deg, displacement in m, times in s; `actions_to_success` over the "
        "resolved seeds only; `true_mass`: belief weight within 1 cm / 15 deg of the true "
        "pose.\n",
    ]
    rows = summarize(records, (), METRICS)
    lines.append(format_table(rows))
    first = [r["wall_s"] for r in records if r.get("first_in_process")]
    rest = [r["wall_s"] for r in records if not r.get("first_in_process")]
    lines.append(f"Wall time per run: {len(first)} run(s) first in their process (with "
                 f"compilation) {_fmt(np.mean(first) if first else None)} s, the other "
                 f"{len(rest)} {_fmt(np.mean(rest) if rest else None)} s on average.\n")
    steps = [(g, p, q) for r in records
             for g, p, q in zip(r["realised_gain"], r.get("p_predicted_observed_stop", []),
                                r.get("p_predicted_stop_by_observed", []), strict=False)]
    if steps:
        n_s = len(steps)
        lines.append("## Actions\n")
        lines.append(
            f"{n_s} actions: {sum(g < 0.01 for g, _, _ in steps)} realised < 0.01 nats; the "
            f"planner gave the observed stop time probability < 0.01 in "
            f"{sum(p is not None and p < 0.01 for _, p, _ in steps)}, and stopping at or "
            f"before it < 0.01 (the hand stopped earlier than every hypothesis predicted) in "
            f"{sum(q < 0.01 for _, _, q in steps)}.\n")
    lines.append("## Per seed\n")
    lines.append("| seed | resolved | actions to success | actions | pos err (cm) | rot err (deg) "
                 "| entropy | ESS prior | weight near truth | mean disp (mm) | max disp (mm) "
                 "| rotation error per step (deg) | wall (s) | end |")
    lines.append("|" + "---|" * 14)
    for r in sorted(records, key=lambda r: r["params"]["seed"]):
        ents = " → ".join(f"{e:.2f}" for e in r["entropy"])
        mass = " → ".join(f"{m:.2f}" for m in r["true_mass"])
        rots = ", ".join(f"{x:.0f}" for x in r["rotation_error_deg"])
        lines.append(
            f"| {r['params']['seed']} | {'yes' if r['success'] else 'no'} | "
            f"{_fmt(r['actions_to_success'])} | {r['n_actions']} | "
            f"{_fmt(r['position_error_final'], 100)} | {_fmt(r['rotation_error_deg_final'])} | "
            f"{ents} | {_fmt(r['ess_initial'])} | {mass} | "
            f"{_fmt(r['mean_displacement'], 1000)} | {_fmt(r['displacement_max'], 1000)} | "
            f"{rots} | {_fmt(r['wall_s'])}{' (compile)' if r.get('first_in_process') else ''} "
            f"| {r['termination']} |")
    return "\n".join(lines) + "\n"


def plot_curves(out: pathlib.Path, records: Sequence[Mapping[str, Any]]) -> pathlib.Path:
    """``curves.png``: entropy, position error, rotation error and the weight near the true
    pose against the number of executed actions, one line per seed."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(17, 4.2))
    axes = fig.subplots(1, 4)
    styles = [(m, ls) for ls in ("-", "--", ":") for m in "osv^Dx*P"]
    keys = (("entropy", 1.0, "belief entropy (nats)"),
            ("position_error", 100.0, "position error (cm)"),
            ("rotation_error_deg", 1.0, "rotation error (deg)"),
            ("true_mass", 1.0, "weight within 1 cm / 15 deg of truth"))
    for i, r in enumerate(sorted(records, key=lambda r: r["params"]["seed"])):
        marker, ls = styles[i % len(styles)]
        for ax, (key, scale, _) in zip(axes, keys, strict=True):
            c = np.asarray(r[key], np.float64) * scale
            ax.plot(np.arange(c.size), c, marker=marker, ls=ls, alpha=0.8,
                    label=f"seed {r['params']['seed']}")
    for ax, (_, _, name) in zip(axes, keys, strict=True):
        ax.set_xlabel("actions executed")
        ax.set_ylabel(name)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    axes[1].axhline(1.0, color="k", lw=0.8, ls="--")
    axes[2].axhline(15.0, color="k", lw=0.8, ls="--")
    axes[0].legend(fontsize=7, loc="best", ncol=2)
    fig.suptitle("evaluate: default scene, one line per seed (dashed: success bounds)")
    fig.tight_layout()
    path = out / "curves.png"
    _sweep._save(fig, path)
    return path


def _run(args: argparse.Namespace, sizes: Mapping[str, Any], out: pathlib.Path
         ) -> list[dict[str, Any]]:
    """Run (or resume) the trials of ``args`` through ``out/trials.jsonl``."""
    return _sweep.run_logged(trials_of(args), run_one, out=out, sizes=sizes,
                             entropy_threshold=args.entropy_threshold, label="evaluate",
                             progress=not args.no_progress, stamp={"commit": _git_commit()})


def main(argv: Sequence[str] | None = None) -> int:
    from nbpe.compile_cache import enable_compile_cache
    from nbpe.io import atomic_write_json, atomic_write_text
    from nbpe.trials import summarize

    args = _parse(argv)
    enable_compile_cache()
    sizes = sizes_of(args)
    out = pathlib.Path(args.out) if args.out else RESULTS / mode_of(args)
    if args.report_only:
        from nbpe.trials import TrialLog

        if not (out / "trials.jsonl").is_file():
            print(f"evaluate: --report-only: no {out}/trials.jsonl", file=sys.stderr)
            return 2
        records = sorted(TrialLog(out / "trials.jsonl").load(),
                         key=lambda r: int(r["params"]["seed"]))
    else:
        try:
            records = _run(args, sizes, out)
        except ValueError as e:  # a log of another setting
            print(f"evaluate: {e}", file=sys.stderr)
            return 2
    if not records:
        print(f"evaluate: no trials in {out}", file=sys.stderr)
        return 2
    env = {**_sweep.environment(sizes, mode_of(args)), "entropy_threshold":
           args.entropy_threshold, "commit": ", ".join(sorted({r.get("commit", "?")
                                                               for r in records}))}
    text = summary_text(records, env)
    atomic_write_text(out / "summary.md", text)
    atomic_write_json(out / "summary.json", {
        "environment": env, "metrics": list(METRICS),
        "rows": summarize(records, (), METRICS),
        "n_success": int(sum(r["success"] for r in records)), "n_seeds": len(records)})
    if not args.no_figures and records:
        plot_curves(out, records)
    print(text)
    print(f"wrote {out}/trials.jsonl, summary.md, summary.json"
          + ("" if args.no_figures else ", curves.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
