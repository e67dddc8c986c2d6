"""The ``nbpe`` command.

    nbpe run [--scene FILE] [--object NAME|MESH] [--seed N] [--out DIR] [sizes...]
    nbpe objects                 list the built-in objects
    nbpe scene [--write FILE]    print (or write) the default scene description
    nbpe estimate (--cloud FILE | --depth FILE --intrinsics FX,FY,CX,CY) --out STATE [...]
    nbpe plan STATE [--out FILE]           the next best action as JSON for a robot driver
    nbpe update STATE OUTCOME [--cloud F]  fold the robot's measured outcome into the state

User errors (bad arguments, unreadable files, invalid or implausible scenes, a run too large
for the machine) print one line on stderr that names the input and the fix, and exit with
status 2, before anything is computed or written; an interrupted run exits with 130 and leaves
only complete files behind. Any other exception is a bug: a traceback and status 1.

Structure (for adding commands): each command is an entry of :data:`_COMMANDS` with a function
that adds its arguments to the parser and a function that runs it. The parser checks every
argument's range (the helpers below raise ``argparse.ArgumentTypeError``); a command first
checks everything else (``_check_run``: files, the scene's physical plausibility, memory) and
only then computes (``_execute_run``). This module imports only the standard library at import
time, so ``--help`` and argument errors answer at once: JAX, MuJoCo and the nbpe modules are
imported inside the commands. User errors are ``nbpe.limits.InputError`` (and ``OSError`` of
the files named on the command line).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import pathlib
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from nbpe import limits


class _Parser(argparse.ArgumentParser):
    """``argparse`` with one-line errors: the message and where to find the usage."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _int_in(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """Argument type: an integer in ``[lo, hi]`` (``hi`` None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            bound = f"must be >= {lo}" if hi is None else f"must lie in [{lo}, {hi}]"
            raise argparse.ArgumentTypeError(f"{bound}, got {v}")
        return v

    parse.__name__ = "integer"
    return parse


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= v <= limits.SEED_MAX:
        raise argparse.ArgumentTypeError(
            f"must lie in [0, {limits.SEED_MAX}] (the PRNG keeps 32 bits), got {v}")
    return v


def _float_at_least(lo: float) -> Callable[[str], float]:
    """Argument type: a finite number >= ``lo``."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(v) and v >= lo):
            raise argparse.ArgumentTypeError(f"must be a finite number >= {lo}, got {text}")
        return v

    parse.__name__ = "number"
    return parse


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return v


def _nonempty(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("must not be empty")
    return text


def _path(text: str) -> pathlib.Path:
    return pathlib.Path(_nonempty(text)).expanduser()


def _add_run_arguments(r: argparse.ArgumentParser) -> None:
    sizes = limits.EPISODE_SIZES
    r.add_argument("--scene", type=_path, help="scene file (TOML or JSON); default: "
                   "the built-in mug scene")
    r.add_argument("--object", type=_nonempty,
                   help="built-in object name or mesh path (overrides the scene)")
    r.add_argument("--scale", type=_positive_float,
                   help="uniform scale of the object's mesh (overrides the scene's; e.g. "
                        "0.001 for a mesh in millimetres)")
    r.add_argument("--repair", action="store_true",
                   help="try to fill the holes of a mesh that is not watertight")
    r.add_argument("--seed", type=_seed,
                   help=f"random seed in [0, {limits.SEED_MAX}] (default: the scene's, 0)")
    r.add_argument("--out", type=_path,
                   help="run folder, new or empty (default runs/<time>-seed<N>)")
    for flag, dest, what in (("hypotheses", "hypotheses", "pose hypotheses H"),
                             ("points", "points", "model points P"),
                             ("candidates", "candidates", "candidate actions A per step"),
                             ("waypoints", "waypoints", "waypoints T per action"),
                             ("max-actions", "max_actions", "most actions to execute")):
        lo, hi = sizes[flag]
        r.add_argument(f"--{flag}", dest=dest, type=_int_in(lo, hi),
                       help=f"{what} ({lo} to {hi})")
    r.add_argument("--entropy-threshold", type=_float_at_least(0.0),
                   help="stop when the belief's entropy (nats) falls below this")
    r.add_argument("--measurement", choices=("free_space", "free_space_and_contact"),
                   help="measurement model of the planner and the update")
    r.add_argument("--hand", choices=("soft", "rigid"),
                   help="the SoftHand (default) or the same hand made rigid")
    r.add_argument("--robot", type=_path, help="the robot's MJCF (default: the built-in arm "
                   "+ SoftHand; what a file needs: nbpe.robot_file)")
    r.add_argument("--finger-stop", choices=("touch", "joint_offset"),
                   help="planner's model of a finger contact's stop: at the first touch "
                        "(default, as the calibrated executor does) or by the joint offset "
                        "(the paper's eq. 10)")
    r.add_argument("--no-physics-check", action="store_true",
                   help="judge the stop by the fast model alone, not by replaying the action "
                        "in physics at the top hypotheses (faster, less informative)")
    r.add_argument("--no-turn-search", action="store_true",
                   help="report the belief's estimate as it is, without turning it about the "
                        "vertical to where physics' replays of the executed actions agree "
                        "best (nbpe.turn_search; saves the replays' time)")
    r.add_argument("--rest", action=argparse.BooleanOptionalAction, default=None,
                   help="settle the reported pose on the table, on its nearest stable face, "
                        "before the turn search (nbpe.resting; default: EpisodeConfig.rest)")
    r.add_argument("--no-figures", action="store_true", help="write metrics only")
    r.add_argument("--quiet", action="store_true", help="no progress display")


def _add_scene_arguments(s: argparse.ArgumentParser) -> None:
    s.add_argument("--write", type=_path, help="write it to this file instead")


def _check_out_folder(out: pathlib.Path, flag: str = "--out", *, marker: str = "metrics.json",
                      what: str = "a run") -> None:
    """Refuse an output folder that is a file, already holds ``what`` (its ``marker`` file),
    or cannot be created: before the computation, not after it. Creates nothing (a probe file
    is removed at once)."""
    where = f"{flag} {str(out)!r}"
    if out.exists() and not out.is_dir():
        raise limits.InputError(f"{where}: is an existing file; give a new or empty folder")
    if (out / marker).exists():
        raise limits.InputError(f"{where}: already holds {what} ({marker}); give a new or "
                                "empty folder")
    _check_writable(out, where)


def _check_out_file(path: pathlib.Path, flag: str) -> None:
    where = f"{flag} {str(path)!r}"
    if path.is_dir():
        raise limits.InputError(f"{where}: is a folder; give a file name")
    _check_writable(path.parent, where)


def _check_writable(folder: pathlib.Path, where: str) -> None:
    """The nearest existing ancestor of ``folder`` (itself included) is a folder in which a
    file can be created."""
    probe_dir = folder.absolute()
    while not probe_dir.exists():
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        raise limits.InputError(f"{where}: {str(probe_dir)!r} is a file, not a folder; "
                                "choose another path")
    probe = probe_dir / f".nbpe-write-test-{os.getpid()}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
    except OSError as exc:
        raise limits.InputError(f"{where}: cannot write in {str(probe_dir)!r} "
                                f"({exc.strerror}); choose another path") from None


@dataclasses.dataclass(frozen=True)
class _RunPlan:
    """A checked ``nbpe run``: everything ``_execute_run`` needs."""

    scene: Any
    config: Any
    seed: int
    out: pathlib.Path
    figures: bool
    progress: bool


def _check_run(args: argparse.Namespace) -> _RunPlan:
    """Every check of ``nbpe run`` before any computation: the output folder, the scene file,
    the object, the scene's physical plausibility and the memory the run needs."""
    if args.out is not None:
        _check_out_folder(args.out)
    from nbpe import preflight
    from nbpe import scene as scene_mod

    sc = scene_mod.load_scene(args.scene) if args.scene else scene_mod.default_scene()
    seed = sc.seed if args.seed is None else args.seed
    out = args.out or pathlib.Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-seed{seed}"
    if args.out is None:
        _check_out_folder(out, "the default run folder")
    sc = _apply_object_flags(sc, args, scene_mod)
    preflight.check_scene(sc)

    from nbpe import episode

    overrides = {
        "n_hypotheses": args.hypotheses, "n_points": args.points,
        "n_candidates": args.candidates, "n_waypoints": args.waypoints,
        "max_actions": args.max_actions, "entropy_threshold": args.entropy_threshold,
        "measurement": args.measurement, "hand": args.hand, "finger_stop": args.finger_stop,
    }
    if args.robot is not None:
        from nbpe import robot_file

        overrides.update(robot_file.robot_overrides(args.robot))
    config = episode.auto_config(**{k: v for k, v in overrides.items() if v is not None})
    if args.no_physics_check:
        config = dataclasses.replace(config, physics_check=None)
    if args.no_turn_search:
        config = dataclasses.replace(config, turn_search=None)
    config = rest_option(config, args.rest)
    preflight.check_memory(sc, config)
    return _RunPlan(scene=sc, config=config, seed=seed, out=out, figures=not args.no_figures,
                    progress=not args.quiet)


def _apply_object_flags(sc: Any, args: argparse.Namespace, scene_mod: Any) -> Any:
    """The scene with ``--object``, ``--scale`` and ``--repair`` applied."""
    if sc.n_objects > 1:
        for flag in ("object", "scale"):
            if getattr(args, flag) is not None:
                raise limits.InputError(
                    f"--{flag} replaces the scene's one object; this scene has "
                    f"{sc.n_objects} ([[objects]]): edit the scene file instead")
        if args.repair:
            sc = dataclasses.replace(sc, objects=tuple(
                dataclasses.replace(o, repair=True) for o in sc.objects))
        return sc
    changes: dict[str, Any] = {}
    if args.object is not None:
        changes.update(object=args.object, mass=None)
    if args.scale is not None:
        changes["scale"] = args.scale
    if args.repair:
        changes["repair"] = True
    return dataclasses.replace(sc, **changes) if changes else sc


def _execute_run(plan: _RunPlan) -> int:
    from nbpe import episode, report
    from nbpe.compile_cache import enable_compile_cache

    enable_compile_cache()
    if plan.scene.n_objects > 1:  # one belief per object, actions on the joint gain
        from nbpe import multi

        result = multi.run_multi_episode(plan.scene, multi.MultiConfig(episode=plan.config),
                                         seed=plan.seed, progress=plan.progress)
        folder = report.write_multi_run(plan.out, result, figures=plan.figures)
    else:
        result = episode.run_episode(plan.scene, plan.config, seed=plan.seed,
                                     progress=plan.progress)
        folder = report.write_run(plan.out, result, figures=plan.figures)
    print(f"nbpe: {result.summary()}")
    print(f"nbpe: run folder {folder}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    return _execute_run(_check_run(args))


def _cmd_objects(args: argparse.Namespace) -> int:
    from nbpe import objects

    for name in objects.BUILTIN_OBJECTS:
        obj = objects.load_object(name)
        print(f"{name:8s} {obj.mass:6.3f} kg  {len(obj.parts):2d} parts  {obj.description}")
    return 0


def _cmd_scene(args: argparse.Namespace) -> int:
    if args.write:
        _check_out_file(args.write, "--write")
    from nbpe import io, scene

    text = scene.scene_to_toml(scene.default_scene())
    if args.write:
        io.atomic_write_text(args.write, text)
        print(f"nbpe: wrote {args.write}")
    else:
        sys.stdout.write(text)
    return 0


def _add_estimate_arguments(e: argparse.ArgumentParser) -> None:
    sizes = limits.EPISODE_SIZES
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--cloud", type=_path, help="point cloud (PLY, PCD, XYZ/TXT)")
    src.add_argument("--depth", type=_path, help="depth image (.npy metres or 16-bit .png; "
                     "needs --intrinsics)")
    e.add_argument("--intrinsics", type=_nonempty, help="fx,fy,cx,cy (px) of the depth image")
    e.add_argument("--depth-scale", type=_positive_float, help="metres per depth unit "
                   "(default 0.001 for integer images, 1 for float)")
    e.add_argument("--camera-pose", type=_nonempty,
                   help="the camera's optical frame (z forward, y down) in the world: "
                        "--camera-pose=x,y,z,qw,qx,qy,qz or a 4x4 matrix file "
                        "(.npy/.txt/.json); default: the scene's camera")
    e.add_argument("--cloud-frame", choices=("camera", "world"), help="frame of the cloud's "
                   "points (default: camera with --camera-pose, else world)")
    e.add_argument("--cloud-scale", type=_positive_float, default=1.0,
                   help="multiply the cloud by this (0.001 for millimetres)")
    e.add_argument("--table-plane", type=_nonempty, help="--table-plane=a,b,c,d of the table "
                   "top a x + b y + c z + d = 0 (world frame); default: fitted by RANSAC")
    e.add_argument("--scene", type=_path, help="scene file (object, grid box and robot base in "
                   "the table frame); default: the built-in scene")
    e.add_argument("--object", type=_nonempty,
                   help="built-in object name or mesh path (overrides the scene)")
    e.add_argument("--seed", type=_seed,
                   help=f"random seed in [0, {limits.SEED_MAX}] (default: the scene's, 0)")
    e.add_argument("--robot", type=_path, help="the robot's MJCF (default: the built-in arm "
                   "+ SoftHand; what a file needs: nbpe.robot_file); plan and update use it")
    e.add_argument("--out", type=_path, required=True, help="new state folder")
    for flag, dest, what in (("hypotheses", "hypotheses", "pose hypotheses H"),
                             ("points", "points", "model points P"),
                             ("candidates", "candidates", "candidate actions A per step"),
                             ("waypoints", "waypoints", "waypoints T per action"),
                             ("max-actions", "max_actions", "most actions (the plan counts "
                                                            "down)")):
        lo, hi = sizes[flag]
        e.add_argument(f"--{flag}", dest=dest, type=_int_in(lo, hi),
                       help=f"{what} ({lo} to {hi})")
    e.add_argument("--prior-steps", type=_int_in(1, 100_000),
                   help="annealing steps per prior chain")
    e.add_argument("--entropy-threshold", type=_float_at_least(0.0),
                   help="the belief counts as converged below this entropy (nats)")
    e.add_argument("--measurement", choices=("free_space", "free_space_and_contact"),
                   help="measurement model of the planner and the update")
    e.add_argument("--no-turn-search", action="store_true",
                   help="nbpe update reports the belief's estimate as it is (no turn search "
                        "over physics' replays of the executed actions)")
    e.add_argument("--rest", action=argparse.BooleanOptionalAction, default=None,
                   help="settle the reported pose on the table before the turn search "
                        "(nbpe.resting; default: EpisodeConfig.rest)")
    e.add_argument("--no-figures", action="store_true", help="no belief.png")


def _add_plan_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("state", type=_path, help="state folder (nbpe estimate)")
    p.add_argument("--out", type=_path, help="also write the plan JSON here")


def _add_update_arguments(u: argparse.ArgumentParser) -> None:
    u.add_argument("state", type=_path, help="state folder")
    u.add_argument("outcome", type=_path, help="outcome JSON (plan_id, stop_time, reason, "
                   "q_arm[, q_hand, cloud])")
    u.add_argument("--cloud", type=_path, help="a new cloud, same camera and frame as the "
                   "estimate's")


def _cmd_estimate(args: argparse.Namespace) -> int:
    _check_out_folder(args.out, marker="state.json", what="a state")
    from nbpe import commands

    return commands.cli_estimate(args)


def _cmd_plan(args: argparse.Namespace) -> int:
    if args.out is not None:
        _check_out_file(args.out, "--out")
    from nbpe import commands

    return commands.cli_plan(args)


def _cmd_update(args: argparse.Namespace) -> int:
    from nbpe import commands

    return commands.cli_update(args)


@dataclasses.dataclass(frozen=True)
class _Command:
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None] | None
    run: Callable[[argparse.Namespace], int]


_COMMANDS: dict[str, _Command] = {
    "run": _Command("run the closed loop: sense, believe, plan, act, repeat",
                    _add_run_arguments, _cmd_run),
    "objects": _Command("list the built-in objects", None, _cmd_objects),
    "scene": _Command("print the default scene description (TOML)", _add_scene_arguments,
                      _cmd_scene),
    "estimate": _Command("pose belief from a measured cloud or depth image -> a state folder",
                         _add_estimate_arguments, _cmd_estimate),
    "plan": _Command("the next best action of a state folder, as JSON for a robot driver",
                     _add_plan_arguments, _cmd_plan),
    "update": _Command("fold the outcome a robot measured into a state folder",
                       _add_update_arguments, _cmd_update),
}


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nbpe", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, cmd in _COMMANDS.items():
        s = sub.add_parser(name, help=cmd.help, description=cmd.help)
        if cmd.add_arguments is not None:
            cmd.add_arguments(s)
    return p


def rest_option(config: Any, rest: bool | None) -> Any:
    """``config`` with ``--rest`` / ``--no-rest`` applied (``None``: as it is)."""
    if rest is None or (config.rest is not None) == rest:
        return config
    from nbpe import resting

    return dataclasses.replace(config, rest=resting.RestConfig() if rest else None)


def _show_warnings() -> None:
    """nbpe's logged warnings go to stderr as ``nbpe: warning: ...`` lines (once)."""
    log = logging.getLogger("nbpe")
    if not any(getattr(h, "_nbpe_cli", False) for h in log.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("nbpe: warning: %(message)s"))
        handler.setLevel(logging.WARNING)
        handler._nbpe_cli = True  # type: ignore[attr-defined]
        log.addHandler(handler)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nbpe`` console script. Returns the exit status."""
    args = _parser().parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    _show_warnings()
    try:
        return _COMMANDS[args.command].run(args)
    except KeyboardInterrupt:
        print("nbpe: interrupted; files already written are complete", file=sys.stderr)
        return 130
    except limits.InputError as e:
        print(f"nbpe: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # a file named on the command line (or the disk) refused
        print(f"nbpe: error: {_one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
