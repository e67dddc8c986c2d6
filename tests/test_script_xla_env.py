"""The MJX experiment scripts start in a GPU machine's environment.

jaxlib 0.11 rejects CPU-only flags in ``XLA_FLAGS`` at backend start on a GPU machine, so the
validation and calibration scripts must not put any there: the CPU-only compile options travel
per compile (``nbpe.execute.make_mjx_rollout``). Each script is imported in a fresh interpreter
with ``JAX_PLATFORMS`` unset and ``XLA_FLAGS`` either unset or holding a GPU flag, then JAX's
backend is started.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

_PROBE = """
import json, os, sys
sys.path.insert(0, {exp!r})
import importlib
importlib.import_module({module!r})
import jax
import jax.numpy as jnp
value = float(jax.jit(lambda x: x * 2.0)(jnp.float32(1.5)))
print(json.dumps(dict(xla_flags=os.environ.get("XLA_FLAGS"), value=value,
                      backend=jax.default_backend())))
"""


@pytest.mark.parametrize("module", ["validate_stop_model", "calibrate_thresholds"])
@pytest.mark.parametrize("xla_flags", [None, "--xla_gpu_autotune_level=0"])
def test_script_leaves_xla_flags_alone(module: str, xla_flags: str | None) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_PLATFORMS", "XLA_FLAGS")}
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    code = _PROBE.format(exp=str(ROOT / "experiments"), module=module)
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    res = json.loads(done.stdout.strip().splitlines()[-1])
    assert res["xla_flags"] == xla_flags  # nothing added, nothing removed
    assert res["value"] == 3.0
