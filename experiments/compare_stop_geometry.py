"""Compare fast-model hand geometries against physics stops already rolled out.

Reads a JSON of ``experiments/validate_stop_model.py`` (its ``pairs_detail``: the physics stop
of every (action, hypothesis) pair), rebuilds the same problem from the seed and sizes recorded
there (checking that the recorded fast stops are reproduced, so the actions are the same), and
scores the fast model's stop ``s(a, i)`` with other hand geometries: spheres inscribed in the
hand's geoms or covering them (``RobotGeometry.from_mjmodel(sphere_cover=)``), grown by a
margin. No physics is repeated. Reports the agreement within +-1 and +-2 waypoints per primitive
and the mean offset fast - physics where both stop; ``--out`` also keeps every variant's stops
per pair (``pairs_detail.variant_fast_stop``, what ``calibrate_outcome_model.py --variant``
reads).

    python experiments/compare_stop_geometry.py \\
        experiments/results/validate_stop_model/cpu_c_seed3_2500pairs.json \\
        --variant inscribed:1.25:0 --variant inscribed:1.25:5 --variant covering:1.0:0
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from validate_stop_model import build_problem  # noqa: E402

from nbpe import actions, execute, gain, robot  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402
from nbpe.scene import Scene  # noqa: E402


def fast_stops(prob: object, geom: robot.RobotGeometry, margin: float) -> np.ndarray:
    """``[A, H]`` stop times of the planner's fast model (a touch stops) for ``geom``'s spheres
    grown by ``margin`` (m)."""
    radius = float(np.max(np.asarray(geom.sphere_radius))) + margin
    scorer = gain.make_scorer(prob.scene.grid(), gain.GainConfig(
        max_radius=max(gain.GainConfig.max_radius, radius + 1e-6)),
        sweep_fn=robot.SweepModel(rigid_hand=True, margin=margin),
        sweep_args=(geom, prob.params),
        q_weights=prob.config.q_weights(prob.params))
    return np.asarray(scorer(prob.belief, prob.log_odds, prob.actions).stop_time)


def offsets_table(physics: np.ndarray, fast: np.ndarray, primitive: np.ndarray, t_n: int
                  ) -> dict:
    """Agreement within +-1 / +-2 waypoints (both stop that close, or neither stops) and the mean
    fast - physics offset where both stop, overall and per primitive."""
    out = {}
    for name in ("all", *actions.PRIMITIVES):
        sel = np.ones(len(physics), bool) if name == "all" else (
            primitive == actions.PRIMITIVES.index(name))
        p, f = physics[sel], fast[sel]
        both = (p < t_n) & (f < t_n)
        neither = (p == t_n) & (f == t_n)
        row = dict(pairs=int(sel.sum()))
        for w in (0, 1, 2):
            ok = neither | (both & (np.abs(f - p) <= w))
            row[f"agree_{w}"] = float(ok.mean()) if sel.any() else float("nan")
        row["fast_minus_physics_mean"] = float(np.mean(f[both] - p[both])) if both.any() else (
            float("nan"))
        row["physics_only"] = int(((p < t_n) & (f == t_n)).sum())
        row["fast_only"] = int(((f < t_n) & (p == t_n)).sum())
        out[name] = row
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("validation", type=pathlib.Path, help="validate_stop_model.py JSON")
    ap.add_argument("--variant", action="append", default=[],
                    help="cover:spacing:margin_mm, e.g. covering:1.0:0 (repeatable)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="JSON path")
    args = ap.parse_args(argv)
    rec = json.loads(args.validation.read_text())
    sizes = rec["sizes"]
    seed = int(rec.get("seed", -1))
    if seed < 0:  # older files: the seed is in the file name
        import re
        seed = int(re.search(r"seed(\d+)", args.validation.name).group(1))
    config = execute.ExecConfig(**{k: v for k, v in rec["config"].items()
                                   if k in execute.ExecConfig.__dataclass_fields__})
    prob = build_problem(Scene(object=sizes["object"]), config,
                         n_hypotheses=sizes["hypotheses"], n_candidates=sizes["candidates"],
                         n_waypoints=sizes["waypoints"], xy_noise=rec.get("xy_noise", 0.005),
                         seed=seed, finger_touch=True, margin=float(rec["sphere_margin"]))
    det = rec["pairs_detail"]
    pairs = np.asarray(det["pairs"])
    physics = np.asarray(det["physics_stop"])
    primitive = np.asarray(det["primitive"])
    t_n = sizes["waypoints"]
    recorded = np.asarray(det["fast_stop"])
    same = prob.fast_stop[pairs[:, 0], pairs[:, 1]] == recorded
    print(f"{args.validation.name}: seed {seed}, {len(pairs)} pairs; recorded fast stops "
          f"reproduced in {same.sum()}/{len(same)}")
    if not same.all():
        raise SystemExit("the rebuilt problem differs from the recorded one")
    results, stops = {}, {}
    for spec in args.variant or ["inscribed:1.25:0"]:
        cover, spacing, margin_mm = spec.split(":")
        geom = robot.RobotGeometry.from_mjmodel(prob.model, sphere_cover=cover,
                                                sphere_spacing=float(spacing))
        fs = fast_stops(prob, geom, float(margin_mm) * 1e-3)[pairs[:, 0], pairs[:, 1]]
        tab = offsets_table(physics, fs, primitive, t_n)
        tab["spheres"] = geom.num_spheres
        results[spec] = tab
        stops[spec] = fs
        print(f"{spec:<22} S={geom.num_spheres:<4}" + "  ".join(
            f"{n} {tab[n]['agree_1']:.3f}/{tab[n]['agree_2']:.3f} "
            f"({tab[n]['fast_minus_physics_mean']:+.2f})" for n in ("all", *actions.PRIMITIVES)),
            flush=True)
    if args.out:
        atomic_write_json(args.out, dict(
            validation=str(args.validation), seed=seed, sizes=sizes, variants=results,
            pairs_detail=dict(pairs=pairs, physics_stop=physics, primitive=primitive,
                              fast_stop=recorded, variant_fast_stop=stops)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
