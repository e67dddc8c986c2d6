"""The loop on a model that is not the object: the L bracket simulated as its convex hull (the
physics a failed convex decomposition falls back to) while the belief models the L, as call 3
ran it by accident (``own3/WARNING_convex_hull_physics.txt``), here on purpose with the view-fit
guard (``EpisodeConfig.view_fit``, on by default since this session).

    python experiments/results/evaluate/session22/hull_mismatch.py OUT FIRST N [--hull]

runs ``evaluate.py --setting l_bracket`` for seeds FIRST..FIRST+N-1 into OUT; with ``--hull``
``nbpe.objects._convex_parts`` returns the mesh's convex hull (before anything is loaded).
"""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3]))

from nbpe import objects  # noqa: E402

if "--hull" in sys.argv:
    objects._convex_parts = lambda mesh, where: (mesh.convex_hull,)

import evaluate  # noqa: E402

out, first, n = sys.argv[1], sys.argv[2], sys.argv[3]
sys.exit(evaluate.main(["--setting", "l_bracket", "--first-seed", first, "--seeds", n,
                        "--out", out, "--no-progress", "--no-figures"]))
