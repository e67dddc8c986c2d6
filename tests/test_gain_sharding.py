"""The scorer sharded over 4 (forced host) CPU devices gives the same results as on one device.

The device count must be fixed before JAX starts, and the pytest process has already imported
JAX, so the comparison runs in a subprocess: this file, executed as a script.
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _forced_devices import run_with_devices, use_test_cache  # noqa: E402

# One xdist group with tests/test_gain.py (conftest.py): a file of one test sorts
# last under --dist loadgroup, where its ~5 s subprocess ran alone at the end.
XDIST_GROUP = "gain"

N_DEVICES = 4


def test_sharded_equals_unsharded():
    proc = run_with_devices(__file__, N_DEVICES, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "sharded == unsharded" in proc.stdout


def _main() -> None:
    import dataclasses

    import jax
    import numpy as np

    use_test_cache()
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    from test_gain import Q_WEIGHTS, SPEC, _sweep_fn, config_for, make_problem

    from nbpe import gain as gm

    devices = jax.devices()
    assert len(devices) == N_DEVICES, devices
    # Chunks of 2 (vmapped) and A = 7: padded to a multiple of chunk * devices = 8.
    config = config_for("free_space_and_contact", chunk_size=2)
    belief, log_odds, actions, _ = make_problem(21, A=7)
    one = gm.make_scorer(SPEC, config, sweep_fn=_sweep_fn, sweep_args=(), q_weights=Q_WEIGHTS[:3])
    many = gm.make_scorer(SPEC, config, sweep_fn=_sweep_fn, sweep_args=(), q_weights=Q_WEIGHTS[:3],
                          devices=devices)
    a, b = one(belief, log_odds, actions), many(belief, log_odds, actions)
    assert len(b.gain.sharding.device_set) == N_DEVICES, b.gain.sharding
    assert float(np.max(np.asarray(a.gain))) > 0  # a non-trivial problem
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=field.name)
    print("sharded == unsharded")


if __name__ == "__main__":
    _main()
