"""The ``nbpe`` command.

    nbpe run [--scene FILE] [--object NAME|MESH] [--seed N] [--out DIR] [sizes...]
    nbpe objects                 list the built-in objects
    nbpe scene [--write FILE]    print (or write) the default scene description

User errors (bad arguments, unreadable files, invalid scenes) print one line on stderr and exit
with status 2; an interrupted run exits with 130 and leaves only complete files behind.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import sys
import time
from collections.abc import Sequence


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="nbpe", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run the closed loop: sense, believe, plan, act, repeat")
    r.add_argument("--scene", type=pathlib.Path, help="scene file (TOML or JSON); default: "
                   "the built-in mug scene")
    r.add_argument("--object", help="built-in object name or mesh path (overrides the scene)")
    r.add_argument("--seed", type=int, help="random seed (default: the scene's seed, 0)")
    r.add_argument("--out", type=pathlib.Path, help="run folder (default runs/<time>-seed<N>)")
    r.add_argument("--hypotheses", type=_positive_int, help="pose hypotheses H")
    r.add_argument("--points", type=_positive_int, help="model points P")
    r.add_argument("--candidates", type=_positive_int, help="candidate actions A per step")
    r.add_argument("--waypoints", type=_positive_int, help="waypoints T per action")
    r.add_argument("--max-actions", type=_positive_int, help="most actions to execute")
    r.add_argument("--entropy-threshold", type=float, help="stop when the belief's entropy "
                   "(nats) falls below this")
    r.add_argument("--measurement", choices=("free_space", "free_space_and_contact"),
                   help="measurement model of the planner and the update")
    r.add_argument("--hand", choices=("soft", "rigid"),
                   help="the SoftHand (default) or the same hand made rigid")
    r.add_argument("--finger-stop", choices=("touch", "joint_offset"),
                   help="planner's model of a finger contact's stop: at the first touch "
                        "(default, as the calibrated executor does) or by the joint offset "
                        "(the paper's eq. 10)")
    r.add_argument("--no-figures", action="store_true", help="write metrics only")
    r.add_argument("--quiet", action="store_true", help="no progress display")

    sub.add_parser("objects", help="list the built-in objects")
    s = sub.add_parser("scene", help="print the default scene description (TOML)")
    s.add_argument("--write", type=pathlib.Path, help="write it to this file instead")
    return p


def _cmd_run(args: argparse.Namespace) -> int:
    from nbpe import episode, report
    from nbpe import scene as scene_mod

    sc = scene_mod.load_scene(args.scene) if args.scene else scene_mod.default_scene()
    if args.object:
        if sc.n_objects > 1:
            raise ValueError("--object replaces the scene's one object; this scene has "
                             f"{sc.n_objects} ([[objects]]): edit the scene file instead")
        sc = dataclasses.replace(sc, object=args.object, mass=None)
    overrides = {
        "n_hypotheses": args.hypotheses, "n_points": args.points,
        "n_candidates": args.candidates, "n_waypoints": args.waypoints,
        "max_actions": args.max_actions, "entropy_threshold": args.entropy_threshold,
        "measurement": args.measurement, "hand": args.hand, "finger_stop": args.finger_stop,
    }
    config = episode.auto_config(**{k: v for k, v in overrides.items() if v is not None})
    seed = sc.seed if args.seed is None else args.seed
    out = args.out or pathlib.Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-seed{seed}"
    if sc.n_objects > 1:  # one belief per object, actions on the joint gain
        from nbpe import multi

        result = multi.run_multi_episode(sc, multi.MultiConfig(episode=config), seed=seed,
                                         progress=not args.quiet)
        folder = report.write_multi_run(out, result, figures=not args.no_figures)
    else:
        result = episode.run_episode(sc, config, seed=seed, progress=not args.quiet)
        folder = report.write_run(out, result, figures=not args.no_figures)
    summary = result.summary()
    print(f"nbpe: {summary}")
    print(f"nbpe: run folder {folder}")
    return 0


def _cmd_objects(args: argparse.Namespace) -> int:
    from nbpe import objects

    for name in objects.BUILTIN_OBJECTS:
        obj = objects.load_object(name)
        print(f"{name:8s} {obj.mass:6.3f} kg  {len(obj.parts):2d} parts  {obj.description}")
    return 0


def _cmd_scene(args: argparse.Namespace) -> int:
    from nbpe import io, scene

    text = scene.scene_to_toml(scene.default_scene())
    if args.write:
        io.atomic_write_text(args.write, text)
        print(f"nbpe: wrote {args.write}")
    else:
        sys.stdout.write(text)
    return 0


def enable_compile_cache() -> None:
    """Persistent XLA compilation cache (``NBPE_JAX_CACHE``, default ``~/.cache/nbpe-jax``):
    a second ``nbpe run`` (or a resumed sweep script) skips most compilation."""
    import jax

    path = os.environ.get("NBPE_JAX_CACHE", str(pathlib.Path.home() / ".cache" / "nbpe-jax"))
    try:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    except Exception as e:  # an unusable cache only costs speed
        print(f"nbpe: compilation cache disabled ({e})", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``nbpe`` console script. Returns the exit status."""
    args = _parser().parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    enable_compile_cache()
    commands = {"run": _cmd_run, "objects": _cmd_objects, "scene": _cmd_scene}
    try:
        return commands[args.command](args)
    except KeyboardInterrupt:
        print("nbpe: interrupted; files already written are complete", file=sys.stderr)
        return 130
    except (ValueError, OSError) as e:
        print(f"nbpe: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
