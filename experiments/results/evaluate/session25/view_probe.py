"""The numbers behind session 25's view free space (README, session 25), from the library's own
``nbpe.belief.view_space``:

1. the true pose's model points in front of the view, per object and seed, with each bin taking
   the least range within 1 bin and within 2 (the default);
2. the knob cylinder's prior (seed 3) before and after the reweighting: the weight upright,
   with the knob within 60 deg of the truth's direction and turned towards the camera.

    python experiments/results/evaluate/session25/view_probe.py > view_probe.log
"""

import dataclasses
import pathlib
import sys

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))
import evaluate as ev  # noqa: E402

from nbpe import belief, episode, pipeline  # noqa: E402

SETTINGS = ("default", "knob_hidden", "bottle_hidden", "box_hidden", "bowl_hidden",
            "drill_hidden", "tall_bottle", "thin_plate", "d_puck_hidden", "mug_visible",
            "notched_box_hidden", "l_bracket")


def _pipe(setting: str, seed: int, view_free_space=None):
    args = ev._parse(["--setting", setting])
    cfg = dataclasses.replace(ev.config_of(ev.sizes_of(args), args.entropy_threshold),
                              view_free_space=view_free_space)
    pipe = pipeline.Pipeline.from_scene(ev.scene_of(setting), cfg, seed=seed)
    data = pipe.world.new_data()
    view = pipe.capture(data, key=episode.episode_keys(seed)[0])
    return pipe, data, view


def truth_in_front(seeds: int = 6) -> None:
    print("| object | points of the truth in front, spread 1 bin, seeds 0-5 | spread 2 bins |")
    print("|---|---|---|")
    for setting in SETTINGS:
        counts = {1: [], 2: []}
        for seed in range(seeds):
            pipe, data, view = _pipe(setting, seed)
            truth = jnp.asarray(episode._object_pose(pipe.world.model, data)[None], jnp.float32)
            for spread in counts:
                cfg = belief.ViewFreeSpace(spread=spread)
                image = belief.range_image(view, truth[0, :3], cfg)
                counts[spread].append(int(belief.points_in_front(
                    image, truth, pipe.world.surfaces[0].points, cfg)[0]))
        print(f"| {setting} | {counts[1]} | {counts[2]} |")


def knob_prior(seed: int = 3) -> None:
    pipe, data, view = _pipe("knob_hidden", seed, view_free_space=belief.ViewFreeSpace())
    log_odds, _ = pipe.integrate(view)
    stages = pipe.prior_stages(view, log_odds, key=episode.episode_keys(seed)[1])
    off = pipeline.Pipeline(dataclasses.replace(pipe.world, config=dataclasses.replace(
        pipe.config, view_free_space=None))).prior_stages(view, log_odds,
                                                          key=episode.episode_keys(seed)[1])
    print(f"\nknob cylinder, seed {seed}, the prior's weight (the truth: upright, knob at 0 deg):")
    print("| | upright | knob within 60 deg of the truth's direction | knob turned to the camera "
          "(over 120 deg) |")
    print("|---|---|---|---|")
    for name, b in (("grid's free space alone", off.reweighted),
                    ("and the view's at its pixels", stages.reweighted)):
        lw = np.asarray(b.log_w, np.float64)
        w = np.where(np.isfinite(lw), np.exp(lw - np.nanmax(np.where(np.isfinite(lw), lw,
                                                                     -np.inf))), 0.0)
        w /= w.sum()
        rot = Rotation.from_quat(np.asarray(b.poses)[:, [4, 5, 6, 3]])
        up = rot.apply([0.0, 0.0, 1.0])[:, 2]
        knob = rot.apply([1.0, 0.0, 0.0])
        yaw = np.degrees(np.arctan2(knob[:, 1], knob[:, 0]))
        print(f"| {name} | {w[up > 0.9].sum():.2f} | {w[np.abs(yaw) < 60].sum():.2f} | "
              f"{w[np.abs(yaw) > 120].sum():.2f} |")


if __name__ == "__main__":
    truth_in_front()
    knob_prior()
