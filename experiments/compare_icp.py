"""nbpe's pose belief vs ICP on single views of the mug with its handle hidden (issue 3).

For each of ``--views`` seeded views of the default scene (the mug upright on the table, its
handle turned away from the camera; the true yaw varies in ``[-yaw_range, yaw_range]`` and the
Kinect noise seed with the view) this runs

* nbpe: the prior of eq. 1 (``nbpe.prior.sample_prior``), a belief on the scene's grid with the
  95% collision model, reweighted by the view's own occupancy grid (eqs. 2-3; the view is
  integrated with ``nbpe.occupancy.integrate_view``), then pruned at ``--prune`` x the best
  weight (as an episode does);
* ICP: ``trimesh.registration.icp`` of the view's object points (the points above the table,
  the same segmentation nbpe uses) onto a dense sample of the mug's surface, from ``--starts``
  upright starts at evenly spaced yaws around the cloud's centroid (plus the same number of
  random orientations), keeping the result with the lowest final cost.

Per method it reports whether the true pose is inside the answer (some hypothesis within
``1 cm`` and ``15 degrees``; for ICP its best result), the error of the single best answer, and
the spread of the answer over the handle's angle: the circular standard deviation of the
weighted yaw of the handle direction (the object's +x axis). For ICP the spread is that of the
starts that ended within 5% of the best cost, i.e. of the answers ICP could not tell apart;
ICP itself commits to one.

    python experiments/compare_icp.py --quick         # 4 views, small sizes (a few minutes)
    python experiments/compare_icp.py                 # 20 views (the issue's comparison)

Prints a table and writes JSON (machine, device, versions, sizes, per-view rows, summary) to
``experiments/results/compare_icp[_quick].json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from nbpe import belief as bm  # noqa: E402
from nbpe import episode, objects, pipeline, scene, se3  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402

POS_TOL = 0.01                 # m
ROT_TOL = math.radians(15.0)   # rad


def _yaw_pose(yaw: float) -> tuple[float, ...]:
    return (0.0, 0.0, 0.0, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def handle_yaw(poses: np.ndarray) -> np.ndarray:
    """World yaw (rad) of the handle direction (object +x axis) of poses ``[K, 7]``."""
    x = np.asarray(se3.quat_rotate(jnp.asarray(poses[:, 3:7]), jnp.array([1.0, 0.0, 0.0])))
    return np.arctan2(x[:, 1], x[:, 0])


def circular_std_deg(angles: np.ndarray, weights: np.ndarray) -> float:
    """Circular standard deviation sqrt(-2 ln R) (degrees) of weighted angles (rad)."""
    w = np.asarray(weights, np.float64)
    if w.sum() <= 0:
        return float("nan")
    w = w / w.sum()
    r = math.hypot(float((w * np.cos(angles)).sum()), float((w * np.sin(angles)).sum()))
    return math.degrees(math.sqrt(-2.0 * math.log(max(r, 1e-300))))


def _inside(poses: np.ndarray, true: np.ndarray) -> np.ndarray:
    dp, dr = se3.pose_error(jnp.asarray(poses, jnp.float32), jnp.asarray(true)[None])
    return (np.asarray(dp) < POS_TOL) & (np.asarray(dr) < ROT_TOL)


def _errors(pose: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    dp, dr = se3.pose_error(jnp.asarray(pose, jnp.float32), jnp.asarray(true))
    return float(dp), math.degrees(float(dr))


def run_icp(cloud: np.ndarray, model_pts: np.ndarray, *, starts: int, seed: int,
            iterations: int) -> dict:
    """ICP of the object cloud ``[K, 3]`` (world) onto model surface points (object frame)
    from ``2 * starts`` initial poses. Returns the best pose, its cost, and every result."""
    rng = np.random.default_rng(seed)
    centre = cloud.mean(axis=0)
    rots = [Rotation.from_euler("z", 2 * math.pi * k / starts) for k in range(starts)]
    rots += list(Rotation.random(starts, random_state=rng))
    poses, costs = [], []
    for rot in rots:
        # Start with the object's origin under the cloud's centroid, on the table.
        start = np.eye(4)
        start[:3, :3] = rot.as_matrix()
        start[:3, 3] = [centre[0], centre[1], 0.0]
        # ICP moves the partial cloud onto the full model: world -> object = start^-1.
        matrix, _, cost = trimesh.registration.icp(
            cloud, model_pts, initial=np.linalg.inv(start), max_iterations=iterations,
            threshold=1e-6, scale=False, reflection=False)
        obj_to_world = np.linalg.inv(matrix)
        quat = np.roll(Rotation.from_matrix(obj_to_world[:3, :3]).as_quat(), 1)
        poses.append(np.concatenate([obj_to_world[:3, 3], quat]))
        costs.append(float(cost))
    poses, costs = np.asarray(poses, np.float32), np.asarray(costs)
    return {"poses": poses, "costs": costs, "best": int(np.argmin(costs))}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=20, help="number of seeded views")
    ap.add_argument("--chains", type=int, default=512, help="prior chains H")
    ap.add_argument("--steps", type=int, default=200, help="annealing steps per chain")
    ap.add_argument("--points", type=int, default=500, help="model surface points P")
    ap.add_argument("--yaw-range", type=float, default=30.0,
                    help="true yaw drawn in [-r, r] degrees (0 = handle straight away)")
    ap.add_argument("--prune", type=float, default=1e-4,
                    help="prune threshold (x best weight), as nbpe.episode's default")
    ap.add_argument("--starts", type=int, default=12, help="ICP yaw starts (+ as many random)")
    ap.add_argument("--icp-iterations", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true",
                    help="4 views, 192 chains x 80 steps, P = 200, 6 ICP starts")
    ap.add_argument("--out", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.views, args.chains, args.steps, args.points, args.starts = 4, 192, 80, 200, 6
    if args.views < 1 or args.chains < 1 or args.steps < 1 or args.points < 1:
        ap.error("--views, --chains, --steps and --points must be positive")

    base = scene.default_scene()
    config = episode.EpisodeConfig(n_hypotheses=args.chains, prior_steps=args.steps,
                                   n_points=args.points, prune_threshold=args.prune)
    obj = base.load_object()
    surface = objects.sample_surface(obj, args.points, seed=args.seed)
    dense = np.asarray(trimesh.sample.sample_surface(obj.mesh, 5000, seed=args.seed)[0])
    handle_pts = np.asarray(surface.points)[np.asarray(surface.points)[:, 0] > 0.045]
    prior_config = config.prior_config()
    rng = np.random.default_rng(args.seed)
    yaws = rng.uniform(-args.yaw_range, args.yaw_range, args.views)

    rows = []
    for v, yaw_deg in enumerate(yaws):
        sc = dataclasses.replace(base, object_pose=_yaw_pose(math.radians(yaw_deg)),
                                 seed=args.seed + v)
        true = np.asarray(sc.object_pose, np.float32)
        pipe = pipeline.Pipeline.from_scene(sc, config, seed=args.seed)
        key_view, key_prior = jax.random.split(jax.random.key(args.seed * 1000 + v))
        view = pipe.capture(pipe.world.new_data(), key=key_view)
        pts, valid = np.asarray(view.points), np.asarray(view.valid)
        cloud = pts[valid & (pts[:, 2] > prior_config.table_z + prior_config.table_crop)]
        # How much of the handle the camera sees (scene points within 3 mm of it).
        hw = np.asarray(se3.pose_apply(jnp.asarray(true), jnp.asarray(handle_pts)))
        d = np.linalg.norm(cloud[:, None, :] - hw[None], axis=-1)
        handle_seen = int((d.min(axis=1) < 0.003).sum())

        t0 = time.perf_counter()
        log_odds, _ = pipe.integrate(view)
        stages = pipe.prior_stages(view, log_odds, key=key_prior)
        jax.block_until_ready(stages)
        t_nbpe = time.perf_counter() - t0
        smp, b0, b1r, b1 = stages

        t0 = time.perf_counter()
        icp = run_icp(cloud, dense, starts=args.starts, seed=args.seed + v,
                      iterations=args.icp_iterations)
        t_icp = time.perf_counter() - t0

        poses = np.asarray(b0.poses)
        w0, w1 = np.exp(np.asarray(b0.log_w)), np.exp(np.asarray(b1.log_w))
        w1r = np.exp(np.asarray(b1r.log_w, np.float64))
        hy = handle_yaw(poses)
        inside = _inside(poses, true)
        best_icp = icp["poses"][icp["best"]]
        tie = icp["costs"] <= icp["costs"][icp["best"]] * 1.05
        row = {
            "view": v, "true_yaw_deg": float(yaw_deg), "handle_points_seen": handle_seen,
            "cloud_points": int(len(cloud)),
            "prior_inside": bool(np.any(inside & np.asarray(smp.accepted))),
            "belief_inside": bool(np.any(inside & (w1 > 0))),
            "belief_mass_inside": float(w1[inside].sum()),
            # log10 of (best weight inside the bounds / best weight) after reweighting, so any
            # prune threshold can be applied afterwards (-inf: none inside).
            "belief_inside_log10_ratio": float(np.log10(max(
                float(np.max(np.where(inside, w1r, 0.0))), 1e-300) / w1r.max())),
            "belief_alive": int((w1 > 0).sum()),
            "belief_ess": float(bm.effective_sample_size(b1)),
            "belief_best_err": _errors(np.asarray(bm.best_pose(b1)), true),
            "prior_handle_std_deg": circular_std_deg(hy, w0),
            "belief_handle_std_deg": circular_std_deg(hy, w1),
            "icp_inside": bool(_inside(best_icp[None], true)[0]),
            "icp_any_start_inside": bool(np.any(_inside(icp["poses"], true))),
            "icp_best_err": _errors(best_icp, true),
            "icp_best_cost": float(icp["costs"][icp["best"]]),
            "icp_tied_starts": int(tie.sum()),
            "icp_tied_handle_std_deg": circular_std_deg(handle_yaw(icp["poses"][tie]),
                                                        np.ones(int(tie.sum()))),
            "seconds": {"nbpe_prior": t_nbpe, "icp": t_icp},
        }
        rows.append(row)
        print(f"view {v:2d} yaw {yaw_deg:+6.1f}  nbpe in={row['belief_inside']!s:5} "
              f"(prior {row['prior_inside']!s:5}) spread {row['belief_handle_std_deg']:5.1f} deg"
              f" | ICP in={row['icp_inside']!s:5} err {row['icp_best_err'][0] * 100:4.1f} cm "
              f"{row['icp_best_err'][1]:5.1f} deg  ({t_nbpe:.1f} s / {t_icp:.1f} s)",
              flush=True)

    def frac(key):
        return float(np.mean([r[key] for r in rows]))

    def med(key, i=None):
        vals = [r[key] if i is None else r[key][i] for r in rows]
        return float(np.median(vals))

    summary = {
        "views": len(rows),
        "nbpe_prior_inside": frac("prior_inside"),
        "nbpe_belief_inside": frac("belief_inside"),
        "nbpe_belief_mass_inside_median": med("belief_mass_inside"),
        "nbpe_prior_handle_std_deg_median": med("prior_handle_std_deg"),
        "nbpe_belief_handle_std_deg_median": med("belief_handle_std_deg"),
        "nbpe_best_pose_err_cm_median": 100 * med("belief_best_err", 0),
        "nbpe_best_pose_err_deg_median": med("belief_best_err", 1),
        "icp_best_inside": frac("icp_inside"),
        "icp_any_start_inside": frac("icp_any_start_inside"),
        "icp_best_err_cm_median": 100 * med("icp_best_err", 0),
        "icp_best_err_deg_median": med("icp_best_err", 1),
        "icp_tied_handle_std_deg_median": med("icp_tied_handle_std_deg"),
        "handle_points_seen_max": int(max(r["handle_points_seen"] for r in rows)),
    }
    dev = jax.devices()[0]
    result = {
        "experiment": "compare_icp",
        "machine": {"node": platform.node(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "python": platform.python_version()},
        "device": {"platform": dev.platform, "kind": dev.device_kind},
        "versions": {"jax": jax.__version__, "trimesh": trimesh.__version__,
                     "numpy": np.__version__},
        "sizes": {"views": args.views, "chains": args.chains, "steps": args.steps,
                  "points": args.points, "icp_starts": 2 * args.starts,
                  "icp_iterations": args.icp_iterations, "yaw_range_deg": args.yaw_range,
                  "prune": args.prune, "seed": args.seed, "quick": args.quick},
        "tolerance": {"position_m": POS_TOL, "rotation_deg": math.degrees(ROT_TOL)},
        "prior_config": dataclasses.asdict(config),
        "summary": summary,
        "rows": rows,
    }
    name = "compare_icp_quick.json" if args.quick else "compare_icp.json"
    out = args.out or pathlib.Path(__file__).resolve().parent / "results" / name
    atomic_write_json(out, result)

    print()
    print(f"{'method':<8} {'true pose inside':>17} {'best err cm':>12} {'best err deg':>13} "
          f"{'handle spread deg':>18}")
    print(f"{'nbpe':<8} {summary['nbpe_belief_inside']:>17.2f} "
          f"{summary['nbpe_best_pose_err_cm_median']:>12.2f} "
          f"{summary['nbpe_best_pose_err_deg_median']:>13.1f} "
          f"{summary['nbpe_belief_handle_std_deg_median']:>18.1f}")
    print(f"{'ICP':<8} {summary['icp_best_inside']:>17.2f} "
          f"{summary['icp_best_err_cm_median']:>12.2f} "
          f"{summary['icp_best_err_deg_median']:>13.1f} {'0 (one answer)':>18}")
    print(f"(medians over {len(rows)} views; nbpe prior alone: inside "
          f"{summary['nbpe_prior_inside']:.2f}, handle spread "
          f"{summary['nbpe_prior_handle_std_deg_median']:.1f} deg; ICP starts tied within 5% "
          f"of the best cost spread {summary['icp_tied_handle_std_deg_median']:.1f} deg; "
          f"handle points seen <= {summary['handle_points_seen_max']})")
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
