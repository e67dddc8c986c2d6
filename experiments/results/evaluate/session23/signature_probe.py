"""Does where the hand was pushed tell hypotheses apart that the stop's time does not? The
knob cylinder (knob hidden, CPU defaults), the first planned action of each seed: executed at
the truth, then replayed at the prior's 32 heaviest hypotheses and at 8 poses within 1.5 mm /
2 deg of the truth. For each replay: its stop and reason, its pose error, the knob's turn and
height, and the distance ``|z - z_obs|`` of its stop signature (``ExecutionResult.signature``)
from the one observed at the truth.

    python experiments/results/evaluate/session23/signature_probe.py SEED... > LOG
"""

import pathlib
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))
import evaluate  # noqa: E402

from nbpe import belief as belief_mod  # noqa: E402
from nbpe import episode, execute, pipeline, se3

KNOB = jnp.array([0.041, 0.0, 0.06])
STEPS = 1


def replay(w, cfg, action, pose):
    data = mujoco.MjData(w.model)
    jnt = w.model.body("object").jntadr[0]
    qa, va = int(w.model.jnt_qposadr[jnt]), int(w.model.jnt_dofadr[jnt])
    data.qpos[qa:qa + 7] = pose
    data.qvel[va:va + 6] = 0.0
    mujoco.mj_forward(w.model, data)
    return execute.execute_action(w.model, data, w.geom, w.params, action, config=cfg)


def angle(a, b):
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-9 or nb < 1e-9:
        return np.nan
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


def main(seed):
    scene = evaluate.scene_of("knob_hidden")
    pipe = pipeline.Pipeline.from_scene(scene, episode.auto_config(backend="cpu"), seed=seed)
    k_view, k_prior, k_plan, _ = episode.episode_keys(seed)
    state = pipe.observe(pipe.capture(pipe.world.new_data(), key=k_view), key=k_prior)
    w = pipe.world
    cfg = pipe.config.execute
    true = np.asarray(scene.object_pose, np.float64)
    for step in range(STEPS):
        plan = pipe.plan(state, key=jax.random.fold_in(k_plan, step))
        obs = replay(w, cfg, plan.action, true)
        print(f"seed {seed} step {step}: primitive {int(plan.action.primitive)}, observed stop "
              f"{obs.stop_time} ({obs.reason}), |z| = {np.linalg.norm(obs.signature):.2f} "
              f"(wrench {np.linalg.norm(obs.signature[:6]):.2f}, joints "
              f"{np.linalg.norm(obs.signature[6:]):.2f}), expected gain "
              f"{plan.expected_gain:.3f}")
        b = state.belief
        wts = np.exp(np.asarray(belief_mod.log_normalize(b.log_w), np.float64))
        order = np.argsort(-wts)[:32]
        poses = np.asarray(b.poses, np.float64)
        rot_t = Rotation.from_quat(true[[4, 5, 6, 3]])
        rows = []
        for i in order:
            rows.append(("hyp", wts[i], poses[i]))
        rng = np.random.default_rng(seed)
        for _ in range(8):
            p = true.copy()
            p[:2] += rng.uniform(-0.0015, 0.0015, 2)
            turn = Rotation.from_rotvec([0, 0, np.radians(rng.uniform(-2, 2))])
            p[3:] = (turn * rot_t).as_quat()[[3, 0, 1, 2]]
            rows.append(("near", 0.0, p))
        kt = np.asarray(se3.pose_apply(jnp.asarray(true, jnp.float32), KNOB[None])).reshape(3)
        for kind, wt, p in rows:
            r = replay(w, cfg, plan.action, p)
            rot = Rotation.from_quat(p[[4, 5, 6, 3]])
            ang = np.degrees((rot * rot_t.inv()).magnitude())
            kw = np.asarray(se3.pose_apply(jnp.asarray(p, jnp.float32), KNOB[None])).reshape(3)
            turn = np.degrees(np.arctan2(kw[1] - p[1], kw[0] - p[0])
                              - np.arctan2(kt[1] - true[1], kt[0] - true[0]))
            turn = (turn + 180) % 360 - 180
            dz = np.linalg.norm(r.signature - obs.signature) if (
                r.stopped and obs.stopped) else np.nan
            ang_w = angle(r.signature[:6], obs.signature[:6])
            ang_f = angle(r.signature[:3], obs.signature[:3])
            print(f"  {kind:4s} w {wt:.3f} err {1e3 * np.linalg.norm(p[:3] - true[:3]):5.1f} mm "
                  f"{ang:6.1f} deg knob {'high' if kw[2] > 0.05 else 'low '} turn {turn:+6.0f}"
                  f" | stop {r.stop_time:2d} {r.reason:12s} |dz| {dz:5.2f}  (wrench "
                  f"{np.linalg.norm(r.signature[:6] - obs.signature[:6]):.2f}, joints "
                  f"{np.linalg.norm(r.signature[6:] - obs.signature[6:]):.2f}) angle wrench "
                  f"{ang_w:5.1f} force {ang_f:5.1f} deg")
        out = pipeline.Outcome.from_execution(obs)
        state = pipe.update(state, plan, out, key=jax.random.PRNGKey(seed))
        sys.stdout.flush()


if __name__ == "__main__":
    for s in sys.argv[1:] or ["0"]:
        main(int(s))
