"""Shared test setup: CPU JAX; a persistent compilation cache only where NBPE_JAX_CACHE is set."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# The suite's programs run at tiny sizes, so compiling them is most of its time: XLA's backend
# optimisations off (jax's own switch, not an XLA_FLAGS entry; ``=0`` turns them back on) cut
# the suite's summed test time 1855 -> 1353 s on the 2-core VM (session 19), while the few
# tests that run long got up to 1.4x slower. Set in the environment, so the scripts and CLI
# runs a test starts in a subprocess compile the same way.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")


def _legacy_cpu_emitters() -> None:
    """XLA's CPU code generation without its fusion emitters, for the suite on jaxlib 0.10.

    A tiny ``nbpe run`` compiled its 291 programs in 17.1 s instead of 34.9 s with them off
    (65.1 against 35.5 s with the optimisations on), its results equal to 1e-5; but at the CPU
    defaults a planning step then ran 11.2 s against 7.3 s, so ``nbpe run`` keeps XLA's default
    and only the compile-bound suite switches. An ``XLA_FLAGS`` entry (it must be there before
    the backend starts, for the suite's processes and the ones it starts), so only where the
    tests run on the CPU and on the jaxlib it was measured on: a later jaxlib may not know the
    flag, and an unknown ``XLA_FLAGS`` entry aborts the process (jaxlib 0.11 does so on a GPU
    machine). ``XLA_FLAGS`` naming the flag already is left as it is."""
    from importlib import metadata

    if os.environ.get("JAX_PLATFORMS") != "cpu":
        return
    try:
        major_minor = tuple(int(x) for x in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if major_minor == (0, 10) and "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_use_fusion_emitters=false".strip()


_legacy_cpu_emitters()

from nbpe.compile_cache import compile_cache_environ, enable_compile_cache  # noqa: E402

# No persistent compilation cache unless NBPE_JAX_CACHE names a folder: on this suite jaxlib
# 0.10.2 aborted a pytest-xdist worker three times while serialising sample_candidates'
# compiled program for the cache (jax's compilation_cache.put_executable_and_time), and a CI
# runner starts with an empty cache anyway. A folder given is shared by every worker and by
# the processes and CLI runs a test starts (the environment carries it), locked for every
# read and write (nbpe.compile_cache).
os.environ.setdefault("NBPE_JAX_CACHE", "off")
os.environ.update(compile_cache_environ())
enable_compile_cache()


def _jax_optimisations() -> None:
    """Apply ``JAX_DISABLE_MOST_OPTIMIZATIONS`` even where a plugin imported JAX first."""
    import jax

    if "jax_disable_most_optimizations" not in jax.config.values:
        return  # a JAX without the switch compiles as it always does
    value = os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"].strip().lower()
    jax.config.update("jax_disable_most_optimizations", value in ("1", "true", "yes", "on"))


_jax_optimisations()


# Robot fixtures shared by the robot and actions tests: the arm's base pose is the test
# module's ``BASE`` (each module places the robot differently).
import pytest  # noqa: E402


@pytest.fixture(scope="module")
def model(request):
    from nbpe import robot

    return robot.load_robot_model(base_pose=request.module.BASE)


@pytest.fixture(scope="module")
def geom(model):
    from nbpe import robot

    return robot.RobotGeometry.from_mjmodel(model)


@pytest.fixture(scope="module")
def params(model):
    from nbpe import robot

    return robot.SynergyParams.from_mjmodel(model)


def pytest_collection_modifyitems(config, items):
    """Every test in an ``xdist_group`` for ``--dist loadgroup``: its module's ``XDIST_GROUP``
    (tests sharing one compiled configuration, ``tests/_tiny.py``), else its own file (so a
    module's fixtures are built once, as under ``--dist loadfile``)."""
    for item in items:
        module = getattr(item, "module", None)
        group = getattr(module, "XDIST_GROUP", None) or item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture
def optimised():
    """XLA's optimisations on for one test that runs long rather than compiles long (the
    prior at the CPU defaults: 41.8 -> 33.6 s for its two tests), restored after it. Measure
    before using it: an MJX contact rollout, for one, was faster without (38 against 43 s)."""
    import jax

    if "jax_disable_most_optimizations" not in jax.config.values:
        yield
        return
    before = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)
