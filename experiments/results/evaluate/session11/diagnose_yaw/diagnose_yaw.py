"""Session 11 diagnostic: is a failing seed's last few degrees a lack of particles near the
truth, or evidence that points elsewhere?

Runs the default episode for one seed (CPU defaults, as ``nbpe run``), keeping every executed
action and its outcome. Then, at poses turned about the object's vertical axis through its
centroid by -15..15 deg around the true pose (and around the reported estimate), it prints:
  * each executed action's physics replay stop (the executor, noise-free), and the physics
    check's log-likelihood of the observed stop (waypoint, sigma 1.5, eps 0.05; the default
    check) and at the physics step (sigma 0.5);
  * the accumulated view + grid log-likelihood (``nbpe.refine.accumulated_log_likelihood`` on
    the final grid);
  * the belief's weight per 1-deg bin of yaw offset from the truth.

Run at c4954d4 (the turn search was off by default then) for seeds 4 and 15: ``diag4.log``,
``diag15.log`` and their JSON beside this file.

    PYTHONPATH=$PWD python \
        experiments/results/evaluate/session11/diagnose_yaw/diagnose_yaw.py SEED [OUT.json]
"""

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

import nbpe.episode as ep
from nbpe import physics_check, refine
from nbpe import scene as scene_mod
from nbpe.validation import make_c_rollout

seed = int(sys.argv[1])
out = sys.argv[2] if len(sys.argv) > 2 else None
record = {}
orig_update = ep.Pipeline.bayes_update


def spy(self, state, plan, outcome, **kw):
    record.setdefault("steps", []).append((plan.action, outcome))
    record["pipe"] = self
    new = orig_update(self, state, plan, outcome, **kw)
    record["state"] = new
    return new


ep.Pipeline.bayes_update = spy
orig_capture = ep.Pipeline.capture


def spy_capture(self, data, *, key):
    v = orig_capture(self, data, key=key)
    record.setdefault("view", v)
    return v


ep.Pipeline.capture = spy_capture
scene = scene_mod.default_scene()
cfg = ep.auto_config()
res = ep.run_episode(scene, cfg, seed=seed, progress=False)
print(f"seed {seed}: {res.summary()}  termination: {res.termination}")
pipe, state = record["pipe"], record["state"]
w = pipe.world
sym = w.symmetries[0]
truth = res.final_object_pose
est = res.final.estimate
T = cfg.n_waypoints
up = np.array([0.0, 0.0, 1.0])


def turned(pose, deg):
    pose = np.asarray(pose, np.float64)
    r = Rotation.from_quat(pose[[4, 5, 6, 3]])
    c = pose[:3] + r.apply(np.asarray(sym.center, np.float64))
    t = Rotation.from_rotvec(np.radians(deg) * up)
    q = (t * r).as_quat()[[3, 0, 1, 2]]
    p = c + t.apply(pose[:3] - c)
    return np.concatenate([p, q])


offsets = np.arange(-15, 16, 1.0)
rollout = make_c_rollout(w.model, w.geom, w.params, physics_check.replay_config(cfg.execute))
view_ev = refine.view_evidence(w.surfaces[0], record["view"], key=jax.random.PRNGKey(7))
ev = refine.evidence(view_ev, state.log_odds, w.collisions[0], w.spec, cfg.sensor)
rows = {}
for name, centre in (("truth", truth), ("estimate", est)):
    poses = np.stack([turned(centre, d) for d in offsets])
    vg = np.asarray(refine.accumulated_log_likelihood(jnp.asarray(poses, jnp.float32), ev))
    ll_w = np.zeros(len(offsets))
    ll_s = np.zeros(len(offsets))
    stops = []
    for action, outc in record["steps"]:
        one = jax.tree.map(lambda x: np.asarray(x)[None], action)
        rep = rollout(one, np.zeros(len(poses), np.int64), poses)
        st = np.asarray(rep.stop_time)
        pr = np.asarray(rep.stop_progress, np.float64)
        stops.append((int(outc.stop_time), float(outc.stop_progress), st.tolist()))
        ll_w += physics_check.stop_log_likelihood(outc.stop_time, st, T, eps=0.05, sigma=1.5)
        ll_s += physics_check.stop_log_likelihood(outc.stop_progress, pr, T, eps=0.05,
                                                  sigma=0.5)
    rows[name] = dict(offsets=offsets.tolist(), view_grid=vg.tolist(), check_wp=ll_w.tolist(),
                      check_step=ll_s.tolist(), stops=stops)
    print(f"\naround the {name} (yaw offset deg: view+grid rel, check(wp) , check(step), "
          "replayed stop per action; observed:",
          [(s[0], round(s[1], 2)) for s in stops], ")")
    for i, d in enumerate(offsets):
        print(f"{d:+5.0f}  {vg[i] - vg.max():8.2f}  {ll_w[i]:7.2f}  {ll_s[i]:7.2f}   ",
              [s[2][i] for s in stops])

# The belief's weight by yaw offset from the truth (particles within 1 cm and 15 deg of tilt).
b = state.belief
P = np.asarray(b.poses, np.float64)
lw = np.asarray(b.log_w, np.float64)
wgt = np.exp(lw - lw.max())
wgt /= wgt.sum()
rt = Rotation.from_quat(truth[[4, 5, 6, 3]])
rel = [rt.inv() * Rotation.from_quat(p[[4, 5, 6, 3]]) for p in P]
yaw = np.array([np.degrees(r.as_rotvec() @ rt.inv().apply(up)) for r in rel])
tilt = np.array([np.degrees(np.linalg.norm(r.as_rotvec() - (r.as_rotvec() @ rt.inv().apply(up))
                                           * rt.inv().apply(up))) for r in rel])
print("\nbelief weight by yaw offset from the truth (tilt < 5 deg):")
h = {}
for y, t_, ww in zip(yaw, tilt, wgt, strict=True):
    if t_ < 5 and abs(y) <= 15:
        h[int(np.round(y))] = h.get(int(np.round(y)), 0.0) + ww
for k in sorted(h):
    print(f"{k:+4d} {h[k]:.3f} " + "#" * int(60 * h[k]))
print("estimate error", res.final.position_error * 1000, "mm", res.final.rotation_error_deg,
      "deg; particles with tilt<5 & |yaw|<=15:", int(np.sum((tilt < 5) & (np.abs(yaw) <= 15))))
if out:
    rows.update(seed=seed, yaw=yaw.tolist(), tilt=tilt.tolist(), weight=wgt.tolist(),
                error=[res.final.position_error, res.final.rotation_error_deg])
    json.dump(rows, open(out, "w"))
