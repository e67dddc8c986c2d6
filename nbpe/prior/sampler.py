"""The annealed Metropolis-Hastings chains, the Adam refinement of their final poses, the exact
final scores and rejection: :func:`sample_prior` and the hypotheses' log-weights."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from nbpe import se3
from nbpe.prior.config import PriorConfig, PriorSample
from nbpe.prior.density import SceneDensity, _grid_score, build_scene_density
from nbpe.prior.explain import ModelField, _explain_term, build_model_field, surfel_radius
from nbpe.prior.overlap import _scene_mask, _score, object_extent_of, prepare_scene
from nbpe.prior.proposals import (
    _jump,
    _normal_from_uniform,
    _perturb,
    principal_directions,
    smooth_normals,
)
from nbpe.types import DepthView, SurfaceModel

Array = jax.Array


def _geometric(start: float, end: float, n: int) -> np.ndarray:
    """``n`` values from ``start`` to ``end`` in geometric progression (``start`` if n = 1)."""
    if n == 1:
        return np.full((1,), start, np.float32)
    if start == 0.0 or end == 0.0:
        return np.linspace(start, end, n, dtype=np.float32)
    return np.geomspace(start, end, n).astype(np.float32)


def _schedule(config: PriorConfig, extent: Array) -> dict[str, Array]:
    """Per-step annealing values ``[n_steps]`` (the bandwidth level is piecewise constant)."""
    n = config.n_steps
    t = np.arange(n)
    level = np.minimum(t * config.n_levels // n, config.n_levels - 1)
    # The first init_jumps steps jump (they place the parked chains), then evenly spaced
    # jump steps: step t jumps when floor((t + 1) p) > floor(t p).
    jump = (t < config.init_jumps) | (np.floor((t + 1) * config.p_jump)
                                      > np.floor(t * config.p_jump))
    return {
        "t": jnp.asarray(t, jnp.int32),
        "level": jnp.asarray(level, jnp.int32),
        "jump": jnp.asarray(jump),
        "kappa": jnp.asarray(_geometric(config.kappa_start, config.kappa_end, n)),
        "temp": jnp.asarray(_geometric(config.temperature_start, config.temperature_end, n)),
        "step_pos": jnp.asarray(_geometric(config.step_pos_start, config.step_pos_end, n))
        * extent,
        "step_rot": jnp.asarray(_geometric(config.step_rot_start, config.step_rot_end, n)),
    }


# Where chains start: far from any scene, so its score is the floor and the first (jump) step
# is always accepted.
_PARKED = (1e3, 1e3, 1e3, 1.0, 0.0, 0.0, 0.0)


# Scene points of the refinement's scene->model term (a fixed subset of the scene's slots).
_REFINE_SCENE_POINTS = 512


def _run_chains(keys: Array, model: tuple, scene: tuple, density: SceneDensity,
                extent: Array, config: PriorConfig, field: ModelField | None = None) -> Array:
    """Annealed MH chains, one per key in ``keys [C]``. Returns final poses ``[C, 7]``."""
    model_pts, model_nrm = model[0], model[1]
    s_pts, s_valid = scene[0], scene[4]
    n_model = model_pts.shape[0]
    n_scene = jnp.maximum(jnp.sum(s_valid), 1)
    m = config.n_model_points
    k = config.jump_tries
    # Scene points drawn for the scene->model term (none when it is off, so the draws, and
    # the chains, are those of eq. 1 alone).
    e = config.explain_points if (config.explain_weight > 0 and field is not None) else 0

    def one_step(pose, key, sched, jump):
        # One PRNG call per chain and step; every draw is derived from this block.
        u = jax.random.uniform(jax.random.fold_in(key, sched["t"]), (m + 1 + 6 * k + e,))
        idx = jnp.minimum((u[:m] * n_model).astype(jnp.int32), n_model - 1)
        pts, nrm = model_pts[idx], model_nrm[idx]
        j = jnp.minimum((u[m + 1 + 6 * k:] * n_scene).astype(jnp.int32), n_scene - 1)
        sub_pts, sub_valid = s_pts[j], s_valid[j]
        sigma = density.sigma[sched["level"]]

        def total(p):
            return (_grid_score(p, pts, nrm, density, sched["level"], sched["kappa"], config,
                                model_pts)
                    + _explain_term(p, sub_pts, sub_valid, field, sigma, config))

        # The current and the proposed pose are scored at this step's bandwidth with the
        # same model (and scene) points.
        s_cur = total(pose)
        if jump:
            cands = jax.vmap(_jump, in_axes=(0, None, None, None))(
                u[m + 1:m + 1 + 6 * k].reshape(k, 6), model, scene, config)
            scores = jax.vmap(total)(cands)
            best = jnp.argmax(scores)
            prop, s_prop = cands[best], scores[best]
        else:
            prop = _perturb(pose, _normal_from_uniform(u[m + 1:m + 7]), sched["step_pos"],
                            sched["step_rot"])
            s_prop = total(prop)
        log_alpha = (s_prop - s_cur) / sched["temp"]
        accept = jnp.log(u[m]) < log_alpha
        return jnp.where(accept, prop, pose)

    def body(poses, sched):
        def step_all(jump):
            return lambda p: jax.vmap(one_step, in_axes=(0, 0, None, None))(p, keys, sched,
                                                                             jump)

        # The jump flag is the same for every chain, so cond runs one branch only.
        return jax.lax.cond(sched["jump"], step_all(True), step_all(False), poses), None

    parked = jnp.broadcast_to(jnp.asarray(_PARKED, jnp.float32), (keys.shape[0], 7))
    poses, _ = jax.lax.scan(body, parked, _schedule(config, extent))
    return poses


def _tangent_pose(pose: Array, u: Array, pos_unit: Array, rot_unit: float) -> Array:
    """``pose`` moved by tangent coordinates ``u [6]``: position offset (world axes, in
    ``pos_unit`` m) then a body-frame rotation vector (in ``rot_unit`` rad)."""
    t = se3.position(pose) + u[:3] * pos_unit
    q = se3.quat_mul(se3.quaternion(pose), se3.quat_from_rotvec(u[3:] * rot_unit))
    return se3.make_pose(t, q)


def _refine(poses: Array, pts: Array, nrm: Array, density: SceneDensity, extent: Array,
            config: PriorConfig, support: Array, field: ModelField | None = None,
            scene_pts: Array | None = None, scene_valid: Array | None = None) -> Array:
    """Adam ascent of the finest-level score, per chain, in tangent coordinates. ``[C, 7]``."""
    pos_unit = config.sigma_pos_end * extent
    rot_unit = config.step_rot_end
    level = jnp.int32(config.n_levels - 1)
    # Cosine-decayed step so the iterates settle instead of circling the optimum.
    opt = optax.adam(optax.cosine_decay_schedule(config.refine_lr, config.refine_steps))

    def objective(u, pose):
        p = _tangent_pose(pose, u, pos_unit, rot_unit)
        return -(_grid_score(p, pts, nrm, density, level, config.kappa_end, config, support)
                 + _explain_term(p, scene_pts, scene_valid, field, density.sigma[level],
                                 config))

    def one_chain(pose):
        def step(carry, _):
            u, state, best_u, best_f = carry
            f, g = jax.value_and_grad(objective)(u, pose)
            # Keep the best iterate seen, so refinement never lowers the score.
            better = f < best_f
            best_u = jnp.where(better, u, best_u)
            best_f = jnp.where(better, f, best_f)
            # A chain far from every scene point has a zero gradient; never propagate NaN.
            g = jnp.where(jnp.isfinite(g), g, 0.0)
            upd, state = opt.update(g, state, u)
            return (optax.apply_updates(u, upd), state, best_u, best_f), None

        u0 = jnp.zeros((6,), jnp.float32)
        carry = (u0, opt.init(u0), u0, objective(u0, pose))
        (u, _, best_u, best_f), _ = jax.lax.scan(step, carry, None, length=config.refine_steps)
        best_u = jnp.where(objective(u, pose) < best_f, u, best_u)
        refined = _tangent_pose(pose, best_u, pos_unit, rot_unit)
        return se3.make_pose(se3.position(refined), se3.quat_normalize(se3.quaternion(refined)))

    return jax.lax.map(one_chain, poses, batch_size=min(config.chunk, poses.shape[0]))


def _scoring_setup(surface: SurfaceModel, view: DepthView, key: Array,
                   config: PriorConfig) -> dict:
    """What the chains and the final score share, from ``key`` split as the sampler splits it:
    the scene subsample (``k_scene``), the chains' key (``k_chain``) and the final score's
    model-point subset (``k_score``)."""
    model_pts = jnp.asarray(surface.points, jnp.float32)
    model_nrm = jnp.asarray(surface.normals, jnp.float32)
    extent = object_extent_of(model_pts)
    k_scene, k_chain, k_score = jax.random.split(key, 3)
    scene_pts, scene_nrm, scene_valid = prepare_scene(view, key=k_scene, config=config)
    if config.normal_radius > 0:
        scene_nrm = smooth_normals(scene_pts, scene_nrm, scene_valid,
                                   config.normal_radius * extent)
    field = None
    if config.explain_weight > 0:
        pad = config.explain_margin + 3.0 * config.sigma_pos_start * extent
        field = build_model_field(model_pts, model_nrm, surfel_radius(model_pts, config), pad,
                                  config.explain_grid)
    # One model-point set shared by all chains makes the final scores comparable.
    p = model_pts.shape[0]
    sel = jax.random.permutation(k_score, p)[:min(config.n_score_points, p)]
    return dict(model_pts=model_pts, model_nrm=model_nrm, extent=extent, k_chain=k_chain,
                scene_pts=scene_pts, scene_nrm=scene_nrm, scene_valid=scene_valid,
                field=field, pts=model_pts[sel], nrm=model_nrm[sel])


def _final_scores(poses: Array, st: dict, config: PriorConfig) -> Array:
    """The exact final log-score of each pose ``[H, 7]`` (eq. 1 at the end bandwidth plus the
    scene->model term), ``-inf`` where not finite. ``[H]``."""
    sigma = config.sigma_pos_end * st["extent"]

    def final_score(pose):
        return (_score(pose, st["pts"], st["nrm"], st["scene_pts"], st["scene_nrm"],
                       st["scene_valid"], sigma, jnp.float32(config.kappa_end), config,
                       st["model_pts"])
                + _explain_term(pose, st["scene_pts"], st["scene_valid"], st["field"], sigma,
                                config))

    log_score = jax.lax.map(final_score, poses, batch_size=min(config.chunk, poses.shape[0]))
    return jnp.where(jnp.isfinite(log_score), log_score, -jnp.inf)


@functools.partial(jax.jit, static_argnames=("config",))
def _sample_prior(surface: SurfaceModel, view: DepthView, key: Array,
                  config: PriorConfig) -> PriorSample:
    st = _scoring_setup(surface, view, key, config)
    model_pts, model_nrm, extent = st["model_pts"], st["model_nrm"], st["extent"]
    scene_pts, scene_nrm, scene_valid = st["scene_pts"], st["scene_nrm"], st["scene_valid"]
    radius = config.frame_radius * extent
    m_dir, m_aniso = principal_directions(model_pts, model_nrm,
                                          jnp.ones(model_pts.shape[:1], bool), radius)
    s_dir, s_aniso = principal_directions(scene_pts, scene_nrm, scene_valid, radius)
    model = (model_pts, model_nrm, m_dir, m_aniso)
    scene = (scene_pts, scene_nrm, s_dir, s_aniso, scene_valid)
    sigmas = jnp.asarray(_geometric(config.sigma_pos_start, config.sigma_pos_end,
                                    config.n_levels)) * extent
    density = build_scene_density(scene_pts, scene_nrm, scene_valid, sigmas, config.grid_size)
    field = st["field"]

    h = config.n_chains
    poses = _run_chains(jax.random.split(st["k_chain"], h), model, scene, density, extent,
                        config, field)

    # The refinement's scene->model term: a fixed subset (the scene's slots are in random
    # order, usable points first), the same for every chain.
    n_ref = min(_REFINE_SCENE_POINTS, scene_pts.shape[0])
    if config.refine_steps > 0:
        poses = _refine(poses, st["pts"], st["nrm"], density, extent, config, model_pts, field,
                        scene_pts[:n_ref], scene_valid[:n_ref])

    log_score = _final_scores(poses, st, config)
    threshold = jnp.max(log_score) + jnp.log(jnp.float32(config.reject_ratio))
    accepted = jnp.isfinite(log_score) & (log_score >= threshold)
    return PriorSample(poses=poses, log_score=log_score, accepted=accepted)


@functools.partial(jax.jit, static_argnames=("config",))
def _score_poses(surface: SurfaceModel, view: DepthView, poses: Array, key: Array,
                 config: PriorConfig) -> Array:
    return _final_scores(poses, _scoring_setup(surface, view, key, config), config)


def score_poses(surface: SurfaceModel, view: DepthView, poses: Array, *, key: Array,
                config: PriorConfig = PriorConfig()) -> Array:
    """The final log-score :func:`sample_prior` with the same ``key`` and ``config`` gives its
    chains, for any poses ``[H', 7]``: the same scene subsample, model points and bandwidth,
    so the scores of other poses (e.g. a belief moved by a registered motion) compare with
    the prior's own. ``[H']`` float32, ``-inf`` where not finite."""
    if np.ndim(poses) != 2 or np.shape(poses)[1] != 7 or np.shape(poses)[0] < 1:
        raise ValueError(f"score_poses: poses must be [H, 7] with H >= 1, got "
                         f"{np.shape(poses)}")
    return _score_poses(surface, view, jnp.asarray(poses, jnp.float32), key, config)


def sample_prior(surface: SurfaceModel, view: DepthView, *, key: Array,
                 config: PriorConfig = PriorConfig()) -> PriorSample:
    """Sample the prior pose belief of eq. 1 from one depth view.

    ``H = config.n_chains`` independent annealed chains, each started at a data-driven
    alignment, then (``refine_steps > 0``) refined by Adam, then scored exactly and marked
    rejected when far below the best chain. Jitted; recompiles only for a new config or new
    input shapes.

    Args:
      surface: model surface points and outward normals, object frame (``[P, 3]`` each).
      view: the depth view (``N`` points, world frame, normals towards the sensor).
      key: PRNG key (same key -> same result).
      config: static sampler configuration.
    Returns:
      :class:`PriorSample` (poses ``[H, 7]``, log_score ``[H]``, accepted ``[H]``).
    Raises:
      ValueError: malformed surface or view, or fewer than 3 usable scene points (after
        dropping invalid, non-finite and, with ``table_constraint``, table points).
    """
    pts = np.asarray(surface.points)
    nrm = np.asarray(surface.normals)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1 or nrm.shape != pts.shape:
        raise ValueError(f"surface: points and normals must both be [P, 3] with P >= 1, got "
                         f"{pts.shape} and {nrm.shape}")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(nrm))):
        raise ValueError("surface: points or normals contain NaN/inf")
    vp = np.asarray(view.points)
    if vp.ndim != 2 or vp.shape[1] != 3 or np.shape(view.normals) != vp.shape \
            or np.shape(view.valid) != vp.shape[:1]:
        raise ValueError(f"view: points/normals must be [N, 3] and valid [N], got {vp.shape}, "
                         f"{np.shape(view.normals)}, {np.shape(view.valid)}")
    usable = int(np.sum(np.asarray(_scene_mask(view, config))))
    if usable < 3:
        where = " above the table (table_constraint)" if config.table_constraint else ""
        raise ValueError(f"view: only {usable} usable scene points{where}; the prior needs "
                         "the object to be visible")
    return _sample_prior(surface, view, key, config)


def prior_log_weights(sample: PriorSample) -> Array:
    """Unnormalised log-weights ``[H]`` for a belief: ``p(x)`` of eq. 1 (the score) for
    accepted chains, ``-inf`` for rejected ones (pass to ``nbpe.belief.make_belief``).

    Calibration: ``log p(x)`` is the log of eq. 1's overlap itself (Detry & Piater's pose
    density), not a sum of per-point log-likelihoods, so it is not sharpened by the number of
    model or scene points. On the default mug scene its spread over the accepted chains is
    ~0.5 nats (effective sample size ~210 of 256), and turning the mug about its axis with the
    handle hidden changes it by < 0.5 nats (tests/test_prior.py): these weights do not pick a
    handle angle the view cannot see. The over-confident beliefs seen after the occupancy
    step came from counting the observed surface a second time there (fixed in
    ``nbpe.belief.OccupancyEvidence``), not from this score. With the scene->model term
    (``PriorConfig.explain_weight``) a hypothesis also loses ``explain_weight`` nats per unit
    share of the view it leaves unexplained; hypotheses that differ only in what the view
    cannot see explain it equally, so the term does not tell them apart either."""
    return jnp.where(sample.accepted, sample.log_score, -jnp.inf)
