"""Do approach directions chosen to sweep the disagreement find the knob? The knob cylinder
(knob hidden), CPU defaults, the first planning step's expected gains from the same prior with
``ActionConfig.sweep_directions`` K = 1 (straight from a random direction) and K > 1.

    python experiments/results/evaluate/session18/knob_sweep.py [SETTING] [SEED] > LOG
"""

import dataclasses
import pathlib
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))
import evaluate  # noqa: E402

from nbpe import actions, belief, episode, pipeline  # noqa: E402

setting = sys.argv[1] if len(sys.argv) > 1 else "knob_hidden"
seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
scene = evaluate.scene_of(setting)
base = episode.auto_config(backend="cpu")
pipe = pipeline.Pipeline.from_scene(scene, base, seed=seed)
k_view, k_prior, k_plan, k_choose = episode.episode_keys(seed)
state = pipe.observe(pipe.capture(pipe.world.new_data(), key=k_view), key=k_prior)
for k, over in (((1, 1),) if "--belief" in sys.argv else ((1, 1), (1, 4), (8, 4))):
    t = time.time()
    w = pipe.world
    acfg = dataclasses.replace(pipe.config.action_config(), sweep_directions=k,
                               oversample=over)
    cands = actions.sample_candidates(
        w.geom, w.params, key=jax.random.fold_in(k_plan, 0), n=pipe.config.n_candidates,
        posterior=belief.occupancy_posterior(state.belief, state.log_odds),
        measured_log_odds=state.log_odds, spec=w.spec, config=acfg)
    res = pipe.score(state.belief, state.log_odds, cands)
    gain = np.asarray(res.gain)
    valid = np.asarray(res.valid) & np.isfinite(gain)
    prim = np.asarray(cands.primitive)
    best = [f"{actions.PRIMITIVES[i]} {gain[valid & (prim == i)].max():.3f}"
            for i in range(3) if np.any(valid & (prim == i))]
    top = ", ".join(f"{g:.3f}" for g in np.sort(gain[valid])[::-1][:8])
    print(f"{setting} seed {seed} K {k} oversample {over}: {int(valid.sum())} valid; "
          f"best per primitive {'; '.join(best)}; the 8 best: {top}; {time.time() - t:.1f} s",
          flush=True)

# Where the belief's hypotheses put the knob: its yaw about the body's axis against the truth's.
if "--belief" in sys.argv:
    from nbpe import se3
    true = np.asarray(scene.object_pose, np.float64)
    poses = np.asarray(state.belief.poses)
    w = np.exp(np.asarray(state.belief.log_w))
    knob = np.array([0.041, 0.0, 0.06])
    def knob_world(pose):
        return np.asarray(se3.pose_apply(pose, knob))[0]
    kt = knob_world(true)
    kh = np.asarray(se3.pose_apply(poses, knob))[:, 0]

    def ang(v, c):
        return np.degrees(np.arctan2(v[..., 1] - c[..., 1], v[..., 0] - c[..., 0]))

    yaw = (ang(kh, poses[:, :3]) - ang(kt, true[:3]) + 180) % 360 - 180
    d = np.linalg.norm(poses[:, :3] - true[:3], axis=-1) * 1000
    order = np.argsort(yaw)
    hist, edges = np.histogram(yaw, bins=18, range=(-180, 180), weights=w)
    print("weight per 20 deg of knob yaw (relative to truth):",
          " ".join(f"{e:.0f}:{h:.2f}" for e, h in zip(edges[:-1], hist, strict=True)))
    print(f"position offset mm: weighted mean {np.sum(w * d):.1f}, median {np.median(d):.1f}")
    print("camera at", np.asarray(scene.camera.position) if hasattr(scene, "camera") else "?",
          "object at", true[:3], "knob world", kt)
    zax = np.asarray(se3.quat_rotate(poses[:, 3:], np.array([0.0, 0.0, 1.0])))
    tilt = np.degrees(np.arccos(np.clip(zax[:, 2], -1, 1)))
    top = np.argsort(-w)[:12]
    for i in top:
        print(f"  w {w[i]:.3f} pos {np.round(poses[i, :3] * 1000, 1)} mm tilt {tilt[i]:.1f} "
              f"knob yaw {yaw[i]:.0f}")
    print("weight with tilt < 10 deg", w[tilt < 10].sum(), "offset < 5 mm", w[d < 5].sum())
