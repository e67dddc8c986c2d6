"""MJX validation rollouts split over 2 (forced host) CPU devices (the rollout axis under
``shard_map``, model and data replicated) give the same outcomes as on one device, and the C
engine's, as one device's do (``tests/test_execute.py::test_mjx_matches_c_engine``, the same
tolerances): the same stop or completion and reason for each pair, in the pairs' order.

The device count must be fixed before JAX starts, and the pytest process has already imported
JAX, so the comparison runs in a subprocess: this file, executed as a script. Scene and paths
are the small ones of tests/test_execute.py (the 14 x 9 x 6 cm box, T = 6 waypoints).
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _forced_devices import run_with_devices, use_test_cache  # noqa: E402

# One xdist group with tests/test_execute.py (conftest.py): a file of one test sorts
# last under --dist loadgroup, where its ~60 s subprocess ran alone at the end.
XDIST_GROUP = "engines"

N_DEVICES = 2
# float32 round-off between one host device and two, named (the outcomes compare exactly)
ROUNDOFF_RTOL = 1e-4
ROUNDOFF_ATOL = 1e-5
STOP_TOL = 1
"""(waypoints) MJX's stop against the C engine's: MJX's convex-convex collision and float32
against the C engine's float64 shift where along a segment contact begins."""


def test_sharded_rollout_equals_one_device_and_the_c_engine():
    proc = run_with_devices(__file__, N_DEVICES, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "sharded == one device == C engine" in proc.stdout


def _main() -> None:
    import jax

    use_test_cache()
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    from nbpe import actions, execute, robot
    from nbpe.scene import Scene

    devices = jax.devices()
    assert len(devices) == N_DEVICES, devices
    t_n = 6
    cfg = execute.ExecConfig(substeps=50, settle_steps=40, hold_steps=20)
    acfg = actions.ActionConfig(n_waypoints=t_n, standoff=0.03, through=0.02)
    model = execute.build_execution_model(Scene(object="box"), config=cfg)
    geom = robot.RobotGeometry.from_mjmodel(model)
    params = robot.SynergyParams.from_mjmodel(model)
    rest = mujoco.MjData(model)
    mujoco.mj_forward(model, rest)
    for _ in range(200):  # let the box settle on the table
        mujoco.mj_step(model, rest)
    # A poke onto the box top (stops on the wrench) and a spring 30 cm away (completes).
    scenarios = ((robot.POKE, (0.0, 0.0, 0.06), (0.0, 0.0, -1.0), -np.pi),
                 (robot.SPRING, (0.3, 0.25, 0.1), (0.0, 0.0, -1.0), np.pi / 2))
    acts = actions.build_actions(
        geom, params, jnp.asarray([s[0] for s in scenarios]),
        jnp.asarray([s[1] for s in scenarios], jnp.float32),
        jnp.asarray([s[2] for s in scenarios], jnp.float32),
        jnp.asarray([s[3] for s in scenarios], jnp.float32), config=acfg)
    assert bool(jnp.all(acts.valid))
    pose = np.tile(np.asarray(rest.qpos[:7], np.float32), (2, 1))
    out = {}
    for name, devs in (("one", devices[:1]), ("sharded", devices)):
        rollout = execute.make_mjx_rollout(model, params, cfg, batch_size=2, devices=devs)
        out[name] = jax.tree.map(np.asarray, rollout(acts, np.arange(2), pose))
    one, sharded = out["one"], out["sharded"]
    assert one.stop_time[0] < t_n and one.stop_time[1] == t_n, one.stop_time  # both outcomes
    np.testing.assert_array_equal(sharded.stop_time, one.stop_time)
    np.testing.assert_array_equal(sharded.reason, one.reason)
    # The same per-device program; the float32 physics on two host devices differs from one
    # device's by round-off (amplified at the contact spike: 5.5e-5 relative in a 21 N wrench
    # with mujoco-mjx 4.2.0), never in the outcome above.
    for field in ("wrench_offset", "joint_offset", "disp_pos"):
        np.testing.assert_allclose(getattr(sharded, field), getattr(one, field),
                                   rtol=ROUNDOFF_RTOL, atol=ROUNDOFF_ATOL, err_msg=field)
    for i in range(2):
        data = mujoco.MjData(model)
        mujoco.mj_copyData(data, model, rest)
        act = jax.tree.map(lambda x, i=i: x[i], acts)
        c = execute.execute_action(model, data, geom, params, act, config=cfg)
        assert execute.REASONS[int(sharded.reason[i])] == c.reason, (i, c.reason)
        assert abs(int(sharded.stop_time[i]) - c.stop_time) <= STOP_TOL, (i, c.stop_time)
        assert (int(sharded.stop_time[i]) < t_n) == c.stopped
    assert c.reason == "completed" and sharded.stop_time[0] < t_n  # both outcomes, in order
    assert np.all(sharded.finite) and not np.any(np.isnan(sharded.disp_pos))
    print("sharded == one device == C engine")


if __name__ == "__main__":
    _main()
