"""How well the model explains the view at the prior's estimate (``nbpe.view_fit``), for correct
models and for the L bracket simulated as its convex hull: the numbers behind
``ViewFitCheck.max_far_fraction``. CPU defaults, one seed per setting, the view and prior of
``nbpe run``; the estimate is the heaviest hypothesis, as a stop rule's snapshot would report.

    python experiments/results/evaluate/session22/view_fit_probe.py [SETTING:SEED[:hull] ...]

writes one line per case (default: ``CASES``, ``view_fit_probe.log``; the cases named in
``view_fit_probe_more.log`` were run by name).
"""

import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))
import evaluate  # noqa: E402

from nbpe import episode, objects, pipeline, se3, view_fit  # noqa: E402

CASES = (("default", False, 0), ("knob_hidden", False, 0), ("d_puck_hidden", False, 1),
         ("thin_plate", False, 0), ("drill_hidden", False, 0), ("l_bracket", False, 0),
         ("notched_box_hidden", True, 0), ("l_bracket", True, 0))


def main() -> None:
    real = objects._convex_parts
    named = [(a.split(":")[0], a.endswith(":hull"), int(a.split(":")[1])) for a in sys.argv[1:]]
    for setting, hull, seed in named or CASES:
        objects._convex_parts = (lambda mesh, where: (mesh.convex_hull,)) if hull else real
        objects._load_file.cache_clear()  # the hull and the mesh cases load the same file
        scene = evaluate.scene_of(setting)
        pipe = pipeline.Pipeline.from_scene(scene, episode.auto_config(backend="cpu"), seed=seed)
        w = pipe.world
        k_view, k_prior, _, _ = episode.episode_keys(seed)
        view = pipe.capture(w.new_data(), key=k_view)
        state = pipe.observe(view, key=k_prior)
        sym = w.symmetries[0]
        est = episode.estimate(state.belief, sym, "best")
        pts = np.asarray(view.points)[np.asarray(view.valid)]
        truth = np.asarray(scene.object_pose, np.float64)
        pe, re = se3.pose_error_sym(truth, est, sym)
        at_est = view_fit.measure_view_fit(pts, est, w.shapes[0], sym.center)
        at_truth = view_fit.measure_view_fit(pts, truth, w.shapes[0], sym.center)
        print(f"{setting} seed {seed}, physics {'the convex hull' if hull else 'the mesh'}: "
              f"estimate {1e3 * float(pe):.1f} mm / {np.degrees(float(re)):.1f} deg off; at it "
              f"{at_est.summary()}, explained {at_est.explained}; at the truth "
              f"{100 * at_truth.far_fraction:.1f} %", flush=True)
    objects._convex_parts = real


if __name__ == "__main__":
    main()
