"""Does resample-move make the estimate finer? (``nbpe.refine``)

For each seed of the default scene (CPU sizes of ``nbpe.episode.auto_config``) this builds the
episode's prior belief exactly as ``nbpe.episode.run_episode`` does (view, occupancy grid, eq. 1
chains, eqs. 2-3 reweighting, pruning) and then runs the episode's loop (plan with the
information-gain scorer, execute in physics, update and prune) for ``--actions`` actions twice
from the same prior: ``plain`` as ``run_episode`` does, and ``refine`` with
``nbpe.refine.resample_move`` after the prior and after every update, under the accumulated
likelihood (the view's eq. 1 score and the current grid's free space, view and sweeps). No
early stop, so both variants execute the same number of actions.

Reported at each step: the error of the best hypothesis (``nbpe.belief.best_pose``: the
heaviest, or after a resampling the particle of largest posterior density) and of the weighted
mean pose, both modulo the object's symmetries against the initial true pose; the belief's pose
spread (``nbpe.belief.pose_spread``), the weight within 5 mm / 5 deg of the best hypothesis
(``nbpe.belief.mass_within``), entropy and ESS (before the resample-move), the distinct
particles the resampling kept, the MH acceptance and the resample-move's wall time.

    PYTHONPATH=$PWD nice python experiments/refine_demo.py --seeds 0 1 2 3 --actions 5

Prints a table and writes JSON to ``experiments/results/refine_demo/refine_demo.json`` (or
``--out``).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from nbpe import belief as bm  # noqa: E402
from nbpe import episode, refine, se3  # noqa: E402
from nbpe import scene as scene_mod  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402
from nbpe.pipeline import LoopState, Outcome, Pipeline  # noqa: E402

VARIANTS = ("plain", "refine")
_OUT = pathlib.Path(__file__).resolve().parent / "results" / "refine_demo" / "refine_demo.json"


def _errors(pose: jax.Array, true_pose: np.ndarray, symmetry: se3.Symmetry) -> tuple[float, float]:
    pos, rot = se3.pose_error_sym(jnp.asarray(true_pose, jnp.float32), pose, symmetry)
    return float(pos), float(np.degrees(float(rot)))


def _row(b: bm.Belief, true_pose: np.ndarray, symmetry: se3.Symmetry) -> dict:
    best = _errors(bm.best_pose(b), true_pose, symmetry)
    mean = _errors(bm.mean_pose(b), true_pose, symmetry)
    spread = bm.pose_spread(b, symmetry)
    return {"best_position_mm": best[0] * 1e3, "best_rotation_deg": best[1],
            "mean_position_mm": mean[0] * 1e3, "mean_rotation_deg": mean[1],
            "spread_position_mm": float(spread.position) * 1e3,
            "spread_rotation_deg": float(spread.rotation_deg),
            "ess": float(bm.effective_sample_size(b)), "entropy": float(bm.entropy(b)),
            "mass_near_best": float(bm.mass_within(b, bm.best_pose(b), symmetry,
                                                   position=0.005, rotation_deg=5.0))}


def _refine_row(st: refine.RefineStats, wall: float) -> dict:
    return {"refine_wall_s": wall, "ess_before_refine": float(st.ess_before),
            "n_unique": int(st.n_unique), "acceptance": float(st.acceptance),
            "step_position_mm": (np.asarray(st.step_position) * 1e3).tolist(),
            "step_rotation_deg": np.degrees(np.asarray(st.step_rotation)).tolist()}


def run_seed(seed: int, n_actions: int, config: refine.RefineConfig, view_weight: float,
             variants: tuple[str, ...] = VARIANTS) -> dict:
    cfg = episode.auto_config(max_actions=n_actions)
    sc = scene_mod.default_scene()
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(seed)
    pipe = Pipeline.from_scene(sc, cfg, seed=seed)
    world = pipe.world
    surface, collision, symmetry = world.surfaces[0], world.collisions[0], world.symmetries[0]
    true_pose = np.asarray(sc.object_pose, np.float64)

    view = pipe.capture(world.new_data(), key=k_view)
    lo0, _ = pipe.integrate(view)
    b0 = pipe.prior_belief(view, lo0, key=k_prior)
    ve = refine.view_evidence(surface, view, key=jax.random.fold_in(k_prior, 1),
                              config=cfg.prior_config(), weight=view_weight)
    k_refine = jax.random.fold_in(k_prior, 2)

    def move(state: LoopState, k: int) -> tuple[LoopState, dict]:
        t0 = time.perf_counter()
        ev = refine.evidence(ve, state.log_odds, collision, world.spec, cfg.sensor)
        b, st = refine.resample_move(state.belief, key=jax.random.fold_in(k_refine, k),
                                     evidence=ev, collision=collision, spec=world.spec,
                                     config=config)
        jax.block_until_ready(b)
        return (LoopState(belief=b, log_odds=state.log_odds),
                _refine_row(st, time.perf_counter() - t0))

    out = {}
    for variant in variants:
        data = world.new_data()
        state = LoopState(belief=b0, log_odds=lo0)
        extra = {}
        if variant == "refine":
            state, extra = move(state, 0)
        rows = [dict(_row(state.belief, true_pose, symmetry), action=0, **extra)]
        for k in range(n_actions):
            plan = pipe.plan(state, key=jax.random.fold_in(k_plan, k),
                             choice_key=jax.random.fold_in(k_choose, k))
            if plan.n_valid == 0:
                break
            ex = pipe.execute(plan, data)
            state = pipe.update(state, plan, Outcome.from_execution(ex))
            if not np.any(np.isfinite(np.asarray(state.belief.log_w))):
                rows.append({"action": k + 1, "collapsed": True})
                break
            extra = {}
            if variant == "refine":
                state, extra = move(state, k + 1)
            rows.append(dict(_row(state.belief, true_pose, symmetry), action=k + 1,
                             primitive=plan.primitive, expected_gain=plan.expected_gain,
                             **extra))
        out[variant] = rows
    return {"seed": seed, **out}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--actions", type=int, default=5, help="actions per episode")
    ap.add_argument("--moves", type=int, default=refine.RefineConfig.n_moves,
                    help="MH steps per resample-move")
    ap.add_argument("--view-weight", type=float, default=1.0,
                    help="exponent of eq. 1's overlap in the target (ViewEvidence.weight)")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--out", type=pathlib.Path, default=_OUT)
    args = ap.parse_args(argv)
    config = refine.RefineConfig(n_moves=args.moves)
    runs = []
    print("seed variant act  best mm  best deg  mean mm  mean deg  spread mm  spread deg  "
          "entropy  ESS-in  uniq  acc  rm s  near")
    for seed in args.seeds:
        run = run_seed(seed, args.actions, config, args.view_weight, tuple(args.variants))
        runs.append(run)
        for variant in args.variants:
            for r in run[variant]:
                if r.get("collapsed"):
                    print(f"{seed:4d} {variant:7s} {r['action']:3d}  collapsed", flush=True)
                    continue
                print(f"{seed:4d} {variant:7s} {r['action']:3d} {r['best_position_mm']:8.2f} "
                      f"{r['best_rotation_deg']:9.2f} {r['mean_position_mm']:8.2f} "
                      f"{r['mean_rotation_deg']:9.2f} {r['spread_position_mm']:10.2f} "
                      f"{r['spread_rotation_deg']:11.2f} {r['entropy']:8.2f} "
                      f"{r.get('ess_before_refine', r['ess']):7.1f} {r.get('n_unique', 0):5d} "
                      f"{r.get('acceptance', 0.0):4.2f} {r.get('refine_wall_s', 0.0):5.1f} "
                      f"{r['mass_near_best']:5.2f}",
                      flush=True)
    out = {"device": str(jax.devices()[0]), "versions": episode.versions(),
           "refine_config": vars(config), "view_weight": args.view_weight,
           "actions": args.actions, "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
