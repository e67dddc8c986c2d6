"""Add the evaluation objects' convex decompositions to the device's coacd stand-in.

The lent device has no coacd (its library does not fit a call), so ``build_site.sh`` ships a
stand-in that answers only inputs it has a stored decomposition for
(``stopmodel/mjx_gpu/session16/coacd_standin_precomputed.npz``); any other mesh falls back to
its convex hull for physics. Session 22's call 3 ran the notched box and the L bracket that
way: the simulated objects were their hulls (a box without its notch, a filled triangle)
while the belief modelled the true shapes, so those trials measure nothing (``README.md``).

This loads every mesh of ``experiments/eval_objects.py`` through ``nbpe.objects.load_object``
with the real coacd, records each ``run_coacd`` call's input and output under the stand-in's
key, and writes them into the npz beside the entries already there.

    python experiments/results/evaluate/session22/add_coacd_standin.py
"""

import importlib.util
import pathlib
import sys

import coacd
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parents[3]
S16 = ROOT / "experiments" / "results" / "stopmodel" / "mjx_gpu" / "session16"
NPZ = S16 / "coacd_standin_precomputed.npz"
sys.path.insert(0, str(ROOT / "experiments"))
import eval_objects  # noqa: E402

from nbpe import objects  # noqa: E402

spec = importlib.util.spec_from_file_location("standin", S16 / "coacd_standin.py")
standin = importlib.util.module_from_spec(spec)
spec.loader.exec_module(standin)

stored = dict(np.load(NPZ))
real = coacd.run_coacd
added = []


def recording(mesh, **kw):
    out = real(mesh, **kw)
    k = standin._key(mesh.vertices, mesh.indices, kw)
    stored[k + "__n"] = np.array(len(out))
    for i, (v, f) in enumerate(out):
        stored[f"{k}__{i}__v"] = np.asarray(v, np.float64)
        stored[f"{k}__{i}__f"] = np.asarray(f, np.int32)
    added.append((k, len(out)))
    return out


coacd.run_coacd = recording
for name in eval_objects.NAMES:
    args = eval_objects.object_args(name)
    if not str(args["object"]).endswith(".stl"):
        continue
    before = len(added)
    obj = objects.load_object(args["object"], mass=args["mass"], scale=args["scale"])
    note = (f"key {added[-1][0][:12]}, {added[-1][1]} parts" if len(added) > before
            else "convex: no decomposition")
    print(f"{name}: {len(obj.parts)} convex parts ({note})")
np.savez_compressed(NPZ, **stored)
print(f"{NPZ.relative_to(ROOT)}: {sum(k.endswith('__n') for k in stored)} decompositions")
