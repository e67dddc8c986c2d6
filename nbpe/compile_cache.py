"""The persistent XLA compilation cache, shared safely by concurrent processes.

``nbpe run``, the sweep scripts and the test suite's workers keep compiled programs in one
folder (``NBPE_JAX_CACHE``, default ``~/.cache/nbpe-jax``), so a second run or a resumed sweep
skips most compilation. Several processes may share that folder (``eval_pool.py --workers``,
``pytest -n``): JAX's file cache writes an entry with a plain ``write_bytes`` and takes its
file lock only when the cache has a size limit, so without one a process could read an entry
another was still writing and abort in deserialising it (seen twice on the test suite, in
``sample_candidates``' program). :func:`enable_compile_cache` therefore sets a limit
(``max_bytes``), under which every read and write holds the folder's lock (``filelock``).
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import sys

ENV_VAR = "NBPE_JAX_CACHE"
OFF = "off"
"""``NBPE_JAX_CACHE=off``: no persistent cache (an ephemeral CI runner gains little from one)."""
MAX_BYTES = 16 << 30
"""Default size limit of the cache folder (bytes): the least recently used entries go first."""


def cache_dir() -> pathlib.Path | None:
    """The cache folder: ``$NBPE_JAX_CACHE``, else ``~/.cache/nbpe-jax``; ``None`` where
    ``NBPE_JAX_CACHE=off``."""
    value = os.environ.get(ENV_VAR)
    if value is not None and value.strip().lower() == OFF:
        return None
    return pathlib.Path(value or pathlib.Path.home() / ".cache" / "nbpe-jax")


def _locking() -> bool:
    return importlib.util.find_spec("filelock") is not None


def enable_compile_cache(path: str | os.PathLike | None = None, *, min_compile_secs: float = 0.5,
                         max_bytes: int = MAX_BYTES) -> pathlib.Path | None:
    """Use the persistent compilation cache in ``path`` (default :func:`cache_dir`) for
    programs that take at least ``min_compile_secs`` (s) to compile, the folder kept under
    ``max_bytes`` (> 0), which makes JAX lock the folder for every read and write (without
    ``filelock`` installed the cache runs unlocked, with a warning). Returns the folder, or
    ``None`` where the cache is off (``path=None`` with ``NBPE_JAX_CACHE=off``) or JAX
    refused it (an unusable cache only costs speed: a message on stderr)."""
    import jax

    if max_bytes <= 0:
        raise ValueError(f"max_bytes must be positive (got {max_bytes}): 0 disables JAX's cache "
                         "and -1 turns its lock off")
    folder = pathlib.Path(path) if path is not None else cache_dir()
    if folder is None:
        return None
    try:
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_secs))
        if _locking():
            jax.config.update("jax_compilation_cache_max_size", int(max_bytes))
        else:
            print("nbpe: warning: the compilation cache runs without a lock (install filelock); "
                  "processes sharing it may read an entry half written", file=sys.stderr)
    except Exception as e:  # noqa: BLE001 - an unusable cache only costs speed
        print(f"nbpe: compilation cache disabled ({e})", file=sys.stderr)
        return None
    return folder


def compile_cache_environ(path: str | os.PathLike | None = None, *,
                          min_compile_secs: float = 0.5,
                          max_bytes: int = MAX_BYTES) -> dict[str, str]:
    """The environment variables that give a child process (a script that never calls
    :func:`enable_compile_cache`) the same cache: JAX reads its options from them at start
    (just ``NBPE_JAX_CACHE=off`` where the cache is off)."""
    folder = pathlib.Path(path) if path is not None else cache_dir()
    if folder is None:
        return {ENV_VAR: OFF}
    folder = str(folder)
    env = {ENV_VAR: folder, "JAX_COMPILATION_CACHE_DIR": folder,
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": str(float(min_compile_secs))}
    if _locking():
        env["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(int(max_bytes))
    return env
