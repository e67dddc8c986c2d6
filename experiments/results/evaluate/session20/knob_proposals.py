"""Would more sweep draws, or flatter approaches, find the knob? The knob cylinder (knob
hidden), CPU defaults, the first planning step's expected gains of the valid candidates from
the same prior under several ``ActionConfig`` proposals (the default first).

    python experiments/results/evaluate/session20/knob_proposals.py [SETTING] [SEED ...] > LOG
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

PROPOSALS = {  # name: ActionConfig fields over the default's
    "default (K 8, N 4)": {},
    "K 32, N 4": dict(sweep_directions=32),
    "K 8, N 4, min elevation 0.05": dict(min_elevation=0.05),
    "K 32, N 4, min elevation 0.05": dict(sweep_directions=32, min_elevation=0.05),
    "K 8, N 4, aim fraction 1": dict(aim_fraction=1.0),
}

setting = sys.argv[1] if len(sys.argv) > 1 else "knob_hidden"
seeds = [int(s) for s in sys.argv[2:]] or [0]
scene = evaluate.scene_of(setting)
base = episode.auto_config(backend="cpu")
for seed in seeds:
    pipe = pipeline.Pipeline.from_scene(scene, base, seed=seed)
    k_view, k_prior, k_plan, _ = episode.episode_keys(seed)
    state = pipe.observe(pipe.capture(pipe.world.new_data(), key=k_view), key=k_prior)
    w = pipe.world
    posterior = belief.occupancy_posterior(state.belief, state.log_odds)
    for name, fields in PROPOSALS.items():
        t = time.time()
        acfg = dataclasses.replace(pipe.config.action_config(), **fields)
        cands = actions.sample_candidates(
            w.geom, w.params, key=jax.random.fold_in(k_plan, 0), n=pipe.config.n_candidates,
            posterior=posterior, measured_log_odds=state.log_odds, spec=w.spec, config=acfg)
        res = pipe.score(state.belief, state.log_odds, cands)
        gain = np.asarray(res.gain)
        valid = np.asarray(res.valid) & np.isfinite(gain)
        top = ", ".join(f"{g:.3f}" for g in np.sort(gain[valid])[::-1][:5])
        print(f"{setting} seed {seed} | {name} | {int(valid.sum())} valid | best 5: {top} | "
              f"{time.time() - t:.1f} s", flush=True)
