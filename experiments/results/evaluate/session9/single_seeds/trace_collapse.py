"""Seed S of the default scene (``evaluate.py`` arguments after it): the weight within 1 cm /
15 deg of the truth before and after each update's free-space step and physics check.

    python experiments/results/evaluate/session9/single_seeds/trace_collapse.py 14
"""

import sys

import numpy as np

sys.path.insert(0, "experiments")
import evaluate  # noqa: E402

from nbpe import belief as belief_mod  # noqa: E402
from nbpe import episode, gain, physics_check, pipeline  # noqa: E402

seed = int(sys.argv[1])
args = evaluate._parse(["--seeds", "1", "--first-seed", str(seed), "--out", "/tmp/trace",
                        *sys.argv[2:]])
cfg = evaluate.config_of(evaluate.sizes_of(args), args.entropy_threshold)
scene = evaluate.scene_of("default")
true = np.asarray(scene.object_pose, np.float64)
symmetry = pipeline.Pipeline.from_scene(scene, cfg, seed=seed).world.symmetries[0]
update_belief, check_outcome = gain.update_belief, physics_check.check_outcome


def near(b):
    return float(belief_mod.mass_within(b, true, symmetry, position=0.01, rotation_deg=15.0))


def traced_update(b, *a, **k):
    out = update_belief(b, *a, **k)
    print(f"  free-space update: true mass {near(b):.3f} -> {near(out[0]):.3f}; stop {a[2]}",
          flush=True)
    return out


def traced_check(b, *a, **k):
    out = check_outcome(b, *a, **k)
    r = out[1]
    print(f"  physics check: true mass {near(b):.3f} -> {near(out[0]):.3f}; observed {a[4]}; "
          f"checked {len(r.checked)} mass {r.checked_mass:.3f} agree {r.agreeing_mass:.3f}; "
          f"nb {r.neighbour_replays}", flush=True)
    w = np.exp(np.asarray(b.log_w, np.float64))
    w /= w.sum()
    top = [(round(float(w[i]), 3), int(s), round(float(r.log_lik[i]), 2))
           for i, s in zip(r.checked[:10], r.physics_stop[:10], strict=True)]
    print("   top: (w, stop, ll)", top, flush=True)
    return out


gain.update_belief, physics_check.check_outcome = traced_update, traced_check
result = episode.run_episode(scene, cfg, seed=seed, progress=False)
for st in result.steps:
    print(st.index, st.primitive, st.stop_time, st.stop_reason,
          round(st.rotation_error_deg_after, 1))
