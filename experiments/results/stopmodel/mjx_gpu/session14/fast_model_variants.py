"""The planner's fast model with other model points and occupancy tests, against the MJX stops
recorded on the session-14 problem (mug, seed 7, 4,096 pairs; no physics rerun): agreement
within +-1 waypoint, all / spring / grasp / poke, and the mean fast - physics offset where
both stop. Output: fast_model_variants.log.

    python experiments/results/stopmodel/mjx_gpu/session14/fast_model_variants.py
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[3]))  # experiments/

import validate_stop_model as V  # noqa: E402

from nbpe import belief, execute, gain, objects, robot  # noqa: E402
from nbpe.scene import Scene  # noqa: E402

T_N = 32
rec = json.loads((HERE / "validate_mjx_mug_seed7.json").read_text())
sizes = rec["sizes"]
config = execute.ExecConfig(**{k: v for k, v in rec["config"].items()
                               if k in execute.ExecConfig.__dataclass_fields__})
scene = Scene(object=sizes["object"])
prob = V.build_problem(scene, config, n_hypotheses=64, n_candidates=sizes["candidates"],
                       n_waypoints=T_N, xy_noise=0.005, seed=7, finger_touch=True,
                       margin=0.005, saved=HERE / "problem_mug_seed7.npz")
det = rec["pairs_detail"]
pairs = np.asarray(det["pairs"])
phys = np.asarray(det["physics_stop"])
prim = np.asarray(det["primitive"])
print("reproduced", (prob.fast_stop[pairs[:, 0], pairs[:, 1]] == np.asarray(det["fast_stop"])
                     ).mean())


def agree(fast: np.ndarray) -> list[float]:
    both = (fast < T_N) & (phys < T_N)
    ok = np.where(both, np.abs(fast - phys) <= 1, (fast >= T_N) == (phys >= T_N))
    return ([round(float(ok.mean()), 3)] + [round(float(ok[prim == p].mean()), 3)
                                            for p in range(3)]
            + [round(float((fast - phys)[both].mean()), 2)])


shape = scene.load_objects()[0]
for n_pts in (300, 1000):
    for scale in (0.95, 1.0):
        for margin in (0.0025, 0.005):
            col = objects.scale_surface(objects.sample_surface(shape, n_pts, seed=7), scale)
            b = belief.make_belief(prob.poses, np.zeros(64, np.float32), col, scene.grid())
            fast = dataclasses.replace(prob, belief=b).fast_stops(
                config.q_thres, finger_touch=True, margin=margin)[pairs[:, 0], pairs[:, 1]]
            print("points", n_pts, "scale", scale, "margin", margin,
                  "agree all/spring/grasp/poke, late:", agree(fast), flush=True)

spec = scene.grid()
for margin in (0.0, 0.0025, 0.005):
    scorer = gain.make_scorer(
        spec, gain.GainConfig(q_thres=config.q_thres, occupancy="direct",
                              max_radius=gain.GainConfig.max_radius + margin),
        sweep_fn=robot.SweepModel(rigid_hand=True, margin=margin),
        sweep_args=(prob.geom, prob.params), q_weights=prob.config.q_weights(prob.params))
    fast = np.asarray(scorer(prob.belief, prob.log_odds, prob.actions).stop_time)
    print("occupancy direct, points 300, scale 0.95, margin", margin,
          "agree all/spring/grasp/poke, late:", agree(fast[pairs[:, 0], pairs[:, 1]]), flush=True)
