"""Touches aimed by hand at the knob cylinder's knob, against the sampler's best (0.345, 0.217,
0.197 nats on seeds 0-2, ``knob_contrast.log``): the first planning step from the same prior
(knob hidden, CPU defaults, 2-core VM), the scorer's expected gains of

1. straight paths whose tool point passes within 8 mm of the true knob or of its place with the
   cylinder upside down (4 cm instead of 6 cm high), every primitive, approaches down to 0.05
   rad above the horizontal;
2. the same targets swept tangentially (horizontal paths perpendicular to the radius through the
   target, the tool point or a hand sphere carried through it, on the radius and 1 cm further
   out);
3. grasps, springs and pokes centred on the cylinder's axis from above (5-10 cm high) and
   grasps from the side (3-8 cm high).

It also prints the prior's weight by the knob's height (the right way up: above 5 cm) and its
turn about the axis from the truth, in 30 deg bins.

    python experiments/results/evaluate/session22/knob_touch_probes.py [SEED] > LOG
"""

import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))
import evaluate  # noqa: E402

from nbpe import actions, episode, pipeline, se3  # noqa: E402

KNOB = jnp.array([0.041, 0.0, 0.06])  # the knob's centre in the object frame (eval_objects.py)
N = 512


def report(name, pipe, state, cands, prim):
    res = pipe.score(state.belief, state.log_odds, cands)
    g = np.asarray(res.gain)
    v = np.asarray(res.valid) & np.isfinite(g)
    print(f"{name}: {int(v.sum())} of {N} valid, best {np.round(np.sort(g[v])[::-1][:6], 3)}")
    for i, p in enumerate(actions.PRIMITIVES):
        m = v & (np.asarray(prim) == i)
        if m.any():
            print(f"  {p}: {int(m.sum())} valid, best {np.round(np.sort(g[m])[::-1][:4], 3)}")


def main(seed: int) -> None:
    scene = evaluate.scene_of("knob_hidden")
    pipe = pipeline.Pipeline.from_scene(scene, episode.auto_config(backend="cpu"), seed=seed)
    k_view, k_prior, _, _ = episode.episode_keys(seed)
    state = pipe.observe(pipe.capture(pipe.world.new_data(), key=k_view), key=k_prior)
    w, b = pipe.world, state.belief
    acfg = pipe.config.action_config()
    true = np.asarray(scene.object_pose, np.float64)
    wts = np.exp(np.asarray(b.log_w))
    kw = np.asarray(se3.pose_apply(b.poses, KNOB[None]))[:, 0]
    kt = np.asarray(se3.pose_apply(jnp.asarray(true, jnp.float32), KNOB[None])).reshape(3)
    high = kw[:, 2] > 0.05
    print(f"seed {seed}: true knob at {np.round(kt * 100, 1)} cm; prior weight with the knob "
          f"high (right way up) {wts[high].sum():.2f}, low {wts[~high].sum():.2f}")
    turn = np.degrees(np.arctan2(kw[:, 1] - true[1], kw[:, 0] - true[0]))
    turn -= np.degrees(np.arctan2(kt[1] - true[1], kt[0] - true[0]))
    turn = (turn + 180.0) % 360.0 - 180.0
    bins = {}
    for t, h, x in zip(turn, high, wts, strict=True):
        k = (int(np.floor(t / 30.0)) * 30, "high" if h else "low")
        bins[k] = bins.get(k, 0.0) + float(x)
    print("  weight by (knob turn from the truth, 30 deg bins; height): " + ", ".join(
        f"{a:+d} {h} {v:.2f}" for (a, h), v in sorted(bins.items()) if v >= 0.01))

    # 1. Straight paths at the knob or its upside-down place.
    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    prim = jnp.arange(N) % 3
    flip = kt.copy()
    flip[2] = true[2] + 0.04
    jitter = np.asarray(jax.random.uniform(keys[0], (N, 3), minval=-0.008, maxval=0.008))
    target = np.where((np.arange(N) % 2 == 0)[:, None], kt, flip) + jitter
    approach = actions._sample_approach(keys[1], N, 0.05)
    roll = jax.random.uniform(keys[2], (N,), minval=-np.pi, maxval=np.pi)
    cands = actions.build_actions(w.geom, w.params, prim, jnp.asarray(target, jnp.float32),
                                  approach, roll, config=acfg,
                                  measured_log_odds=state.log_odds, spec=w.spec)
    report("straight at the knob / its flipped place", pipe, state, cands, prim)

    # 2. The same targets swept tangentially.
    tools, local = actions._hand_points(w.geom, w.params, grasp_depth=acfg.grasp_depth)
    radial = target[:, :2] - true[:2]
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    sign = np.where(np.asarray(jax.random.uniform(keys[3], (N,))) < 0.5, -1.0, 1.0)
    elev = np.asarray(jax.random.uniform(keys[4], (N,), minval=0.0, maxval=0.1))
    tangent = np.stack([-radial[:, 1], radial[:, 0]], 1) * (sign * np.cos(elev))[:, None]
    sweep = np.concatenate([tangent, -np.sin(elev)[:, None]], 1).astype(np.float32)
    hand = np.flatnonzero(np.asarray(w.geom.in_hand))
    pick = hand[np.asarray(jax.random.randint(keys[5], (N,), 0, len(hand)))]
    use_sphere = np.asarray(jax.random.uniform(keys[6], (N,))) < 0.5
    p_np = np.asarray(prim)
    aim = np.where(use_sphere[:, None], np.asarray(local)[p_np, pick], np.asarray(tools)[p_np])
    for out in (0.0, 0.01):
        tg = target.copy()
        tg[:, :2] += radial * out
        cands = actions._build(w.geom, w.params, prim, jnp.asarray(aim, jnp.float32),
                               jnp.asarray(tg, jnp.float32), jnp.asarray(sweep), roll,
                               state.log_odds, config=actions._path_config(acfg), spec=w.spec)
        report(f"tangential sweeps, {out * 100:g} cm out", pipe, state, cands, prim)

    # 3. Centred on the axis: from above (within 0.3 rad of the vertical) or the side.
    keys = jax.random.split(jax.random.PRNGKey(5), 6)
    for name, pid, z_lo, z_hi, side in (("grasp from above", 1, 0.05, 0.10, False),
                                         ("grasp from the side", 1, 0.03, 0.08, True),
                                         ("spring from above", 0, 0.05, 0.10, False),
                                         ("poke from above", 2, 0.05, 0.10, False)):
        prim = jnp.full((N,), pid)
        xy = true[:2] + np.asarray(jax.random.uniform(keys[0], (N, 2), minval=-0.01,
                                                      maxval=0.01))
        z = np.asarray(jax.random.uniform(keys[1], (N,), minval=z_lo, maxval=z_hi))
        tg = np.concatenate([xy, z[:, None]], 1).astype(np.float32)
        lo, hi = (0.0, 0.3) if side else (np.pi / 2 - 0.3, np.pi / 2)
        el = np.asarray(jax.random.uniform(keys[2], (N,), minval=lo, maxval=hi))
        az = np.asarray(jax.random.uniform(keys[3], (N,), minval=-np.pi, maxval=np.pi))
        ap = -np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
        roll = jax.random.uniform(keys[4], (N,), minval=-np.pi, maxval=np.pi)
        cands = actions.build_actions(w.geom, w.params, prim, jnp.asarray(tg),
                                      jnp.asarray(ap, jnp.float32), roll, config=acfg,
                                      measured_log_odds=state.log_odds, spec=w.spec)
        report(name, pipe, state, cands, prim)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
