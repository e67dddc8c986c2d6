"""The knob cylinder's earlier trials scored against its true symmetries (the identity only).

Until c8a36da, ``nbpe.objects.symmetries`` gave the knob cylinder a flip about the knob's axis
and turns of +-45 deg about the vertical (the knob is 3 % of its surface, and the mean-distance
test passed them), so its pose errors were taken modulo them. A trial log keeps each step's
reported estimate and the true pose; the final reported pose is the last estimate turned by
the turn search (at most 12 deg) and settled on the table. So a seed counted solved stays
solved when the last estimate's error without symmetries is within 15 deg of the reported
(symmetric) error, and fails where a false symmetry hid a flip (180 deg) or a 45 deg turn.

    python experiments/results/evaluate/session20/rescore_knob.py TRIALS.jsonl [...]
"""

import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))
import evaluate  # noqa: E402

from nbpe import objects, se3  # noqa: E402

symmetry = objects.symmetries(evaluate.scene_of("knob_hidden").load_object())
if not symmetry.is_trivial:
    raise SystemExit(f"the knob cylinder has {symmetry.order} symmetries here; run at c8a36da "
                     "or later")
for path in sys.argv[1:]:
    recs = [json.loads(line) for line in open(path)]
    solved = kept = flipped = 0
    for r in recs:
        est = np.asarray(r["estimates"][-1], np.float32)
        _, rot = se3.pose_error_sym(np.asarray(r["true_pose"], np.float32), est, symmetry)
        rot = float(np.degrees(rot))
        ok = bool(r["success_tight"]) and abs(rot - r["rotation_error_deg_final"]) < 15.0
        solved += int(r["success_tight"])
        kept += int(ok)
        flipped += int(rot > 150.0)
        print(f"seed {r['params']['seed']}: reported {r['rotation_error_deg_final']:.1f} deg "
              f"(solved {bool(r['success_tight'])}), last estimate without symmetries "
              f"{rot:.1f} deg -> solved {ok}")
    print(f"{path}: within 5 mm / 5 deg as reported {solved}/{len(recs)}, without the false "
          f"symmetries {kept}/{len(recs)}; last estimate upside down (> 150 deg) in "
          f"{flipped}/{len(recs)}")
