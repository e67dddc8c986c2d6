"""The MJX (H100) validation's pairs on this machine's rebuild of the same problem, and the
kinematic stops there (session 13).

The H100 (jax 0.11.2) kept 52 valid candidates of the mug at seed 5, this CPU (jax 0.10.2) 53,
so the recorded pairs index other actions here. If the GPU's actions are this machine's less
one, the recorded fast stops reappear once that action is skipped: this script tries every
skipped action, keeps the one under which the recorded fast stops reproduce best, and, if
they reproduce on nearly every pair, computes the kinematic stops (contact-free motion, the
physics check's option) of the mapped pairs and their agreement with MJX's physics stops.

    python experiments/results/stopmodel/mjx_gpu/align_kinematic.py
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))  # experiments/

from compare_stop_geometry import offsets_table  # noqa: E402
from kinematic_stops import pair_stops  # noqa: E402
from validate_stop_model import build_problem  # noqa: E402

from nbpe import actions, execute  # noqa: E402
from nbpe.io import atomic_write_json  # noqa: E402
from nbpe.scene import Scene  # noqa: E402


def main() -> int:
    rec = json.loads((HERE / "validate_mjx_mug_seed5.json").read_text())
    sizes, det = rec["sizes"], rec["pairs_detail"]
    config = execute.ExecConfig(**{k: v for k, v in rec["config"].items()
                                   if k in execute.ExecConfig.__dataclass_fields__})
    prob = build_problem(Scene(object=sizes["object"]), config,
                         n_hypotheses=sizes["hypotheses"], n_candidates=sizes["candidates"],
                         n_waypoints=sizes["waypoints"], xy_noise=0.005, seed=5,
                         finger_touch=True, margin=float(rec["sphere_margin"]))
    pairs = np.asarray(det["pairs"])
    fast = np.asarray(det["fast_stop"])
    a_here = prob.fast_stop.shape[0]
    print(f"actions: recorded {sizes['actions']}, here {a_here}", flush=True)
    best = (-1, None, None)
    for skip in range(a_here):
        index = np.delete(np.arange(a_here), skip)[:sizes["actions"]]
        mapped = np.stack([index[pairs[:, 0]], pairs[:, 1]], axis=1)
        same = int((prob.fast_stop[mapped[:, 0], mapped[:, 1]] == fast).sum())
        if same > best[0]:
            best = (same, skip, mapped)
    same, skip, mapped = best
    print(f"skipping action {skip}: recorded fast stops reproduced in {same}/{len(pairs)}")
    out = dict(skipped_action=skip, fast_reproduced=same, pairs=len(pairs))
    if same >= 0.95 * len(pairs):
        t_n = sizes["waypoints"]
        physics = np.asarray(det["physics_stop"])
        primitive = np.asarray(det["primitive"])
        kin = pair_stops(prob, mapped, "contact_free")
        out["kinematic_contact_free_vs_mjx"] = offsets_table(physics, kin, primitive, t_n)
        out["kinematic_contact_free_vs_mjx_first_contact"] = offsets_table(
            np.asarray(det["first_contact"]), kin, primitive, t_n)
        out["recorded_fast_vs_mjx"] = offsets_table(physics, fast, primitive, t_n)
        for name in ("kinematic_contact_free_vs_mjx", "kinematic_contact_free_vs_mjx_first_contact",
                     "recorded_fast_vs_mjx"):
            tab = out[name]
            print(f"{name:<46}" + "  ".join(
                f"{k} {tab[k]['agree_1']:.3f}/{tab[k]['agree_2']:.3f}"
                for k in ("all", *actions.PRIMITIVES)), flush=True)
    atomic_write_json(HERE / "align_kinematic.json", out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
