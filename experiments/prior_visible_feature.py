"""The prior alone (no actions) on scenes whose distinguishing feature is in view, or hidden.

For each setting and seed this builds the belief exactly as ``nbpe.episode.run_episode`` does
before its first action — depth view, occupancy grid, prior (eq. 1 plus, when enabled, the
scene->model term of ``nbpe.prior.PriorConfig.explain_weight``), occupancy reweighting (eqs.
2-3), pruning — and reports the best hypothesis' error against the true pose (modulo the
object's symmetries), the weight the belief puts within the success bounds, its entropy and
effective sample size.

Settings:
  mug_visible   the mug with its handle facing the camera (camera on +x);
  mug_default   the default scene (camera on -x, handle hidden behind the body);
  knob_visible  a cylinder (7 cm x 10 cm) with a 1.6 cm knob on its side, facing the camera;
  knob_hidden   the same, the knob behind the body;
  plate         a 12 x 8 x 1 cm plate standing on its long edge, seen at 45 deg to its face.

The two objects of this script's own making are generated with trimesh (unions of convex
parts, written as STL into the results folder's ``meshes/``) and loaded as user meshes.

Usage (from a worktree: ``PYTHONPATH=$PWD``)::

    nice python experiments/prior_visible_feature.py --seeds 20 --tag after
    nice python experiments/prior_visible_feature.py --seeds 20 --tag before --explain-weight 0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

import numpy as np
import trimesh

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _sweep  # noqa: E402

OUT = _sweep.RESULTS / "prior_visible_feature"
SETTINGS = ("mug_visible", "mug_default", "knob_visible", "knob_hidden", "plate")


def _knob_cylinder() -> trimesh.Trimesh:
    """A 7 cm x 10 cm cylinder with a 1.6 x 1.6 x 1.6 cm box knob on its +x side at 6 cm."""
    body = trimesh.creation.cylinder(radius=0.035, height=0.10, sections=64)
    body.apply_translation([0, 0, 0.05])
    knob = trimesh.creation.box(extents=[0.02, 0.016, 0.016])
    knob.apply_translation([0.035 + 0.006, 0.0, 0.06])
    return trimesh.boolean.union([body, knob], engine="manifold")


def _plate() -> trimesh.Trimesh:
    """A 12 x 1 x 8 cm plate standing on its 12 x 1 cm edge (base at z = 0)."""
    plate = trimesh.creation.box(extents=[0.12, 0.01, 0.08])
    plate.apply_translation([0, 0, 0.04])
    return plate


def make_setting(name: str, mesh_dir: pathlib.Path):
    """The scene of a setting (see the module docstring)."""
    from nbpe import scene as scene_mod

    if name == "mug_visible":
        return _sweep.make_scene(object="mug", occlusion="none")
    if name == "mug_default":
        return scene_mod.default_scene()
    mesh_dir.mkdir(parents=True, exist_ok=True)
    if name.startswith("knob"):
        path = mesh_dir / "knob_cylinder.stl"
        if not path.exists():
            _knob_cylinder().export(path)
        return _sweep.make_scene(object=str(path), mass=0.3,
                                 occlusion="none" if name == "knob_visible" else "full")
    if name == "plate":
        path = mesh_dir / "plate.stl"
        if not path.exists():
            _plate().export(path)
        s = _sweep.make_scene(object=str(path), mass=0.2)
        return dataclasses.replace(s, camera=dataclasses.replace(
            s.camera, position=(-0.42, -0.42, 0.4)))
    raise ValueError(f"unknown setting {name!r}")


def prior_belief(scene, config, prior_cfg, seed: int) -> dict:
    """The belief before the first action, as ``run_episode`` builds it, and its errors."""
    import jax
    import jax.numpy as jnp
    import mujoco

    from nbpe import belief as belief_mod
    from nbpe import objects, occupancy, prior, se3, sensing

    key = jax.random.key(seed)
    k_view, k_prior, _, _ = jax.random.split(key, 4)
    sensor = config.sensor
    obj = scene.load_object()
    surface = objects.sample_surface(obj, config.n_points, seed=seed)
    collision = objects.scale_surface(surface, config.collision_scale)
    model = config.execution_model(scene)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    spec = scene.grid()
    true_pose = np.asarray(scene.object_pose, np.float64)
    view = sensing.capture(scene, model, key=k_view, data=data)
    log_odds, _ = occupancy.integrate_view(occupancy.prior_log_odds(spec, sensor), spec, view,
                                           sensor)
    t0 = time.perf_counter()
    sample = prior.sample_prior(surface, view, key=k_prior, config=prior_cfg)
    jax.block_until_ready(sample)
    prior_s = time.perf_counter() - t0
    b = belief_mod.make_belief(sample.poses, prior.prior_log_weights(sample), collision, spec)
    b = belief_mod.reweight_by_occupancy(b, log_odds, sensor)
    b = belief_mod.prune(b, threshold=config.prune_threshold)
    symmetry = objects.symmetries(obj)
    pos, rot = se3.pose_error_sym(jnp.asarray(true_pose, jnp.float32), b.poses, symmetry)
    pos, rot = np.asarray(pos), np.degrees(np.asarray(rot))
    w = np.exp(np.asarray(b.log_w, np.float64))
    best = int(np.argmax(w))
    near = (pos < config.success_position) & (rot < config.success_rotation_deg)
    return {
        "seed": seed,
        "position_error": float(pos[best]),
        "rotation_error_deg": float(rot[best]),
        "solved": bool(near[best]),
        "weight_near_truth": float(np.sum(w[near])),
        "n_near_truth": int(np.sum(near & (w > 0))),
        "entropy": float(belief_mod.entropy(b)),
        "ess": float(belief_mod.effective_sample_size(b)),
        "n_alive": int(np.sum(w > 0)),
        "n_accepted": int(np.sum(np.asarray(sample.accepted))),
        "prior_s": prior_s,
    }


def _summary(rows: list[dict]) -> dict:
    def col(k):
        return np.asarray([r[k] for r in rows], np.float64)

    return {
        "n": len(rows),
        "solved": int(col("solved").sum()),
        "rotation_error_deg_median": float(np.median(col("rotation_error_deg"))),
        "position_error_mm_median": float(np.median(col("position_error")) * 1e3),
        "weight_near_truth_mean": float(col("weight_near_truth").mean()),
        "entropy_mean": float(col("entropy").mean()),
        "ess_mean": float(col("ess").mean()),
        "prior_s_mean": float(col("prior_s").mean()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--settings", nargs="+", choices=SETTINGS, default=list(SETTINGS))
    ap.add_argument("--tag", default="after", help="name of the JSON file written")
    ap.add_argument("--explain-weight", type=float, default=None,
                    help="PriorConfig.explain_weight (default: the library default)")
    ap.add_argument("--prior", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="other PriorConfig overrides (numbers)")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)

    from nbpe.compile_cache import enable_compile_cache

    enable_compile_cache()
    from nbpe import episode

    config = episode.auto_config()
    prior_cfg = config.prior_config()
    overrides = {}
    if args.explain_weight is not None:
        overrides["explain_weight"] = args.explain_weight
    for item in args.prior:
        k, v = item.split("=", 1)
        overrides[k] = type(getattr(prior_cfg, k))(v)
    prior_cfg = dataclasses.replace(prior_cfg, **overrides)

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"tag": args.tag, "prior_config": dataclasses.asdict(prior_cfg),
                     "episode_sizes": {"n_hypotheses": config.n_hypotheses,
                                       "n_points": config.n_points,
                                       "prior_steps": config.prior_steps},
                     "machine": {**episode.versions(), "cpu_count": os.cpu_count()},
                     "settings": {}}
    path = out / f"{args.tag}.json"
    if path.exists():
        # Settings run earlier under the same tag and prior configuration are kept.
        old = json.loads(path.read_text())
        if old.get("prior_config") == results["prior_config"]:
            results["settings"] = {k: v for k, v in old.get("settings", {}).items()
                                   if k not in args.settings}
    print(f"{'setting':14s} {'solved':>7s} {'rot med':>8s} {'pos med':>8s} {'w near':>7s} "
          f"{'H':>5s} {'ESS':>6s} {'prior s':>8s}")
    for name in args.settings:
        scene = make_setting(name, out / "meshes")
        rows = [prior_belief(scene, config, prior_cfg, seed) for seed in range(args.seeds)]
        s = _summary(rows)
        results["settings"][name] = {"summary": s, "seeds": rows}
        print(f"{name:14s} {s['solved']:3d}/{s['n']:<3d} {s['rotation_error_deg_median']:8.1f} "
              f"{s['position_error_mm_median']:8.1f} {s['weight_near_truth_mean']:7.2f} "
              f"{s['entropy_mean']:5.2f} {s['ess_mean']:6.1f} {s['prior_s_mean']:8.1f}",
              flush=True)
        path.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
