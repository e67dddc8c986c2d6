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
import dataclasses
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from nbpe import (  # noqa: E402
    actions,
    episode,
    execute,
    gain,
    objects,
    occupancy,
    prior,
    refine,
    robot,
    se3,
    sensing,
)
from nbpe import belief as bm  # noqa: E402
from nbpe import scene as scene_mod  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402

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
    k_view, k_prior, k_plan, k_choose = jax.random.split(jax.random.key(seed), 4)
    obj = sc.load_object()
    surface = objects.sample_surface(obj, cfg.n_points, seed=seed)
    collision = objects.scale_surface(surface, cfg.collision_scale)
    exec_cfg = cfg.exec_config()
    model = cfg.execution_model(sc)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    spec = sc.grid()
    true_pose = np.asarray(sc.object_pose, np.float64)
    symmetry = objects.symmetries(obj)

    view = sensing.capture(sc, model, key=k_view, data=data)
    lo0, _ = occupancy.integrate_view(occupancy.prior_log_odds(spec, cfg.sensor), spec, view,
                                      cfg.sensor)
    sample = prior.sample_prior(surface, view, key=k_prior, config=cfg.prior_config())
    b0 = bm.make_belief(sample.poses, prior.prior_log_weights(sample), collision, spec)
    b0 = bm.reweight_by_occupancy(b0, lo0, cfg.sensor)
    b0 = bm.prune(b0, threshold=cfg.prune_threshold)
    ve = refine.view_evidence(surface, view, key=jax.random.fold_in(k_prior, 1),
                              config=cfg.prior_config(), weight=view_weight)

    gain_cfg = cfg.gain_config(geom)
    update_cfg = dataclasses.replace(gain_cfg, free_space_from="all")
    scorer = gain.make_scorer(spec, cfg.planner_config(geom),
                              sweep_fn=cfg.planner_sweep_fn(geom, params),
                              q_weights=1.0 / np.square(exec_cfg.sigma_q(params)))
    k_refine = jax.random.fold_in(k_prior, 2)

    def move(b, log_odds, k):
        t0 = time.perf_counter()
        ev = refine.evidence(ve, log_odds, collision, spec, cfg.sensor)
        b, st = refine.resample_move(b, key=jax.random.fold_in(k_refine, k), evidence=ev,
                                     collision=collision, spec=spec, config=config)
        jax.block_until_ready(b)
        return b, _refine_row(st, time.perf_counter() - t0)

    out = {}
    for variant in variants:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        b, log_odds = b0, lo0
        extra = {}
        if variant == "refine":
            b, extra = move(b, log_odds, 0)
        rows = [dict(_row(b, true_pose, symmetry), action=0, **extra)]
        for k in range(n_actions):
            post = bm.occupancy_posterior(b, log_odds)
            cands = actions.sample_candidates(
                geom, params, key=jax.random.fold_in(k_plan, k), n=cfg.n_candidates,
                posterior=post, measured_log_odds=log_odds, spec=spec,
                config=cfg.action_config())
            if not np.any(np.asarray(cands.valid)):
                break
            res = scorer(b, log_odds, cands)
            best = int(res.best)
            one = jax.tree.map(lambda x, i=best: x[i], cands)
            ex = execute.execute_action(model, data, geom, params, one, config=exec_cfg)
            measured = cfg.measured_sweep(geom, params, one, ex)
            b, log_odds = gain.update_belief(b, log_odds, measured, ex.stop_time, spec,
                                             update_cfg, predicted_stop=res.stop_time[best])
            b = bm.prune(b, threshold=cfg.prune_threshold)
            if not np.any(np.isfinite(np.asarray(b.log_w))):
                rows.append({"action": k + 1, "collapsed": True})
                break
            extra = {}
            if variant == "refine":
                b, extra = move(b, log_odds, k + 1)
            rows.append(dict(_row(b, true_pose, symmetry), action=k + 1,
                             primitive=actions.PRIMITIVES[int(one.primitive)],
                             expected_gain=float(res.gain[best]), **extra))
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
