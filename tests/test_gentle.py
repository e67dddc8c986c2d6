"""The object-aware wrench threshold (nbpe.gentle): its properties, and the MuJoCo C engine as
the reference for the forces that slide or tip an object."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh
from _tiny import GROUP, TINY_SIZES
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from nbpe import actions, execute, gentle, robot, scene
from nbpe.episode import EpisodeConfig
from nbpe.execute import ExecConfig
from nbpe.objects import ObjectModel
from nbpe.pipeline import World
from nbpe.stop_rule import WRENCH_THRESHOLD

XDIST_GROUP = GROUP  # one compiled tiny loop for the group (tests/_tiny.py)

_UPRIGHT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
_SECTIONS = 64
# The support polygon of a 64-gon cylinder is inscribed in its circle: lever = r cos(pi/64).
_POLYGON = math.cos(math.pi / _SECTIONS)


def _cylinder(radius: float, height: float, mass: float) -> ObjectModel:
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=_SECTIONS)
    mesh.apply_translation([0.0, 0.0, height / 2])
    return ObjectModel(name="cylinder", mesh=mesh, parts=(mesh,), mass=mass)


def _threshold(obj: ObjectModel, mu: float = 0.8, config: ExecConfig = ExecConfig()) -> float:
    return gentle.wrench_threshold([gentle.push_resistance(obj, _UPRIGHT, mu)], config)


def test_cylinder_resistance_is_the_analytic_one():
    r = gentle.push_resistance(_cylinder(0.03, 0.2, 0.15), _UPRIGHT, 0.8)
    weight = 0.15 * gentle.GRAVITY
    assert r.height == pytest.approx(0.2, abs=1e-9)
    assert r.com_height == pytest.approx(0.1, abs=1e-6)
    assert r.lever == pytest.approx(0.03 * _POLYGON, rel=1e-6)
    assert r.slide == pytest.approx(0.8 * weight)
    assert r.tip == pytest.approx(weight * 0.03 * _POLYGON / 0.2, rel=1e-6)
    assert r.force == min(r.slide, r.tip)
    assert r.tip_at(0.1) == pytest.approx(2 * r.tip)
    # A solid cylinder about a horizontal axis through its centre: m (3 r^2 + h^2) / 12; the
    # 64-gon's inertia is a fraction of a percent below the circle's.
    lever, c = 0.03 * _POLYGON, 0.1
    edge = 0.15 * (3 * 0.03**2 + 0.2**2) / 12 + 0.15 * (lever**2 + c**2)
    rise = math.hypot(lever, c) - c
    assert r.tip_speed == pytest.approx(0.2 * math.sqrt(2 * weight * rise / edge), rel=5e-3)


def test_lying_cylinder_rolls_more_easily_than_it_tips_upright():
    """On its side a cylinder rests on a thin strip (the facets within the support
    tolerance): a lever of millimetres, so a lower threshold than standing upright."""
    lying = (0.0, 0.0, 0.03, math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)
    obj = _cylinder(0.03, 0.2, 0.15)
    side = gentle.push_resistance(obj, lying, 0.8)
    assert side.height == pytest.approx(0.06, abs=1e-9)
    assert 0.0 < side.lever < 0.01
    cfg = ExecConfig()
    upright = gentle.push_resistance(obj, _UPRIGHT, 0.8)
    assert gentle.wrench_threshold([side], cfg) < gentle.wrench_threshold([upright], cfg)


@settings(max_examples=40, deadline=None)
@given(mass=st.floats(0.02, 3.0), ratio=st.floats(1.01, 4.0), radius=st.floats(0.01, 0.08),
       height=st.floats(0.02, 0.3), mu=st.floats(0.1, 1.2))
def test_threshold_monotone_in_mass_height_and_base(mass, ratio, radius, height, mu):
    """More mass: no lower threshold; taller or a narrower base: no higher one; always finite
    and within [noise floor, configured threshold]."""
    cfg = ExecConfig()
    base = _threshold(_cylinder(radius, height, mass), mu)
    heavier = _threshold(_cylinder(radius, height, mass * ratio), mu)
    taller = _threshold(_cylinder(radius, height * ratio, mass), mu)
    narrower = _threshold(_cylinder(radius / ratio, height, mass), mu)
    for v in (base, heavier, taller, narrower):
        assert math.isfinite(v)
        assert gentle.noise_floor(cfg) <= v <= cfg.wrench_threshold
    assert heavier >= base
    assert taller <= base
    assert narrower <= base


@settings(max_examples=30, deadline=None)
@given(mass=st.floats(0.02, 3.0), ratio=st.floats(1.05, 4.0), radius=st.floats(0.01, 0.08),
       height=st.floats(0.02, 0.3))
def test_speed_limit_is_geometric_and_grows_with_the_base(mass, ratio, radius, height):
    """The tip speed of a uniform solid does not depend on its mass; for an object taller than
    wide (where a touch at the top spins it rather than shoves it) it grows with the base; the
    limit is finite and at least ``min_speed``."""
    gc = gentle.GentleConfig()
    assume(height >= 2 * radius * ratio)
    base = gentle.push_resistance(_cylinder(radius, height, mass), _UPRIGHT, 0.8)
    heavier = gentle.push_resistance(_cylinder(radius, height, mass * ratio), _UPRIGHT, 0.8)
    wider = gentle.push_resistance(_cylinder(radius * ratio, height, mass), _UPRIGHT, 0.8)
    assert heavier.tip_speed == pytest.approx(base.tip_speed, rel=1e-6)
    assert wider.tip_speed > base.tip_speed
    v = gentle.max_speed([base], gc)
    assert math.isfinite(v) and v >= gc.min_speed
    assert gentle.max_speed([base], gentle.GentleConfig(speed_factor=None)) is None


def test_noise_floor_follows_the_ft_noise_and_caps_hold():
    quiet, noisy = ExecConfig(), ExecConfig(ft_noise_force=0.05, ft_noise_torque=0.0025)
    assert gentle.noise_floor(quiet) == gentle.GentleConfig().min_threshold
    assert gentle.noise_floor(noisy) > gentle.noise_floor(quiet)
    feather = _cylinder(0.01, 0.3, 0.01)
    assert _threshold(feather, config=noisy) == gentle.noise_floor(noisy)
    anvil = _cylinder(0.08, 0.05, 50.0)
    assert _threshold(anvil) == WRENCH_THRESHOLD
    lower_cap = ExecConfig(wrench_threshold=1.0)
    assert _threshold(anvil, config=lower_cap) == 1.0
    with pytest.raises(ValueError):
        gentle.GentleConfig(safety=0.0)
    with pytest.raises(ValueError):
        gentle.wrench_threshold([], quiet)


# ------------------------------------------------------------- the MuJoCo C engine as reference

_BELOW, _ABOVE = 0.8, 1.2  # the pushes' force, relative to the derived moving force
# "Stayed": MuJoCo's friction is soft (a tangential force below mu N still creeps the object at
# a few mm/s), so up to 5 mm over the hold; "moved": slid or tipped over.
_STILL_POS, _STILL_DEG = 5e-3, 1.0  # m, deg
_MOVED_POS, _MOVED_DEG = 2e-2, 30.0  # m, deg
_HOLD_S = 0.5


def _push(model: mujoco.MjModel, force: float, height: float) -> tuple[float, float]:
    """Push the object with a constant horizontal force (N, +y) at ``height`` (m) above the
    table on its vertical axis for ``_HOLD_S`` seconds after it settled; its motion (m, deg)."""
    data = mujoco.MjData(model)
    body = model.body(scene.OBJECT_BODY).id
    for _ in range(200):  # settle on the table
        mujoco.mj_step(model, data)
    start = data.qpos[:7].copy()
    for _ in range(int(_HOLD_S / model.opt.timestep)):
        mujoco.mj_forward(model, data)
        # At the point on the object's axis (it follows the object as it tips).
        point = data.xpos[body] + data.xmat[body].reshape(3, 3) @ np.array([0.0, 0.0, height])
        f = np.array([0.0, force, 0.0])
        data.xfrc_applied[body, :3] = f
        data.xfrc_applied[body, 3:] = np.cross(point - data.xipos[body], f)
        mujoco.mj_step(model, data)
    dq = abs(float(np.dot(start[3:], data.qpos[3:7])))
    return (float(np.linalg.norm(data.qpos[:3] - start[:3])),
            math.degrees(2 * math.acos(min(1.0, dq))))


@pytest.mark.parametrize("name,kwargs,where", [
    ("tall bottle tips", dict(object="bottle", mass=0.15, scale=0.8), "top"),
    ("mug tips", dict(), "top"),
    ("box slides", dict(object="box"), "com"),
])
def test_derived_force_moves_the_object_in_mujoco(name, kwargs, where):
    """Below the derived force (pushed at the top: tipping; at the centre of mass' height:
    sliding, which needs less there) the object stays; above it, it moves."""
    sc = scene.Scene(**kwargs)
    model = scene.build_model(sc)
    obj = sc.load_objects()[0]
    geoms = np.flatnonzero(model.geom_bodyid == model.body(scene.OBJECT_BODY).id)
    mu = gentle.scene_friction(model, geoms, model.geom(scene.TABLE_GEOM).id)
    r = gentle.push_resistance(obj, sc.object_pose, mu)
    height = r.height if where == "top" else r.com_height
    limit = min(r.slide, float(r.tip_at(height)))
    assert (limit == r.tip) if where == "top" else (limit == r.slide)
    pos, deg = _push(model, _BELOW * limit, height)
    assert pos < _STILL_POS and deg < _STILL_DEG, (name, pos, deg)
    pos, deg = _push(model, _ABOVE * limit, height)
    assert pos > _MOVED_POS or deg > _MOVED_DEG, (name, pos, deg)


def _spin(model: mujoco.MjModel, r: gentle.PushResistance, omega: float) -> float:
    """Start the settled object turning at ``omega`` (rad/s) about the support edge nearest
    its centre of mass (the +y edge of a +y push, as in :func:`_push`) and let it go for
    ``_HOLD_S`` seconds: its final tilt from upright (deg)."""
    data = mujoco.MjData(model)
    body = model.body(scene.OBJECT_BODY).id
    for _ in range(200):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    # The edge at +y (the bottle's and the plate's nearest edges lie across y), axis -x: a
    # positive omega turns the top towards +y.
    edge = np.array([data.xipos[body][0], data.xipos[body][1] + r.lever, 0.0])
    w = np.array([-omega, 0.0, 0.0])
    data.qvel[:3] = np.cross(w, data.xpos[body] - edge)  # the body origin's velocity
    data.qvel[3:6] = data.xmat[body].reshape(3, 3).T @ w  # body-frame angular velocity
    for _ in range(int(_HOLD_S / model.opt.timestep)):
        mujoco.mj_step(model, data)
    z = data.xmat[body].reshape(3, 3)[:, 2]
    return math.degrees(math.acos(min(1.0, float(z[2]))))


@pytest.mark.parametrize("name,kwargs", [
    ("tall bottle", dict(object="bottle", mass=0.15, scale=0.8)),
    ("thin plate", "plate"),
])
def test_tip_speed_is_the_energy_barrier_in_mujoco(name, kwargs):
    """Spun about its nearest support edge at the angular speed of ``tip_speed`` at its top
    (``tip_speed / height``), the object falls back below it and tips over above it."""
    if kwargs == "plate":
        mesh = trimesh.creation.box(extents=[0.12, 0.01, 0.08])
        mesh.apply_translation([0.0, 0.0, 0.04])
        kwargs = dict(object=_write_mesh(mesh, "plate"), mass=0.1)
    sc = scene.Scene(**kwargs)
    model = scene.build_model(sc)
    r = gentle.push_resistance(sc.load_objects()[0], sc.object_pose, 0.8)
    omega = r.tip_speed / r.height
    assert _spin(model, r, _BELOW * omega) < _STILL_TILT_DEG, name
    assert _spin(model, r, _ABOVE * omega) > _MOVED_DEG, name


_STILL_TILT_DEG = 5.0  # deg: fell back upright (it may still rock a little)


def _write_mesh(mesh: trimesh.Trimesh, name: str) -> str:
    import tempfile

    path = f"{tempfile.mkdtemp()}/{name}.stl"
    mesh.export(path)
    return path


# ------------------------------------------------------------- one source of truth per episode

def test_episode_sets_the_threshold_once_from_the_object():
    """The world's config holds the derived threshold and speed limit (the executor and the
    plan export read them); nothing else of the executor's or the planner's model changes, and
    ``gentle=None`` keeps the fixed threshold. In the default scene (the mug) the limit is
    above the hand's top speed in every primitive: its actions run at the default pace."""
    cfg = EpisodeConfig(n_points=40)
    sc = scene.default_scene()
    world = World.build(sc, cfg)
    model = scene.build_model(sc)
    geoms = np.flatnonzero(model.geom_bodyid == model.body(scene.OBJECT_BODY).id)
    mu = gentle.scene_friction(model, geoms, model.geom(scene.TABLE_GEOM).id)
    res = gentle.push_resistance(sc.load_objects()[0], sc.object_pose, mu)
    expected = gentle.wrench_threshold([res], cfg.execute)
    speed = gentle.max_speed([res])
    assert world.config.execute == dataclasses.replace(
        cfg.execute, wrench_threshold=expected, max_speed=speed,
        lead_in=gentle.GentleConfig().lead_in)
    assert expected < cfg.execute.wrench_threshold
    assert world.config.gain_config(world.geom) == cfg.gain_config(world.geom)
    fixed = dataclasses.replace(cfg, gentle=None)
    assert World.build(sc, fixed).config == fixed

    acfg = actions.ActionConfig()
    n = 3
    acts = actions.build_actions(
        world.geom, world.params, jnp.asarray([robot.SPRING, robot.GRASP, robot.POKE]),
        jnp.asarray([[0.0, -0.05, 0.06]] * n, jnp.float32),
        jnp.asarray([[0.0, 1.0, 0.0]] * n, jnp.float32), jnp.zeros(n, jnp.float32),
        config=acfg)
    dt = world.model.opt.timestep
    for i in range(n):
        one = jax.tree.map(lambda x, i=i: x[i], acts)
        assert execute.paced_substeps(world.geom, world.params, one, world.config.execute,
                                      dt) == cfg.execute.substeps


# ------------------------------------------------------------- no action starts in the object

def test_scorer_refuses_actions_placed_into_the_object():
    """An action whose pre-action pose lies in the object under the belief (``p_stop[0]`` above
    ``GainConfig.max_start_contact``) is invalid for the scorer and for every planner."""
    from nbpe import episode, pipeline

    cfg = episode.auto_config(backend="cpu", **TINY_SIZES, max_actions=1, look_again=None,
                              spread_stop=None)
    pipe = pipeline.Pipeline.from_scene(scene.default_scene(), cfg, seed=0)
    w = pipe.world
    k_view, k_prior, k_plan, k_choose = episode.episode_keys(0)
    state = pipe.observe(pipe.capture(w.new_data(), key=k_view), key=k_prior)
    cands = pipe.candidates(state.belief, state.log_odds, key=k_plan)
    # One more: a poke that starts at the mug's centre (inside it under every hypothesis).
    inside = actions.build_actions(
        w.geom, w.params, jnp.asarray([robot.POKE]), jnp.asarray([[0.0, 0.0, 0.05]], jnp.float32),
        jnp.asarray([[0.0, 1.0, 0.0]], jnp.float32), jnp.zeros(1, jnp.float32),
        config=actions.ActionConfig(n_waypoints=8, standoff=0.0, through=0.05))
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), cands, inside)
    valid = jnp.ones(len(both.primitive), bool)  # IK validity aside: the scorer's own check
    res = pipe.scorer(state.belief, state.log_odds, both, valid)
    limit = pipe.gain_config.max_start_contact
    assert limit is not None
    p0 = np.asarray(res.p_stop)[:, 0]
    np.testing.assert_array_equal(np.asarray(res.valid), p0 <= limit)
    assert p0[-1] > 0.5 and not bool(res.valid[-1])
    for planner in ("information_gain", "random", "ignore_stop"):
        i = pipeline.choose(res, both, planner, key=k_choose)
        assert bool(res.valid[i]), planner
