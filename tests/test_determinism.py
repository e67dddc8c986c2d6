"""Determinism across processes: the same seed gives bit-identical candidate actions in two
fresh interpreters (different hash seeds), and a different seed gives different ones.

Within one process ``test_actions.py`` already checks this; a second process also catches
state that does not survive a restart (iteration over hash-ordered sets, process-global RNGs,
compile-cache dependent numerics).
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
# One xdist group with tests/test_actions.py (conftest.py): a file of one test sorts
# last under --dist loadgroup, where its ~16 s subprocess ran alone at the end.
XDIST_GROUP = "actions"

# Candidate actions on the real robot around a mug-sized occupancy blob, for the seeds given
# on the command line; saved to the .npz named first. Small static sizes so it compiles fast.
_SCRIPT = """
import os, pathlib, sys
from nbpe.compile_cache import enable_compile_cache
enable_compile_cache()
import jax
import numpy as np
from nbpe import actions, robot
from nbpe.occupancy import GridSpec

model = robot.load_robot_model(base_pose=(0.0, -0.55, 0.0, 1.0, 0.0, 0.0, 0.0))
geom = robot.RobotGeometry.from_mjmodel(model)
params = robot.SynergyParams.from_mjmodel(model)
spec = GridSpec.from_bounds((-0.12, -0.12, 0.0), (0.12, 0.12, 0.16), 0.02)
c = np.asarray(spec.cell_centers())
r = np.hypot(c[:, 0], c[:, 1])
post = np.where(r < 0.04, 0.9, np.where(r < 0.07, 0.4, 0.02)).astype(np.float32)
measured = np.where((r < 0.04) & (c[:, 1] < -0.02), 2.0, 0.0).astype(np.float32)
config = actions.ActionConfig(n_waypoints=8, ik_iters_first=40, ik_iters=5)
out = {}
for seed in map(int, sys.argv[2:]):
    acts = actions.sample_candidates(geom, params, key=jax.random.key(seed), n=24,
                                     posterior=post, measured_log_odds=measured, spec=spec,
                                     config=config)
    for name in ("primitive", "wrist", "sigma", "q_arm", "valid"):
        out[f"{name}_{seed}"] = np.asarray(getattr(acts, name))
np.savez(sys.argv[1], **out)
"""


def _run(out: pathlib.Path, seeds: tuple[int, ...], hash_seed: str) -> dict[str, np.ndarray]:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONHASHSEED=hash_seed)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    done = subprocess.run([sys.executable, "-c", _SCRIPT, str(out), *map(str, seeds)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    with np.load(out) as f:
        return dict(f)


def test_candidates_identical_across_processes_and_seed_sensitive(tmp_path):
    first = _run(tmp_path / "a.npz", (7, 8), hash_seed="1")
    second = _run(tmp_path / "b.npz", (7,), hash_seed="2")
    names = ("primitive", "wrist", "sigma", "q_arm", "valid")
    for name in names:
        np.testing.assert_array_equal(first[f"{name}_7"], second[f"{name}_7"], err_msg=name)
    assert first["wrist_7"].shape == (24, 8, 7)
    assert np.all(np.isfinite(first["wrist_7"])) and np.any(first["valid_7"])
    # Another seed: other targets, approaches and rolls, hence other wrist paths and joints.
    assert not np.allclose(first["wrist_7"], first["wrist_8"])
    assert not np.allclose(first["q_arm_7"], first["q_arm_8"])
