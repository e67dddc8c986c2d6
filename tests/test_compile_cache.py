"""The shared compilation cache: its folder, its lock, and the environment a child inherits."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

from nbpe import compile_cache

_CHILD = """
import pathlib, sys
from nbpe.compile_cache import enable_compile_cache
folder = enable_compile_cache(sys.argv[1], min_compile_secs=0.0)
import jax, jax.numpy as jnp
jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)(jnp.arange(5.0)).block_until_ready()
print(jax.config.jax_compilation_cache_max_size, folder)
"""


def _child_env() -> dict[str, str]:
    return dict(os.environ, JAX_PLATFORMS="cpu")


def test_enabled_cache_writes_entries_under_its_lock(tmp_path: pathlib.Path) -> None:
    """A fresh process writes its program to the folder and JAX took the folder's file lock
    (it makes ``.lockfile`` only when the cache has a size limit, i.e. locks reads and
    writes)."""
    folder = tmp_path / "cache"
    done = subprocess.run([sys.executable, "-c", _CHILD, str(folder)], env=_child_env(),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    size, printed = done.stdout.split()
    assert int(size) == compile_cache.MAX_BYTES and pathlib.Path(printed) == folder
    entries = [p for p in folder.iterdir() if p.name.endswith("-cache")]
    assert entries, sorted(p.name for p in folder.iterdir())
    assert (folder / ".lockfile").exists()


def test_environ_gives_a_child_the_same_cache(tmp_path: pathlib.Path) -> None:
    folder = tmp_path / "shared"
    env = dict(_child_env(), **compile_cache.compile_cache_environ(folder, min_compile_secs=0.25))
    probe = ("import jax; c = jax.config; print(c.jax_compilation_cache_dir, "
             "c.jax_persistent_cache_min_compile_time_secs, c.jax_compilation_cache_max_size)")
    done = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    path, secs, size = done.stdout.split()
    assert pathlib.Path(path) == folder and float(secs) == 0.25
    assert int(size) == compile_cache.MAX_BYTES


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path: pathlib.Path) -> None:
    monkeypatch.setenv(compile_cache.ENV_VAR, str(tmp_path))
    assert compile_cache.cache_dir() == tmp_path
    monkeypatch.delenv(compile_cache.ENV_VAR)
    assert compile_cache.cache_dir() == pathlib.Path.home() / ".cache" / "nbpe-jax"


def test_off_turns_the_cache_off(monkeypatch, tmp_path: pathlib.Path) -> None:
    """``NBPE_JAX_CACHE=off``: nothing configured, and a child is told the same."""
    monkeypatch.setenv(compile_cache.ENV_VAR, "OFF")
    assert compile_cache.cache_dir() is None
    assert compile_cache.enable_compile_cache() is None
    assert compile_cache.compile_cache_environ() == {compile_cache.ENV_VAR: "off"}
    probe = ("from nbpe.compile_cache import enable_compile_cache; import jax; "
             "print(enable_compile_cache(), jax.config.jax_compilation_cache_dir)")
    env = dict(_child_env(), **compile_cache.compile_cache_environ())
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    done = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["None", "None"]


@pytest.mark.parametrize("size", [0, -1])
def test_a_size_that_turns_the_lock_off_is_refused(size: int) -> None:
    with pytest.raises(ValueError, match="max_bytes"):
        compile_cache.enable_compile_cache("/nonexistent", max_bytes=size)
