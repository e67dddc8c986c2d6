"""Run a test file as a script in a subprocess with N forced host CPU devices.

The device count must be fixed before JAX starts, and the pytest process has already imported
JAX, so sharding tests run their comparison in a fresh interpreter.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys


def run_with_devices(script: str | os.PathLike, n_devices: int, *, timeout: float
                     ) -> subprocess.CompletedProcess:
    """``python script`` on the CPU backend with ``n_devices`` host devices; the repository
    root on ``PYTHONPATH``. Returns the finished process (stdout and stderr captured)."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        f" --xla_force_host_platform_device_count={n_devices}").strip()
    env["JAX_PLATFORMS"] = "cpu"
    root = pathlib.Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    return subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                          text=True, timeout=timeout)


def use_test_cache() -> None:
    """The persistent compilation cache of tests/conftest.py, for the subprocess."""
    from nbpe.compile_cache import enable_compile_cache

    enable_compile_cache()
