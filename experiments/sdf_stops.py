"""The cell-free stop model (``nbpe.sdf``) against recorded physics stops.

Reads a JSON of ``experiments/validate_stop_model.py`` (the physics stop of every (action,
hypothesis) pair, MJX or the C engine), rebuilds the same problem (``kinematic_stops.py``'s
``load_validation``; ``--problem`` the run's ``--save-problem`` file) and predicts every pair's
stop with ``nbpe.sdf.first_touch``: the object's signed distance field read at the planned robot
spheres' centres, moved into each hypothesis' frame. A variant
``cover:spacing:arm_links:margin_mm`` names the sphere model of the robot
(``RobotGeometry.from_mjmodel(sphere_cover=, sphere_spacing=, arm_links=)``) and the margin
added to every radius. Prints agreement within +-1 / +-2 waypoints per primitive (and the mean
model - physics offset where both stop) beside the recorded fast model's (the planner's cells),
and against physics' own first penetration (``_vs_first_contact``): where physics touches
without stopping (a light object yielding, a finger brushing), no geometric model can follow
its stop, and ``physics_vs_first_contact`` says how often.

    python experiments/sdf_stops.py VALIDATION.json --problem PROBLEM.npz \\
        --variant covering:0.75:3:-1 --variant inscribed:1.25:0:2 --out sdf.json
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from compare_stop_geometry import offsets_table  # noqa: E402
from kinematic_stops import _commit, load_validation  # noqa: E402
from validate_stop_model import machine_info  # noqa: E402

from nbpe import actions, robot, sdf  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402
from nbpe.robot.geometry import SPHERE_COVERS  # noqa: E402

_PLANNING = sdf.SdfPlanning()
# The planner's own sphere model (``nbpe.sdf.SdfPlanning``'s defaults): one source of truth.
DEFAULT_VARIANTS = (f"{_PLANNING.sphere_cover}:{_PLANNING.sphere_spacing:g}:"
                    f"{_PLANNING.arm_links}:{_PLANNING.margin * 1e3:g}",)


def parse_variant(text: str) -> tuple[str, float, int, float]:
    """``"cover:spacing:arm_links:margin_mm"`` -> ``(cover, spacing, arm_links, margin_m)``."""
    try:
        cover, spacing, arm, margin = text.split(":")
        out = (cover, float(spacing), int(arm), float(margin) / 1000.0)
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"variant {text!r}: expected cover:spacing:arm_links:margin_mm, e.g. "
            "covering:0.75:2:-1") from err
    if cover not in SPHERE_COVERS:
        raise argparse.ArgumentTypeError(f"variant {text!r}: cover must be one of "
                                         f"{SPHERE_COVERS}")
    return out


def pair_stops(field: sdf.ObjectSDF, geom: robot.RobotGeometry, prob, pairs: np.ndarray,
               margin: float) -> np.ndarray:
    """``[N]`` SDF stop of each (action, hypothesis) pair, the robot posed at the planned
    waypoints (the planner's sweep, every sphere rigid): every action at every hypothesis in
    one compiled call (``nbpe.sdf.sweep_first_touch``), then the pairs read off."""
    stops = np.asarray(sdf.sweep_first_touch(field, geom, prob.params, prob.actions,
                                             np.asarray(prob.poses, np.float32),
                                             np.float32(margin)))
    return stops[pairs[:, 0], pairs[:, 1]].astype(np.int64)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("validation", type=pathlib.Path, help="validate_stop_model.py JSON")
    ap.add_argument("--problem", type=pathlib.Path, default=None, metavar="NPZ",
                    help="the validation's --save-problem file")
    ap.add_argument("--variant", action="append", type=parse_variant, default=None,
                    help="cover:spacing:arm_links:margin_mm (repeatable; default "
                         f"{', '.join(DEFAULT_VARIANTS)})")
    ap.add_argument("--cell", type=float, default=0.0025, help="the field's node spacing (m)")
    ap.add_argument("--allow-other-fast-model", action="store_true",
                    help="go on when the recorded fast stops are not reproduced")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="JSON path")
    args = ap.parse_args(argv)
    variants = args.variant or [parse_variant(v) for v in DEFAULT_VARIANTS]
    val = load_validation(args.validation, args.problem,
                          allow_other_fast_model=args.allow_other_fast_model)
    prob = val.prob
    t0 = time.perf_counter()
    field = sdf.object_sdf(prob.scene.load_objects()[0], cell=args.cell)
    build_s = time.perf_counter() - t0
    print(f"field {field.shape} nodes, cell {args.cell * 1000:.1f} mm, in {build_s:.1f} s",
          flush=True)
    results = {"recorded_fast": offsets_table(val.physics, val.fast, val.primitive, val.t_n),
               "physics_vs_first_contact": offsets_table(val.first, val.physics, val.primitive,
                                                         val.t_n)}
    stops, wall, spheres = {}, {}, {}
    for cover, spacing, arm, margin in variants:
        name = f"sdf_{cover}_{spacing:g}_arm{arm}_{margin * 1000:+g}mm"
        geom = robot.RobotGeometry.from_mjmodel(prob.model, sphere_cover=cover,
                                                sphere_spacing=spacing, arm_links=arm)
        t0 = time.perf_counter()
        stops[name] = pair_stops(field, geom, prob, val.pairs, margin)
        wall[name] = time.perf_counter() - t0
        spheres[name] = geom.num_spheres
        results[name] = offsets_table(val.physics, stops[name], val.primitive, val.t_n)
        results[f"{name}_vs_first_contact"] = offsets_table(val.first, stops[name],
                                                            val.primitive, val.t_n)
    for name, tab in results.items():
        print(f"{name:<52}" + "  ".join(
            f"{k} {tab[k]['agree_1']:.3f}/{tab[k]['agree_2']:.3f} "
            f"({tab[k]['fast_minus_physics_mean']:+.2f})" for k in ("all", *actions.PRIMITIVES))
            + (f"  [{spheres[name]} spheres, {wall[name]:.1f} s]" if name in wall else ""),
            flush=True)
    if args.out:
        atomic_write_json(args.out, dict(
            validation=str(args.validation), seed=val.seed, sizes=val.sizes, cell=args.cell,
            field_shape=list(field.shape), field_build_s=build_s, wall_s=wall,
            spheres=spheres, results=results,
            sdf_stop={k: v.tolist() for k, v in stops.items()}, commit=_commit(),
            **machine_info()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
