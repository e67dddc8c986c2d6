"""Does resample-move make the prior's estimate finer? (``nbpe.refine``)

For each seed of the default scene (CPU sizes of ``nbpe.episode.auto_config``) this builds the
episode's prior belief exactly as ``nbpe.episode.run_episode`` does (view, occupancy grid, eq. 1
chains, eqs. 2-3 reweighting, pruning), then applies ``--calls`` rounds of
``nbpe.refine.resample_move`` under the accumulated likelihood (the view's eq. 1 score and the
view's free space; no action yet), and reports, before and after each round, the error of the
best hypothesis (``nbpe.belief.best_pose``: the heaviest, or after a resampling the particle of
largest posterior density) and of the weighted mean pose, both modulo the object's symmetries
against the true pose, with the belief's pose spread (``nbpe.belief.pose_spread``), ESS,
distinct particles kept by the resampling, MH acceptance and wall time.

    PYTHONPATH=$PWD nice python experiments/refine_demo.py --seeds 0 1 2 3 --calls 3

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
import mujoco
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from nbpe import belief as bm  # noqa: E402
from nbpe import episode, objects, occupancy, prior, refine, se3, sensing  # noqa: E402
from nbpe import scene as scene_mod  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402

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
            "ess": float(bm.effective_sample_size(b)), "entropy": float(bm.entropy(b))}


def run_seed(seed: int, calls: int, config: refine.RefineConfig) -> dict:
    cfg = episode.auto_config()
    sc = scene_mod.default_scene()
    k_view, k_prior, _, _ = jax.random.split(jax.random.key(seed), 4)
    obj = sc.load_object()
    surface = objects.sample_surface(obj, cfg.n_points, seed=seed)
    collision = objects.scale_surface(surface, cfg.collision_scale)
    model = cfg.execution_model(sc)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    spec = sc.grid()
    true_pose = np.asarray(sc.object_pose, np.float64)
    symmetry = objects.symmetries(obj)

    view = sensing.capture(sc, model, key=k_view, data=data)
    log_odds, _ = occupancy.integrate_view(occupancy.prior_log_odds(spec, cfg.sensor), spec,
                                           view, cfg.sensor)
    sample = prior.sample_prior(surface, view, key=k_prior, config=cfg.prior_config())
    b = bm.make_belief(sample.poses, prior.prior_log_weights(sample), collision, spec)
    b = bm.reweight_by_occupancy(b, log_odds, cfg.sensor)
    b = bm.prune(b, threshold=cfg.prune_threshold)
    rows = [dict(_row(b, true_pose, symmetry), call=0)]

    ve = refine.view_evidence(surface, view, key=jax.random.fold_in(k_prior, 1),
                              config=cfg.prior_config())
    ev = refine.evidence(ve, log_odds, collision, spec, cfg.sensor)
    for c in range(1, calls + 1):
        t0 = time.perf_counter()
        b, st = refine.resample_move(b, key=jax.random.fold_in(k_prior, 100 + c), evidence=ev,
                                     collision=collision, spec=spec, config=config)
        jax.block_until_ready(b)
        rows.append(dict(_row(b, true_pose, symmetry), call=c,
                         wall_s=time.perf_counter() - t0,
                         ess_before=float(st.ess_before), n_unique=int(st.n_unique),
                         acceptance=float(st.acceptance),
                         step_position_mm=(np.asarray(st.step_position) * 1e3).tolist(),
                         step_rotation_deg=np.degrees(np.asarray(st.step_rotation)).tolist()))
    return {"seed": seed, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--calls", type=int, default=3, help="resample-move rounds")
    ap.add_argument("--moves", type=int, default=refine.RefineConfig.n_moves,
                    help="MH steps per round")
    ap.add_argument("--out", type=pathlib.Path, default=_OUT)
    args = ap.parse_args(argv)
    config = refine.RefineConfig(n_moves=args.moves)
    runs = []
    print("seed call  best mm  best deg  mean mm  mean deg  spread mm  spread deg    ESS  "
          "uniq  acc   wall s")
    for seed in args.seeds:
        run = run_seed(seed, args.calls, config)
        runs.append(run)
        for r in run["rows"]:
            print(f"{seed:4d} {r['call']:4d} {r['best_position_mm']:8.2f} "
                  f"{r['best_rotation_deg']:9.2f} {r['mean_position_mm']:8.2f} "
                  f"{r['mean_rotation_deg']:9.2f} {r['spread_position_mm']:10.2f} "
                  f"{r['spread_rotation_deg']:11.2f} {r['ess']:6.1f} "
                  f"{r.get('n_unique', 0):5d} {r.get('acceptance', 0.0):4.2f} "
                  f"{r.get('wall_s', 0.0):7.1f}", flush=True)
    out = {"device": str(jax.devices()[0]), "versions": episode.versions(),
           "refine_config": vars(config), "calls": args.calls, "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
