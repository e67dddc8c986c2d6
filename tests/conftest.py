"""Shared test setup: CPU JAX, a persistent compilation cache so CI re-runs compile less."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

from nbpe.compile_cache import compile_cache_environ, enable_compile_cache  # noqa: E402

# One cache folder for every pytest-xdist worker and for the processes and CLI runs a test
# starts (the environment carries it), locked for every read and write (nbpe.compile_cache).
os.environ.update(compile_cache_environ())
enable_compile_cache()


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
