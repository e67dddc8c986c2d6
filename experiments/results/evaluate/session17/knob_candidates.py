"""Would more candidates find the knob? The knob cylinder (knob hidden), seed 0, CPU defaults:
the first planning step's expected gains with A = 512 (the default) and A = 4096 candidates,
from the same prior (same seed and keys as ``evaluate.py``'s episode).

    python experiments/results/evaluate/session17/knob_candidates.py > knob_candidates.log
"""

import pathlib
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))
import evaluate  # noqa: E402

from nbpe import episode, pipeline  # noqa: E402

scene = evaluate.scene_of("knob_hidden")
for a in (512, 4096):
    t = time.time()
    pipe = pipeline.Pipeline.from_scene(scene, episode.auto_config(backend="cpu", n_candidates=a),
                                        seed=0)
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(0)
    state = pipe.observe(pipe.capture(pipe.world.new_data(), key=k_view), key=k_prior)
    plan = pipe.plan(state, key=jax.random.fold_in(k_plan, 0),
                     choice_key=jax.random.fold_in(k_choose, 0))
    gain = np.asarray(plan.scores.gain)
    valid = np.asarray(plan.candidates.valid) & np.isfinite(gain)
    top = ", ".join(f"{g:.3f}" for g in np.sort(gain[valid])[::-1][:8])
    print(f"A {a}: {plan.n_valid} valid; chosen {plan.primitive}, expected gain "
          f"{float(plan.expected_gain):.3f} nats; the 8 best valid candidates' expected gains "
          f"{top}; {time.time() - t:.1f} s", flush=True)
