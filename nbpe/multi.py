"""Scenes with several known objects: one belief per object, actions scored on the joint gain.

The paper's last sentence (and issue 7, item 5): ``K`` known objects stand on the table, each
with its own pose belief ``b_k`` (:mod:`nbpe.prior` on that object's segment of the depth view,
:func:`nbpe.sensing.capture_objects`); the occupancy grid is shared. One action is executed at a
time; the hand's stopping rules cannot tell which object it touched, so the action stops at

    tau = min_k s_k(a, i_k),

where ``s_k(a, i_k)`` is the stop model's deterministic stop time (``nbpe.gain``) of action
``a`` if object ``k`` were at its hypothesis ``i_k`` and the other objects absent.

**Joint gain (free_space).** With independent beliefs, ``p(i_1, ..., i_K) = prod_k w_k(i_k)``,
and the paper's measurement model (only the space swept before the stop is evidence), the
likelihood of "stopped at tau" given the joint hypothesis is ``prod_k exp(L_k(i_k, tau))``: the
cells swept before ``tau`` are free whichever object stopped the hand. The joint posterior given
``tau`` is therefore the product of the per-object posteriors ``w'_k(. | tau)`` that
``nbpe.gain`` already computes, and its KL divergence from the joint prior is additive:

    KL_joint(tau) = sum_k KL_k(tau).

The global stop has survival ``S(tau) = P(min_k s_k > tau) = prod_k S_k(tau)`` (independence),
so ``p_joint(tau) = S(tau - 1) - S(tau)`` with ``S(-1) = 1`` (``S(T) = 0``: "never stopped" is
the outcome ``tau = T``, reached when no object stops the hand earlier), and the expected joint
gain is

    G(a) = sum_{tau = 0..T} p_joint(tau) sum_k KL_k(a, tau),

computed from each object's :class:`nbpe.gain.GainResult` (``kl``, ``survival``) for the same
candidates by :func:`joint_gain`. Approximation shared with the single-object model: a cell
covered by two objects' hypotheses counts once per object (the per-object likelihoods are
multiplied), which only matters where hypotheses of different objects overlap.

**free_space_and_contact** does not factorise: the stop time is then evidence about which
object stopped the hand (``p(tau | i_1, i_2) = 1 - eps`` iff ``min_k s_k = tau``), so the joint
posterior couples the objects and needs the per-hypothesis outcome likelihoods ``[A, H, T + 1]``
of every object, which the scorer does not return. Not implemented: :func:`joint_gain` and
:func:`run_multi_episode` raise ``NotImplementedError`` for it. (The per-object update with a
contact term would also be wrong: object k's hypotheses that predict no stop would be penalised
for a stop another object caused.)

**After execution** every belief is updated with the real stop (``nbpe.gain.update_belief`` per
object on the same pre-action grid; the grid update is the same swept cells for every object).

Planners (:data:`MULTI_PLANNERS`): ``"joint_gain"`` (argmax of ``G``), ``"own_gain"`` (the
objects in turn, skipping those whose entropy is already below the threshold: step ``n`` plans
on object ``n mod K``'s own gain alone, the single-object planner applied object by object) and
``"random"`` (a uniformly random valid candidate). All three choose from the same candidates:
``n_candidates // K`` aimed at each object (targets drawn from that object's occupancy
posterior, :func:`nbpe.actions.sample_candidates`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from nbpe import actions as actions_mod
from nbpe import belief as belief_mod
from nbpe import execute, gain, objects, occupancy, prior, robot, se3, sensing
from nbpe import scene as scene_mod
from nbpe.episode import EpisodeConfig, auto_config
from nbpe.progress import Stages
from nbpe.types import pytree_dataclass

Array = jax.Array

MULTI_PLANNERS = ("joint_gain", "own_gain", "random")


@pytree_dataclass
class JointGain:
    """Joint scores of ``A`` candidate actions over ``K`` objects (see the module docstring).

    Attributes:
      gain: ``[A]`` expected joint information gain (nats), >= 0.
      kl: ``[A, T + 1]`` ``sum_k KL_k(tau)``: the joint posterior's KL from the joint prior.
      survival: ``[A, T + 1]`` ``prod_k S_k(tau)``: probability that no object has stopped the
        hand by ``tau``.
      p_outcome: ``[A, T + 1]`` ``p_joint(tau) = S(tau - 1) - S(tau)``; sums to 1.
    """

    gain: Array
    kl: Array
    survival: Array
    p_outcome: Array


@jax.jit
def joint_gain_terms(kl: Array, survival: Array) -> JointGain:
    """The joint gain from per-object outcome terms of the same candidates.

    Args:
      kl: ``[K, A, T + 1]`` each object's KL per outcome (``GainResult.kl``), nats.
      survival: ``[K, A, T + 1]`` each object's survival (``GainResult.survival``).
    Returns: :class:`JointGain`.
    """
    kl = jnp.asarray(kl, jnp.float32)
    surv = jnp.prod(jnp.asarray(survival, jnp.float32), axis=0)  # [A, T + 1]
    before = jnp.concatenate([jnp.ones_like(surv[:, :1]), surv[:, :-1]], axis=1)  # S(tau - 1)
    # Survival is non-increasing; clamp float round-off of the difference.
    p = jnp.maximum(before - surv, 0.0)
    kl_joint = jnp.sum(kl, axis=0)
    return JointGain(gain=jnp.sum(p * kl_joint, axis=1), kl=kl_joint, survival=surv,
                     p_outcome=p)


def joint_gain(results: Sequence[gain.GainResult], *,
               measurement: str = "free_space") -> JointGain:
    """:func:`joint_gain_terms` of the objects' :class:`nbpe.gain.GainResult` (same candidates,
    same ``T``, from a scorer with ``measurement``).

    Raises:
      NotImplementedError: ``measurement = "free_space_and_contact"`` (the joint posterior does
        not factorise; see the module docstring).
      ValueError: no results, or results of different shapes.
    """
    if measurement == "free_space_and_contact":
        raise NotImplementedError(
            "joint gain under free_space_and_contact: the stop time couples the objects' "
            "posteriors (it tells which object stopped the hand), so the joint gain does not "
            "factorise into per-object GainResults; use measurement='free_space'")
    if measurement != "free_space":
        raise ValueError(f"measurement must be 'free_space' or 'free_space_and_contact', got "
                         f"{measurement!r}")
    if not results:
        raise ValueError("joint_gain: needs at least one GainResult")
    shapes = {tuple(np.shape(r.kl)) for r in results} | {tuple(np.shape(r.survival))
                                                         for r in results}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(f"joint_gain: every result needs kl and survival of one shape "
                         f"[A, T + 1], got {sorted(shapes)}")
    return joint_gain_terms(jnp.stack([r.kl for r in results]),
                            jnp.stack([r.survival for r in results]))


@dataclasses.dataclass(frozen=True)
class MultiConfig:
    """Configuration of a multi-object episode (hashable).

    Attributes:
      episode: sizes, thresholds and models (its ``planner`` must stay the default; the
        multi-object planner is ``planner`` below). ``n_candidates`` is the total, split evenly
        over the objects; ``entropy_threshold`` applies to every object's belief (the episode
        ends when all are below it).
      planner: one of :data:`MULTI_PLANNERS`.
      link_radius, min_segment_points, table_crop: the view's segmentation
        (:func:`nbpe.sensing.segment_view`).
    """

    episode: EpisodeConfig = EpisodeConfig()
    planner: str = "joint_gain"
    link_radius: float = 0.012
    min_segment_points: int = 20
    table_crop: float = 0.005

    def __post_init__(self) -> None:
        if not isinstance(self.episode, EpisodeConfig):
            raise ValueError(f"MultiConfig.episode must be an EpisodeConfig, got "
                             f"{type(self.episode).__name__}")
        if self.planner not in MULTI_PLANNERS:
            raise ValueError(f"MultiConfig.planner must be one of {MULTI_PLANNERS}, got "
                             f"{self.planner!r}")
        if self.episode.planner != "information_gain":
            raise ValueError(f"MultiConfig.episode.planner is not used by multi-object "
                             f"episodes (set MultiConfig.planner); got "
                             f"{self.episode.planner!r}")
        if self.episode.measurement != "free_space":
            raise NotImplementedError(
                "multi-object episodes support measurement='free_space' only: under "
                "free_space_and_contact the joint posterior does not factorise (see nbpe.multi)")
        if not self.link_radius > 0 or self.min_segment_points < 1:
            raise ValueError("MultiConfig: link_radius must be positive and "
                             "min_segment_points >= 1")


@dataclasses.dataclass(frozen=True)
class ObjectSnapshot:
    """One object's belief at one moment (numpy / floats)."""

    entropy: float
    ess: float
    estimate: np.ndarray  # [7]
    position_error: float  # m, against the object's initial true pose
    rotation_error_deg: float


@dataclasses.dataclass(frozen=True)
class MultiStepRecord:
    """One planning + execution step (plain values; per-object lists in object order)."""

    index: int
    planner_target: int | None  # the object "own_gain" planned for (None otherwise)
    primitive: str
    candidate: int
    aimed_at: int  # the object whose posterior the executed candidate was aimed at
    expected_joint_gain: float
    expected_own_gains: list[float]
    n_valid_candidates: int
    predicted_stop_distribution: list[float]
    stop_time: int
    stop_reason: str
    n_waypoints: int
    realised_gains: list[float]
    entropies_before: list[float]
    entropies_after: list[float]
    position_errors_after: list[float]
    rotation_errors_deg_after: list[float]
    displacements: list[float]  # m, every object's motion during this action
    rotations_deg: list[float]
    timings: dict[str, float]


@dataclasses.dataclass(frozen=True)
class MultiEpisodeResult:
    """Everything one multi-object episode produced."""

    scene: scene_mod.Scene
    config: MultiConfig
    seed: int
    names: list[str]
    true_poses: np.ndarray  # [K, 7]
    final_object_poses: np.ndarray  # [K, 7]
    segment_sizes: list[int]  # points of the view assigned to each object
    snapshots: list[list[ObjectSnapshot]]  # [steps + 1][K]
    steps: list[MultiStepRecord]
    termination: str
    timings: dict[str, float]

    def entropy_curves(self) -> np.ndarray:
        """``[K, steps + 1]`` each object's belief entropy (nats) after 0, 1, ... actions."""
        return np.asarray([[s.entropy for s in snap] for snap in self.snapshots]).T

    def position_error_curves(self) -> np.ndarray:
        """``[K, steps + 1]`` position errors (m)."""
        return np.asarray([[s.position_error for s in snap] for snap in self.snapshots]).T

    def rotation_error_curves(self) -> np.ndarray:
        """``[K, steps + 1]`` rotation errors (degrees)."""
        return np.asarray([[s.rotation_error_deg for s in snap] for snap in self.snapshots]).T

    def solved(self) -> list[bool]:
        """Per object: the final estimate within the success bounds of its true pose."""
        c = self.config.episode
        return [bool(s.position_error < c.success_position
                     and s.rotation_error_deg < c.success_rotation_deg)
                for s in self.snapshots[-1]]

    def summary(self) -> str:
        parts = [f"{n}: {s0.entropy:.2f} -> {s.entropy:.2f} nats, {s.position_error * 100:.2f} "
                 f"cm / {s.rotation_error_deg:.1f} deg"
                 for n, s0, s in zip(self.names, self.snapshots[0], self.snapshots[-1],
                                     strict=True)]
        return f"{len(self.steps)} action(s); " + "; ".join(parts) + f" ({self.termination})"


def _snapshot(b: belief_mod.Belief, true_pose: np.ndarray) -> ObjectSnapshot:
    est = np.asarray(belief_mod.best_pose(b))
    pos_err, rot_err = se3.pose_error(jnp.asarray(est), jnp.asarray(true_pose, jnp.float32))
    return ObjectSnapshot(entropy=float(belief_mod.entropy(b)),
                          ess=float(belief_mod.effective_sample_size(b)), estimate=est,
                          position_error=float(pos_err),
                          rotation_error_deg=float(np.degrees(float(rot_err))))


def _kl(new_log_w: Array, old_log_w: Array) -> float:
    """Realised information gain KL(new || old) (nats)."""
    new, old = np.asarray(new_log_w, np.float64), np.asarray(old_log_w, np.float64)
    w = np.exp(new)
    keep = w > 0
    return float(np.sum(w[keep] * (new[keep] - old[keep])))


def _take(x: Array, *, index: int) -> Array:
    return x[index]


def _object_poses(model: mujoco.MjModel, data: mujoco.MjData, k_n: int) -> np.ndarray:
    ids = [model.body(scene_mod.object_body(k)).id for k in range(k_n)]
    return np.stack([np.concatenate([data.xpos[i], data.xquat[i]]) for i in ids])


def choose(planner: str, joint: JointGain, results: Sequence[gain.GainResult], valid: Any, *,
           target: int | None, key: Array) -> int:
    """Index of the candidate a multi-object planner executes (:data:`MULTI_PLANNERS`).

    Args:
      joint: the candidates' :class:`JointGain`; results: each object's GainResult.
      valid: ``[A]`` bool; target: the object ``"own_gain"`` plans for.
    """
    valid = np.asarray(valid, bool)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return 0
    if planner == "random":
        return int(idx[int(jax.random.randint(key, (), 0, idx.size))])
    if planner == "own_gain":
        if target is None:
            raise ValueError("own_gain needs a target object")
        score = np.asarray(results[target].gain)
    elif planner == "joint_gain":
        score = np.asarray(joint.gain)
    else:
        raise ValueError(f"planner must be one of {MULTI_PLANNERS}, got {planner!r}")
    return int(np.argmax(np.where(valid, score, -np.inf)))


def _next_target(step: int, entropies: Sequence[float], threshold: float) -> int:
    """Objects in turn from ``step mod K``, skipping those already below ``threshold``."""
    k_n = len(entropies)
    for j in range(k_n):
        k = (step + j) % k_n
        if entropies[k] >= threshold:
            return k
    return step % k_n


def run_multi_episode(scene: scene_mod.Scene, config: MultiConfig | EpisodeConfig | None = None,
                      *, seed: int = 0, progress: bool = True) -> MultiEpisodeResult:
    """Run one multi-object episode on ``scene`` (any number of objects, one works too);
    deterministic for a seed. See the module docstring.

    Raises:
      NotImplementedError: ``measurement = "free_space_and_contact"``.
      ValueError: an object has fewer than 3 points in its segment of the view.
    """
    if config is None:
        config = MultiConfig(episode=auto_config())
    elif isinstance(config, EpisodeConfig):
        config = MultiConfig(episode=config)
    ep = config.episode
    k_n = scene.n_objects
    names = [o.name for o in scene.object_specs]
    stages = Stages(enabled=progress)
    key = jax.random.key(seed)
    k_view, k_prior, k_plan, k_choose = jax.random.split(key, 4)
    sensor = ep.sensor

    with stages(f"scene and models ({k_n} objects)"):
        objs = scene.load_objects()
        surfaces = [objects.sample_surface(o, ep.n_points, seed=seed) for o in objs]
        collisions = [objects.scale_surface(s, ep.collision_scale) for s in surfaces]
        exec_cfg = ep.exec_config()
        model = execute.build_execution_model(scene, config=exec_cfg)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        geom = robot.RobotGeometry.from_mjmodel(model)
        params = robot.SynergyParams.from_mjmodel(model)
        spec = scene.grid()
        true_poses = np.asarray([o.pose for o in scene.object_specs], np.float64)

    with stages("depth view, segmentation and occupancy grid"):
        view, labels = sensing.capture_objects(
            scene, model, key=k_view, data=data, table_crop=config.table_crop,
            link_radius=config.link_radius, min_points=config.min_segment_points)
        log_odds, _ = occupancy.integrate_view(occupancy.prior_log_odds(spec, sensor), spec,
                                               view, sensor)
        sizes = [int(np.sum(labels == k)) for k in range(k_n)]
        for k, n in enumerate(sizes):
            if n < 3:
                raise ValueError(f"object {names[k]!r}: only {n} points of the depth view are "
                                 "segmented as this object (hidden, or its view touches "
                                 "another object's); the prior needs it visible")

    beliefs = []
    for k in range(k_n):
        with stages(f"prior belief of {names[k]!r} ({ep.n_hypotheses} chains)"):
            sample = prior.sample_prior(surfaces[k], sensing.object_view(view, labels, k),
                                        key=jax.random.fold_in(k_prior, k),
                                        config=ep.prior_config())
            b = belief_mod.make_belief(sample.poses, prior.prior_log_weights(sample),
                                       collisions[k], spec)
            b = belief_mod.reweight_by_occupancy(b, log_odds, sensor)
            b = belief_mod.prune(b, threshold=ep.prune_threshold)
            belief_mod.check_belief(b)
            beliefs.append(b)

    gain_cfg = ep.gain_config()
    update_cfg = dataclasses.replace(gain_cfg, free_space_from="all")
    act_cfg = ep.action_config()
    sweep_fn = functools.partial(robot.sweep, geom, params)
    scorer = gain.make_scorer(spec, ep.planner_config(), sweep_fn=sweep_fn,
                              q_weights=1.0 / np.square(exec_cfg.sigma_q(params)))
    n_per = max(1, ep.n_candidates // k_n)

    snapshots = [[_snapshot(b, true_poses[k]) for k, b in enumerate(beliefs)]]
    steps: list[MultiStepRecord] = []
    thr = ep.entropy_threshold
    termination = f"max_actions ({ep.max_actions}) reached"
    for step in range(ep.max_actions):
        ent = [s.entropy for s in snapshots[-1]]
        if all(e < thr for e in ent):
            termination = f"every entropy below {thr} nats"
            break
        timings: dict[str, float] = {}
        with stages(f"action {step + 1}/{ep.max_actions}: plan ({n_per * k_n} candidates, "
                    f"{k_n} beliefs)"):
            t0 = time.perf_counter()
            k_step = jax.random.fold_in(k_plan, step)
            parts = []
            for k, b in enumerate(beliefs):
                post = belief_mod.occupancy_posterior(b, log_odds)
                parts.append(actions_mod.sample_candidates(
                    geom, params, key=jax.random.fold_in(k_step, k), n=n_per, posterior=post,
                    measured_log_odds=log_odds, spec=spec, config=act_cfg))
            cands = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)
            jax.block_until_ready(cands)
            timings["candidates_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            results = [scorer(b, log_odds, cands) for b in beliefs]
            joint = joint_gain(results, measurement=ep.measurement)
            target = _next_target(step, ent, thr) if config.planner == "own_gain" else None
            best = choose(config.planner, joint, results, cands.valid, target=target,
                          key=jax.random.fold_in(k_choose, step))
            jax.block_until_ready(joint)
            timings["scoring_s"] = time.perf_counter() - t0
            n_valid = int(np.sum(np.asarray(cands.valid)))
        if n_valid == 0:
            termination = "no valid candidate action"
            break
        one = jax.tree.map(functools.partial(_take, index=best), cands)
        prim = actions_mod.PRIMITIVES[int(one.primitive)]
        with stages(f"action {step + 1}: execute {prim}"):
            t0 = time.perf_counter()
            ex = execute.execute_action(model, data, geom, params, one, config=exec_cfg)
            timings["execute_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        measured = execute.executed_sweep(geom, params, one, ex)
        new_beliefs, realised, collapsed = [], [], []
        new_log_odds = log_odds
        for b in beliefs:
            # The same pre-action grid for every object: its update (the swept cells) is the
            # same whichever belief it is computed with.
            nb, new_log_odds = gain.update_belief(b, log_odds, measured, ex.stop_time, spec,
                                                  update_cfg)
            nb = belief_mod.prune(nb, threshold=ep.prune_threshold)
            try:
                belief_mod.check_belief(nb)
                collapsed.append(False)
                realised.append(_kl(nb.log_w, b.log_w))
            except belief_mod.BeliefCollapsed:
                collapsed.append(True)
                realised.append(0.0)
            new_beliefs.append(nb)
        log_odds = new_log_odds
        timings["update_s"] = time.perf_counter() - t0
        snap = [snapshots[-1][k] if collapsed[k] else _snapshot(nb, true_poses[k])
                for k, nb in enumerate(new_beliefs)]
        disp = ex.displacements_pos if ex.displacements_pos is not None else \
            np.asarray([ex.displacement_pos])
        rot = ex.displacements_angle if ex.displacements_angle is not None else \
            np.asarray([ex.displacement_angle])
        steps.append(MultiStepRecord(
            index=step, planner_target=target, primitive=prim, candidate=best,
            aimed_at=min(best // n_per, k_n - 1),
            expected_joint_gain=float(joint.gain[best]),
            expected_own_gains=[float(r.gain[best]) for r in results],
            n_valid_candidates=n_valid,
            predicted_stop_distribution=np.asarray(joint.p_outcome[best]).tolist(),
            stop_time=int(ex.stop_time), stop_reason=str(ex.reason),
            n_waypoints=ep.n_waypoints, realised_gains=realised, entropies_before=ent,
            entropies_after=[s.entropy for s in snap],
            position_errors_after=[s.position_error for s in snap],
            rotation_errors_deg_after=[s.rotation_error_deg for s in snap],
            displacements=[float(d) for d in disp],
            rotations_deg=[float(np.degrees(r)) for r in rot], timings=timings))
        if any(collapsed):
            bad = [names[k] for k in range(k_n) if collapsed[k]]
            termination = f"belief of {bad} collapsed (every hypothesis contradicted)"
            break
        beliefs = new_beliefs
        snapshots.append(snap)
    else:
        if all(s.entropy < thr for s in snapshots[-1]):
            termination = f"every entropy below {thr} nats"

    return MultiEpisodeResult(
        scene=scene, config=config, seed=seed, names=names, true_poses=true_poses,
        final_object_poses=_object_poses(model, data, k_n), segment_sizes=sizes,
        snapshots=snapshots, steps=steps, termination=termination,
        timings=dict(stages.timings))
