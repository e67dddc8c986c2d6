"""Scenes with several known objects: one belief per object, actions scored on the joint gain.

The paper's last sentence: ``K`` known objects stand on the table, each
with its own pose belief ``b_k`` (:mod:`nbpe.prior` on that object's segment of the depth view,
:func:`nbpe.sensing.capture_objects`); the occupancy grid is shared. One action is executed at a
time; the hand's stopping rules cannot tell which object it touched, so the action stops at

    tau = min_k s_k(a, i_k),

where ``s_k(a, i_k)`` is the stop model's deterministic stop time (``nbpe.gain``) of action
``a`` if object ``k`` were at its hypothesis ``i_k`` and the other objects absent.

The joint gain's maths (free space and contact evidence) is :mod:`nbpe.joint`.

**After execution** every belief is updated with the real stop (``nbpe.gain.update_belief`` per
object on the same pre-action grid, free-space part; the grid update is the same swept cells for
every object), then, under ``free_space_and_contact``, by the marginal stop evidence above.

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
from nbpe import execute, gain, se3, sensing
from nbpe import scene as scene_mod
from nbpe.episode import EpisodeConfig, auto_config
from nbpe.joint import (
    JointGain,
    joint_contact_update,
    joint_gain,
    joint_gain_contact,
    outcome_tables,
)
from nbpe.pipeline import Outcome, Pipeline, Plan, realised_gain
from nbpe.progress import Stages
from nbpe.types import Actions, replace

Array = jax.Array

MULTI_PLANNERS = ("joint_gain", "own_gain", "random")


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
    # Modulo the object's rotational symmetries (nbpe.se3.pose_error_sym; position at the
    # volume centroid): a box turned by 180 degrees is not an error.
    position_error_sym: float = float("nan")
    rotation_error_deg_sym: float = float("nan")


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
    blocked_starts: int = 0  # choices refused before this one: the robot's start was blocked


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

    def position_error_sym_curves(self) -> np.ndarray:
        """``[K, steps + 1]`` symmetry-aware position errors (m, at the volume centroid)."""
        return np.asarray([[s.position_error_sym for s in snap] for snap in self.snapshots]).T

    def rotation_error_sym_curves(self) -> np.ndarray:
        """``[K, steps + 1]`` rotation errors modulo the objects' symmetries (degrees)."""
        return np.asarray([[s.rotation_error_deg_sym for s in snap]
                           for snap in self.snapshots]).T

    def solved(self, *, symmetric: bool = True) -> list[bool]:
        """Per object: the final estimate within the success bounds of its true pose (by
        default modulo the object's symmetries)."""
        c = self.config.episode
        out = []
        for s in self.snapshots[-1]:
            pos, rot = ((s.position_error_sym, s.rotation_error_deg_sym) if symmetric
                        else (s.position_error, s.rotation_error_deg))
            out.append(bool(pos < c.success_position and rot < c.success_rotation_deg))
        return out

    def summary(self) -> str:
        parts = [f"{n}: {s0.entropy:.2f} -> {s.entropy:.2f} nats, "
                 f"{s.position_error_sym * 100:.2f} cm / {s.rotation_error_deg_sym:.1f} deg "
                 "(modulo symmetries)"
                 for n, s0, s in zip(self.names, self.snapshots[0], self.snapshots[-1],
                                     strict=True)]
        return f"{len(self.steps)} action(s); " + "; ".join(parts) + f" ({self.termination})"


def _snapshot(b: belief_mod.Belief, true_pose: np.ndarray,
              symmetry: se3.Symmetry | None = None) -> ObjectSnapshot:
    est = np.asarray(belief_mod.best_pose(b))
    truth = jnp.asarray(true_pose, jnp.float32)
    pos_err, rot_err = se3.pose_error(jnp.asarray(est), truth)
    pos_sym, rot_sym = (np.nan, np.nan) if symmetry is None else \
        se3.pose_error_sym(truth, jnp.asarray(est), symmetry)
    return ObjectSnapshot(entropy=float(belief_mod.entropy(b)),
                          ess=float(belief_mod.effective_sample_size(b)), estimate=est,
                          position_error=float(pos_err),
                          rotation_error_deg=float(np.degrees(float(rot_err))),
                          position_error_sym=float(pos_sym),
                          rotation_error_deg_sym=float(np.degrees(float(rot_sym))))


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


def _execute_startable(pipe: Pipeline, data: mujoco.MjData, cands: Actions,
                       results: Sequence[gain.GainResult], best: int, *, max_tries: int,
                       rechoose: Any) -> tuple[execute.ExecutionResult | None, Plan, int]:
    """Execute candidate ``best``, or while the robot's start of it penetrates an object
    (``nbpe.execute.StartBlocked``, ``data`` untouched) the planner's next choice
    ``rechoose(valid [A] bool) -> index`` among the candidates not yet refused, at most
    ``max_tries`` refusals. Returns ``(result or None when every try was refused or no valid
    candidate is left, the plan of the last candidate tried, refusals)``."""
    valid = np.asarray(cands.valid, bool).copy()
    blocked = 0
    while True:
        plan = Plan(candidates=cands, scores=results[0], index=best,
                    action=jax.tree.map(lambda x, i=best: x[i], cands),
                    n_valid=int(valid.sum()))
        try:
            return pipe.execute(plan, data), plan, blocked
        except execute.StartBlocked:
            blocked += 1
            valid[best] = False
            if blocked >= max_tries or not valid.any():
                return None, plan, blocked
            best = int(rechoose(valid))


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

    with stages(f"scene and models ({k_n} objects)"):
        pipe = Pipeline.from_scene(scene, ep, seed=seed)
        world = pipe.world
        data = world.new_data()
        spec = world.spec
        true_poses = np.asarray([o.pose for o in scene.object_specs], np.float64)
        syms = world.symmetries

    with stages("depth view, segmentation and occupancy grid"):
        view, labels = sensing.capture_objects(
            scene, world.model, key=k_view, data=data, table_crop=config.table_crop,
            link_radius=config.link_radius, min_points=config.min_segment_points)
        log_odds, _ = pipe.integrate(view)
        sizes = [int(np.sum(labels == k)) for k in range(k_n)]
        for k, n in enumerate(sizes):
            if n < 3:
                raise ValueError(f"object {names[k]!r}: only {n} points of the depth view are "
                                 "segmented as this object (hidden, or its view touches "
                                 "another object's); the prior needs it visible")

    beliefs = []
    for k in range(k_n):
        with stages(f"prior belief of {names[k]!r} ({ep.n_hypotheses} chains)"):
            beliefs.append(pipe.prior_belief(sensing.object_view(view, labels, k), log_odds,
                                             key=jax.random.fold_in(k_prior, k), index=k))

    n_per = max(1, ep.n_candidates // k_n)
    contact = ep.measurement == "free_space_and_contact"
    planner_cfg = ep.planner_config(world.geom)
    eps = float(planner_cfg.contact_noise)
    tables = outcome_tables(planner_cfg, spec, ep.planner_sweep_fn(), world.q_weights,
                            sweep_args=(world.geom, world.params)) if contact else None
    fs_update_cfg = dataclasses.replace(pipe.update_config, measurement="free_space")

    snapshots = [[_snapshot(b, true_poses[k], syms[k]) for k, b in enumerate(beliefs)]]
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
            parts = [pipe.candidates(b, log_odds, key=jax.random.fold_in(k_step, k), n=n_per)
                     for k, b in enumerate(beliefs)]
            cands = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *parts)
            jax.block_until_ready(cands)
            timings["candidates_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            results = [pipe.score(b, log_odds, cands) for b in beliefs]
            if contact:
                tabs = [tables(b, log_odds, cands) for b in beliefs]
                joint = joint_gain_contact(jnp.stack([t[0] for t in tabs]),
                                           jnp.stack([b.log_w for b in beliefs]),
                                           jnp.stack([t[1] for t in tabs]), eps=eps)
            else:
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
        first = actions_mod.PRIMITIVES[int(cands.primitive[best])]
        with stages(f"action {step + 1}: execute {first}"):
            t0 = time.perf_counter()
            ex, plan, blocked = _execute_startable(
                pipe, data, cands, results, best, max_tries=ep.max_blocked_starts,
                rechoose=functools.partial(choose, config.planner, joint, results,
                                           target=target,
                                           key=jax.random.fold_in(k_choose, step)))
            timings["execute_s"] = time.perf_counter() - t0
        if ex is None:
            termination = (f"no candidate action could start ({blocked} started inside an "
                           "object)")
            break
        best, prim = plan.index, plan.primitive
        t0 = time.perf_counter()
        outcome = Outcome.from_execution(ex)
        outcome.check(plan.action, int(np.shape(world.params.E)[0]))
        measured = pipe.measured_sweep(plan.action, outcome)
        new_beliefs, realised, collapsed = [], [], []
        new_log_odds = log_odds
        for b in beliefs:
            # The same pre-action grid for every object: its update (the swept cells) is the
            # same whichever belief it is computed with.
            nb, new_log_odds = gain.update_belief(b, log_odds, measured, ex.stop_time, spec,
                                                  fs_update_cfg)
            new_beliefs.append(nb)
        if contact:
            # The stop's evidence couples the objects: each belief gets its exact marginal.
            log_w = joint_contact_update(
                jnp.stack([nb.log_w for nb in new_beliefs]),
                jnp.stack([r.stop_time[best] for r in results]),
                jnp.asarray(ex.stop_time, jnp.int32), eps=eps, t_n=ep.n_waypoints)
            new_beliefs = [replace(nb, log_w=log_w[k]) for k, nb in enumerate(new_beliefs)]
        pruned = []
        for b, nb in zip(beliefs, new_beliefs, strict=True):
            nb = belief_mod.prune(nb, threshold=ep.prune_threshold)
            try:
                belief_mod.check_belief(nb)
                collapsed.append(False)
                realised.append(realised_gain(nb.log_w, b.log_w))
            except belief_mod.BeliefCollapsed:
                collapsed.append(True)
                realised.append(0.0)
            pruned.append(nb)
        new_beliefs = pruned
        log_odds = new_log_odds
        timings["update_s"] = time.perf_counter() - t0
        snap = [snapshots[-1][k] if collapsed[k] else _snapshot(nb, true_poses[k], syms[k])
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
            rotations_deg=[float(np.degrees(r)) for r in rot], timings=timings,
            blocked_starts=blocked))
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
        final_object_poses=_object_poses(world.model, data, k_n), segment_sizes=sizes,
        snapshots=snapshots, steps=steps, termination=termination,
        timings=dict(stages.timings))
