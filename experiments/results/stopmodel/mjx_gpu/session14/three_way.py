"""MJX, the C engine, the kinematic stop and the fast model on the same 4,096 pairs (mug,
seed 7, session 14): agreement within +-1 waypoint (or neither stops) per primitive, each
pair of the four. The C engine's stops are MJX's where the cross-check recorded no mismatch.

    python experiments/results/stopmodel/mjx_gpu/session14/three_way.py
"""
import json
import pathlib

import numpy as np

HERE = pathlib.Path(__file__).parent
v = json.loads((HERE / "validate_mjx_mug_seed7.json").read_text())
k = json.loads((HERE / "kinematic_mug_seed7.json").read_text())
det = v["pairs_detail"]
t_n = v["sizes"]["waypoints"]
pairs = np.asarray(det["pairs"])
mjx = np.asarray(det["physics_stop"])
c = mjx.copy()
index = {(int(a), int(h)): i for i, (a, h) in enumerate(pairs)}
for m in v["c_engine_cross_check"]["mismatches"]:
    c[index[(m["action"], m["hypothesis"])]] = m["c_stop"]
stops = {"MJX": mjx, "C": c, "kinematic": np.asarray(k["kinematic_stop"]["contact_free"]),
         "fast": np.asarray(det["fast_stop"])}
prim = np.asarray(det["primitive"])


def agree(x, y, sel):
    both = (x < t_n) & (y < t_n)
    ok = np.where(both, np.abs(x - y) <= 1, (x >= t_n) == (y >= t_n))
    return float(ok[sel].mean())


names = list(stops)
print(f"{len(pairs)} pairs, {len(np.unique(pairs[:, 0]))} actions; agreement within +-1 waypoint")
print("pair                    all    spring grasp  poke")
out = {}
for i, a in enumerate(names):
    for b in names[i + 1:]:
        row = [agree(stops[a], stops[b], np.ones(len(pairs), bool))]
        row += [agree(stops[a], stops[b], prim == p) for p in range(3)]  # spring, grasp, poke
        out[f"{a} vs {b}"] = row
        print(f"{a + ' vs ' + b:<22}" + "  ".join(f"{x:.3f}" for x in row))
(HERE / "three_way.json").write_text(json.dumps(out, indent=1))
