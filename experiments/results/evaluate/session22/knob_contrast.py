"""Do targets drawn from the mode contrast reach the knob? The knob cylinder (knob hidden), CPU
defaults, the first planning step from the same prior: the belief's weight outside its
heaviest mode, and the best expected gains of the valid candidates when a fraction of the
aimed targets is drawn from ``nbpe.belief.mode_contrast`` (0: the default sampler).

    python experiments/results/evaluate/session22/knob_contrast.py [SETTING] [SEED ...] > LOG

Ran at 459446f (``git show 459446f:nbpe/belief/spread.py`` for ``mode_contrast``); the option
was removed after the evaluation in ``compare_contrast.log`` (it did not help), so this script
needs that commit's library.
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

FRACTIONS = (0.0, 0.25, 0.5, 1.0)

setting = sys.argv[1] if len(sys.argv) > 1 else "knob_hidden"
seeds = [int(s) for s in sys.argv[2:]] or [0]
scene = evaluate.scene_of(setting)
base = episode.auto_config(backend="cpu")
for seed in seeds:
    pipe = pipeline.Pipeline.from_scene(scene, base, seed=seed)
    k_view, k_prior, k_plan, _ = episode.episode_keys(seed)
    state = pipe.observe(pipe.capture(pipe.world.new_data(), key=k_view), key=k_prior)
    w = pipe.world
    sym = w.symmetries[0]
    posterior = belief.occupancy_posterior(state.belief, state.log_odds)
    contrast = belief.mode_contrast(state.belief, state.log_odds, sym)
    _, mode_mass = belief.densest_pose(state.belief, sym, position=0.01, rotation_deg=15.0)
    c = np.asarray(contrast)
    top = np.argsort(c)[::-1][:5]
    centres = np.asarray(w.spec.cell_center(w.spec.unravel(top)))
    print(f"{setting} seed {seed}: weight in the heaviest mode {float(mode_mass):.2f}; contrast "
          f"sum {c.sum():.2f}, top cells at " + "; ".join(
              f"({x * 100:.1f}, {y * 100:.1f}, {z * 100:.1f}) cm {v:.2f}"
              for (x, y, z), v in zip(centres, c[top], strict=True)), flush=True)
    for frac in FRACTIONS:
        t = time.time()
        acfg = dataclasses.replace(pipe.config.action_config(), contrast_fraction=frac)
        cands = actions.sample_candidates(
            w.geom, w.params, key=jax.random.fold_in(k_plan, 0), n=pipe.config.n_candidates,
            posterior=posterior, measured_log_odds=state.log_odds, spec=w.spec, config=acfg,
            contrast=contrast)
        res = pipe.score(state.belief, state.log_odds, cands)
        gain = np.asarray(res.gain)
        valid = np.asarray(res.valid) & np.isfinite(gain)
        best = ", ".join(f"{g:.3f}" for g in np.sort(gain[valid])[::-1][:5])
        print(f"{setting} seed {seed} | contrast fraction {frac} | {int(valid.sum())} valid | "
              f"best 5: {best} | {time.time() - t:.1f} s", flush=True)
