"""How far can any fast stop model get? The geometric ceiling of the stop, against physics.

Reads a JSON of ``experiments/validate_stop_model.py`` (the physics stop of every (action,
hypothesis) pair), rebuilds the same problem (as ``compare_stop_geometry.py`` does) and, for
every pair, poses the robot *kinematically* at each planned waypoint (the planned arm joints and
the synergy model's contact-free hand posture, ``nbpe.robot.hand_posture``) with the object at
the hypothesis, and asks MuJoCo's own collision detection (the executor's geoms: the robot's
capsules and boxes, the object's convex parts) for the first waypoint at which a robot geom
penetrates the object. That is the stop a fast model with *exact* geometry would predict: no
spheres, no cells, no model points, and no dynamics (the arm's tracking lag, the fingers'
deflection, the object's push before the wrench trips). Its agreement with physics is therefore
the most a purely geometric stop model can reach; what it misses is the dynamics'.

    python experiments/kinematic_stops.py \\
        experiments/results/validate_stop_model/cpu_c_seed3_2500pairs.json --out ...
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any, NamedTuple

import jax
import mujoco
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from compare_stop_geometry import offsets_table  # noqa: E402
from validate_stop_model import build_problem, machine_info, scene_for  # noqa: E402

from nbpe import actions, execute  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402
from nbpe.kinematic_stop import MOTIONS, kinematic_stops  # noqa: E402


def pair_stops(prob: object, pairs: np.ndarray, motion: str) -> np.ndarray:
    """``[N]`` :func:`nbpe.kinematic_stop.kinematic_stops` of each (action, hypothesis) pair."""
    out = np.zeros(len(pairs), np.int64)
    data = mujoco.MjData(prob.model)
    for a in np.unique(pairs[:, 0]):
        sel = np.flatnonzero(pairs[:, 0] == a)
        one = jax.tree.map(lambda x, a=a: np.asarray(x)[a], prob.actions)
        out[sel] = kinematic_stops(prob.model, prob.params, one,
                                   np.asarray(prob.poses, np.float64)[pairs[sel, 1]],
                                   exec_config=prob.config, motion=motion, geom=prob.geom,
                                   data=data)
    return out


def _commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True, cwd=pathlib.Path(__file__).parent
                              ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


class Validation(NamedTuple):
    """A validation JSON's problem rebuilt here, with its recorded physics."""

    prob: Any  # validate_stop_model.Problem
    seed: int
    sizes: dict
    pairs: np.ndarray  # [N, 2] (action, hypothesis)
    physics: np.ndarray  # [N] physics' stop waypoints
    first: np.ndarray  # [N] physics' first penetration
    primitive: np.ndarray  # [N]
    fast: np.ndarray  # [N] the recorded fast model's stops
    t_n: int


def load_validation(path: pathlib.Path, problem: pathlib.Path | None = None, *,
                    allow_other_fast_model: bool = False) -> Validation:
    """Rebuild ``path``'s problem (``validate_stop_model.py`` JSON; ``problem`` its
    ``--save-problem`` file, default the one it recorded if here) and check that the recorded
    fast stops come out again (a clear ``SystemExit`` if not, unless
    ``allow_other_fast_model``)."""
    rec = json.loads(path.read_text())
    sizes = rec["sizes"]
    seed = int(rec.get("seed", -1))
    if seed < 0:  # validations written before the seed was recorded: their file names hold it
        import re
        found = re.search(r"seed(\d+)", path.name)
        if found is None:
            raise SystemExit(f"{path}: records no seed and its name holds none (seed<N>)")
        seed = int(found.group(1))
    config = execute.ExecConfig(**{k: v for k, v in rec["config"].items()
                                   if k in execute.ExecConfig.__dataclass_fields__})
    saved = problem
    if saved is None and (rec.get("problem") or {}).get("file"):
        recorded = pathlib.Path(rec["problem"]["file"])
        saved = recorded if recorded.is_file() else None
    if saved is not None and not saved.is_file():
        raise SystemExit(f"--problem {saved}: no such file")
    prob = build_problem(scene_for(sizes["object"], sizes.get("setting")), config,
                         n_hypotheses=sizes["hypotheses"], n_candidates=sizes["candidates"],
                         n_waypoints=sizes["waypoints"], xy_noise=rec.get("xy_noise", 0.005),
                         seed=seed, finger_touch=True, margin=float(rec["sphere_margin"]),
                         saved=saved)
    det = rec["pairs_detail"]
    pairs = np.asarray(det["pairs"])
    fast = np.asarray(det["fast_stop"])
    same = prob.fast_stop[pairs[:, 0], pairs[:, 1]] == fast
    print(f"{path.name}: seed {seed}, {len(pairs)} pairs; recorded fast stops "
          f"reproduced in {same.sum()}/{len(same)}", flush=True)
    if not same.all() and not allow_other_fast_model:
        raise SystemExit("the rebuilt problem's fast stops differ from the recorded ones (the "
                         "fast model changed since, or the problem did); --allow-other-fast-model "
                         "goes on (the kinematic stops against first_contact then say whether "
                         "the actions are the same)")
    return Validation(prob=prob, seed=seed, sizes=sizes, pairs=pairs,
                      physics=np.asarray(det["physics_stop"]),
                      first=np.asarray(det["first_contact"]),
                      primitive=np.asarray(det["primitive"]), fast=fast,
                      t_n=int(sizes["waypoints"]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("validation", type=pathlib.Path, help="validate_stop_model.py JSON")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="JSON path")
    ap.add_argument("--allow-other-fast-model", action="store_true",
                    help="go on when the recorded fast stops are not reproduced")
    ap.add_argument("--problem", type=pathlib.Path, default=None, metavar="NPZ",
                    help="the validation's hypotheses and actions (validate_stop_model.py "
                         "--save-problem); default: the file the validation recorded, if here")
    args = ap.parse_args(argv)
    val = load_validation(args.validation, args.problem,
                          allow_other_fast_model=args.allow_other_fast_model)
    prob, seed, sizes, pairs = val.prob, val.seed, val.sizes, val.pairs
    physics, first, primitive, t_n, det_fast = (val.physics, val.first, val.primitive, val.t_n,
                                                val.fast)
    results, stops, wall = {}, {}, {}
    for motion in MOTIONS:
        t0 = time.perf_counter()
        kin = pair_stops(prob, pairs, motion)
        wall[motion] = time.perf_counter() - t0
        stops[motion] = kin
        results[f"kinematic_{motion}"] = offsets_table(physics, kin, primitive, t_n)
        results[f"kinematic_{motion}_vs_first_contact"] = offsets_table(first, kin, primitive,
                                                                        t_n)
    results["recorded_fast"] = offsets_table(physics, det_fast, primitive, t_n)
    for name, tab in results.items():
        print(f"{name:<42}" + "  ".join(
            f"{k} {tab[k]['agree_1']:.3f}/{tab[k]['agree_2']:.3f} "
            f"({tab[k]['fast_minus_physics_mean']:+.2f})" for k in ("all", *actions.PRIMITIVES)),
            flush=True)
    print(f"kinematic stops of {len(pairs)} pairs ({len(np.unique(pairs[:, 0]))} actions): "
          + ", ".join(f"{m} {w:.1f} s" for m, w in wall.items()), flush=True)
    if args.out:
        atomic_write_json(args.out, dict(validation=str(args.validation), seed=seed,
                                         sizes=sizes, wall_s=wall, results=results,
                                         kinematic_stop=stops, commit=_commit(),
                                         **machine_info()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
