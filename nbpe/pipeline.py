"""The loop as one object: observe a view, plan an action, execute it, update the belief.

    view --observe--> LoopState(belief, grid) --plan--> Plan --execute--> Outcome
         <---------------------------update------------------------------'

:class:`Pipeline` is built once per (scene, config, seed) from an :class:`nbpe.EpisodeConfig`;
it holds the models that do not change during an episode (:class:`World`: object surface,
collision model, physics model, robot geometry and synergy parameters, the grid) and the
compiled scorer. The state that does change (the belief and the occupancy grid) is a
:class:`LoopState` passed in and returned, never held: every step is a pure function of its
arguments and keys, so the same seed gives the same episode.

The same object drives :func:`nbpe.run_episode`, the multi-object episode, the experiment
scripts, and a caller with a robot of their own: ``plan`` gives the action (wrist poses, joint
paths and synergy values per waypoint, the predicted stop distribution), the caller executes
it and hands back an :class:`Outcome` (the stop waypoint, the reason, the measured joint
trajectory), and ``update`` folds it in. ``execute`` is MuJoCo's C engine standing in for that
robot.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from nbpe import actions as actions_mod
from nbpe import belief as belief_mod
from nbpe import (
    checked_evidence,
    execute,
    gain,
    objects,
    occupancy,
    physics_check,
    prior,
    robot,
    sdf,
    se3,
    sensing,
)
from nbpe import gentle as gentle_mod
from nbpe import motion as motion_mod
from nbpe import refine as refine_mod
from nbpe import resting as resting_mod
from nbpe import scene as scene_mod
from nbpe import turn_search as turn_search_mod
from nbpe.belief import Belief
from nbpe.types import Actions, Sweep, pytree_dataclass, replace

Array = jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class World:
    """Everything one (scene, config, seed) fixes before the loop starts.

    Attributes:
      scene: the scene (object(s), camera, table, robot base).
      config: the episode configuration (``nbpe.EpisodeConfig``).
      seed: the seed the surface samples were drawn with.
      shapes: ``[K]`` the object models (``nbpe.objects``), scene order.
      surfaces: ``[K]`` surface samples (``P = config.n_points`` points + normals each) that
        eq. 1 scores.
      collisions: ``[K]`` the same samples scaled to the collision model (paper §IV), which the
        belief's cells ``J(x)`` come from.
      symmetries: ``[K]`` each object's rotational symmetries (for pose errors and spread).
      model: the MuJoCo model the executor runs (scene + arm + hand).
      geom, params: the robot's sphere model and synergy parameters (eq. 12), read from
        ``model``.
      spec: the occupancy grid.
      q_weights: ``[NJ]`` eq. 10's ``diag(1 / sigma_q^2)``.
    """

    scene: scene_mod.Scene
    config: Any
    seed: int
    shapes: tuple[Any, ...]
    surfaces: tuple[Any, ...]
    collisions: tuple[Any, ...]
    symmetries: tuple[Any, ...]
    model: mujoco.MjModel
    geom: robot.RobotGeometry
    params: robot.SynergyParams
    spec: occupancy.GridSpec
    q_weights: np.ndarray

    @classmethod
    def build(cls, scene: scene_mod.Scene, config: Any, *, seed: int = 0) -> World:
        """Load the object(s), build the physics model, read the robot from it."""
        shapes = tuple(scene.load_objects())
        surfaces = tuple(objects.sample_surface(o, config.n_points, seed=seed) for o in shapes)
        collisions = tuple(objects.scale_surface(s, config.collision_scale) for s in surfaces)
        model = config.execution_model(scene)
        config = gentle_mod.episode_config(config, shapes, scene, model)  # the object's thresholds
        params = robot.SynergyParams.from_mjmodel(model)
        return cls(scene=scene, config=config, seed=seed, shapes=shapes, surfaces=surfaces,
                   collisions=collisions, symmetries=tuple(objects.symmetries(o) for o in shapes),
                   model=model, geom=robot.RobotGeometry.from_mjmodel(model), params=params,
                   spec=scene.grid(), q_weights=config.execute.q_weights(params))

    def new_data(self) -> mujoco.MjData:
        """A fresh physics state at the scene's initial configuration (forwarded)."""
        data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, data)
        return data


@pytree_dataclass
class LoopState:
    """The state the loop carries between steps.

    Attributes:
      belief: the particle belief over the object's pose (``H`` hypotheses).
      log_odds: ``[G]`` the occupancy grid (the view and every swept free cell so far).
      view: the view's eq. 1 score as a function of pose (``nbpe.refine.ViewEvidence``),
        which resample-move needs; ``None`` when ``EpisodeConfig.refine`` is off.
      moved: what the last resample-move did (``nbpe.refine.RefineStats``: ESS before and
        after, acceptance); ``None`` if none ran.
      checked: what the last update's physics check did
        (``nbpe.physics_check.PhysicsCheckResult``); ``None`` if none ran.
      executed: the actions executed on this belief's evidence, with their stops
        (``nbpe.refine.ExecutedActions``, ``max_actions`` slots), which the resample-move's
        target reads (``RefineConfig.stop_evidence``); ``None`` when it is off or after a
        motion rebuilt the belief (old stops no longer hold).
      checks: the physics check's replays of those actions (``nbpe.checked_evidence.
        CheckedHistory``), which the target reads with ``RefineConfig.check_evidence``;
        ``None`` otherwise, likewise.
    """

    belief: Belief
    log_odds: Array
    view: Any = None
    moved: Any = None
    checked: Any = None
    executed: Any = None
    checks: Any = None


class PriorStages(NamedTuple):
    """The prior's stages (eqs. 1-3), for callers that study them.

    Attributes:
      sample: the annealed chains' final states and scores (``nbpe.prior.PriorSample``).
      scored: the belief weighted by eq. 1 alone.
      reweighted: times the occupancy evidence of eqs. 2-3.
      belief: pruned: the loop's prior belief.
    """

    sample: Any
    scored: Belief
    reweighted: Belief
    belief: Belief


@dataclasses.dataclass(frozen=True, eq=False)
class Plan:
    """The planner's answer for one step.

    Attributes:
      candidates: ``[A, ...]`` the candidate actions that were scored.
      scores: per-candidate gains, stop times and outcome distributions (``nbpe.GainResult``).
      index: the chosen candidate.
      action: that candidate, without the leading ``A`` axis: ``wrist [T, 7]``,
        ``q_arm [T, 7]``, ``sigma [T]``, ``primitive []`` (``nbpe.types.Actions``).
      n_valid: candidates that passed the IK and collision checks and the scorer's
        (``GainResult.valid``).
      timings: wall seconds of ``candidates_s`` (sampling and IK) and ``scoring_s`` (and
        ``physics_planning_s``).
      physics: with ``EpisodeConfig.physics_planning``, the re-ranking: ``"candidates"``
        (``[N]`` indices replayed, best fast score first), ``"gain"`` (``[N]`` the check's
        expected information, nats), ``"stops"`` (``[N, K]`` physics' stops) and
        ``"checked"`` (``[K]`` the hypotheses replayed); ``None`` otherwise.
      push_refused: candidates the push check refused before this one
        (``EpisodeConfig.push_check``).
      modes: with ``EpisodeConfig.mode_planning``, the belief's modes the candidates were
        scored against (``nbpe.belief.Modes``); ``None`` otherwise.
    """

    candidates: Actions
    scores: gain.GainResult
    index: int
    action: Actions
    n_valid: int
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    physics: dict[str, np.ndarray] | None = None
    push_refused: int = 0
    modes: belief_mod.Modes | None = None

    @property
    def physics_gain(self) -> float:
        """The physics re-ranking's expected information of the chosen action (nats); NaN
        without the re-ranking."""
        if self.physics is None:
            return float("nan")
        hit = np.flatnonzero(self.physics["candidates"] == self.index)
        return float(self.physics["gain"][hit[0]]) if hit.size else float("nan")

    @property
    def primitive(self) -> str:
        """The chosen action's primitive name."""
        return actions_mod.PRIMITIVES[int(self.action.primitive)]

    @property
    def expected_gain(self) -> float:
        """Eq. 18 of the chosen action (nats)."""
        return float(self.scores.gain[self.index])

    @property
    def mode_gain(self) -> float:
        """The chosen action's expected information about the belief's mode (nats); NaN
        without ``EpisodeConfig.mode_planning``."""
        return float("nan") if self.modes is None else float(self.scores.mode_gain[self.index])

    @property
    def predicted_stop(self) -> Array:
        """``[H]`` the waypoint at which each hypothesis predicts the chosen action stops."""
        return self.scores.stop_time[self.index]

    @property
    def stop_distribution(self) -> np.ndarray:
        """``[T + 1]`` the predicted probability of stopping at each waypoint (``T``: never)."""
        return np.asarray(self.scores.p_outcome[self.index])


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What the robot measured while executing a planned action.

    Attributes:
      stop_time: the waypoint of the stop in ``[0, T]`` (``T``: the action completed).
      reason: ``"completed"``, ``"wrench"`` or ``"joint_offset"``.
      q_arm: ``[T, 7]`` measured arm joints (rad) per waypoint up to the stop (rows after the
        stop are ignored; NaN allowed there).
      q_hand: ``[T, NJ]`` measured hand joints (rad), same sampling.
      stop_progress: the stop in fractional waypoints, at the control step the rule tripped
        (``nbpe.execute.ExecutionResult.stop_progress``, in ``(stop_time - 1, stop_time]``;
        ``T`` when completed); ``None``: not measured (read as ``stop_time``).
      signature: ``[6 + NJ]`` what the wrist's F/T sensor and the hand's joints read at the
        stop, each scaled by its threshold (``nbpe.execute.ExecutionResult.signature``): where
        the hand was pushed, compared with physics' replays by the check
        (``PhysicsCheck.signature_sigma_deg``); ``None``: not measured.
    """

    stop_time: int
    reason: str
    q_arm: np.ndarray
    q_hand: np.ndarray
    stop_progress: float | None = None
    signature: np.ndarray | None = None

    @classmethod
    def from_execution(cls, result: execute.ExecutionResult) -> Outcome:
        """The outcome the executor measured (the C engine as a stand-in robot)."""
        return cls(stop_time=int(result.stop_time), reason=str(result.reason),
                   q_arm=np.asarray(result.q_arm), q_hand=np.asarray(result.q_hand),
                   stop_progress=float(result.stop_progress),
                   signature=np.asarray(result.signature, np.float64))

    def check(self, action: Actions, n_hand: int) -> None:
        """Raise ``ValueError`` if this outcome cannot belong to ``action``."""
        t_n = int(np.shape(action.q_arm)[0])
        if not 0 <= int(self.stop_time) <= t_n:
            raise ValueError(f"outcome stop_time must lie in [0, T] = [0, {t_n}], got "
                             f"{self.stop_time}")
        if self.reason not in execute.REASONS:
            raise ValueError(f"outcome reason must be one of {execute.REASONS}, got "
                             f"{self.reason!r}")
        if (self.reason == "completed") != (int(self.stop_time) == t_n):
            raise ValueError(f"outcome reason {self.reason!r} contradicts stop_time "
                             f"{self.stop_time} (T = {t_n}: completed iff stop_time == T)")
        if self.stop_progress is not None and not (
                int(self.stop_time) - 1 < self.stop_progress <= int(self.stop_time)):
            raise ValueError(f"outcome stop_progress {self.stop_progress} must lie in "
                             f"(stop_time - 1, stop_time] = ({int(self.stop_time) - 1}, "
                             f"{int(self.stop_time)}]")
        if self.signature is not None and (
                np.shape(self.signature) != (6 + n_hand,)
                or not np.all(np.isfinite(self.signature))):
            raise ValueError(f"outcome signature must be a finite [6 + NJ] = [{6 + n_hand}] "
                             f"vector, got shape {np.shape(self.signature)}")
        for name, arr, width in (("q_arm", self.q_arm, int(np.shape(action.q_arm)[1])),
                                 ("q_hand", self.q_hand, n_hand)):
            if np.shape(arr) != (t_n, width):
                raise ValueError(f"outcome {name} must be [T, {width}] = [{t_n}, {width}], got "
                                 f"{np.shape(arr)}")
            done = np.asarray(arr)[: min(int(self.stop_time), t_n - 1) + 1]
            if not np.all(np.isfinite(done)):
                raise ValueError(f"outcome {name} has non-finite values at or before the stop")


def realised_gain(new_log_w: Any, old_log_w: Any) -> float:
    """The information an update realised: ``KL(new || old)`` in nats (eq. 16 for the
    outcome that was observed). ``[H]`` normalised log-weights each; pruned = -inf."""
    new, old = np.asarray(new_log_w, np.float64), np.asarray(old_log_w, np.float64)
    w = np.exp(new)
    keep = w > 0
    return float(np.sum(w[keep] * (new[keep] - old[keep])))


_ROW_FIELDS = ("gain", "mode_gain", "score", "kl", "p_stop", "p_outcome", "survival",
               "stop_time", "impact", "expected_stop", "truncated", "valid")
"""The per-candidate fields of a ``GainResult`` (leading axis ``A``)."""


def _best_valid(res: gain.GainResult, k: int) -> np.ndarray:
    """Indices of the (at most) ``k`` best valid candidates of ``res`` by score, best first."""
    score = np.where(np.asarray(res.valid), np.asarray(res.score), -np.inf)
    order = np.argsort(-score, kind="stable")[:k]
    return order[np.isfinite(score[order])]


class Pipeline:
    """The loop of one episode: ``observe``, ``plan``, ``execute``, ``update``.

    Build with :meth:`from_scene`; every method is a function of its arguments (the pipeline
    itself does not change), so a caller may keep several states, replay a step, or drive the
    loop with a robot of their own.
    """

    def __init__(self, world: World) -> None:
        self.world = world
        cfg = world.config
        self.gain_config = cfg.gain_config(world.geom)
        # After execution the measured configuration is swept: every link's cells are free.
        # With the physics check, the stop's evidence comes from physics, not the fast model.
        self.update_config = dataclasses.replace(
            self.gain_config, free_space_from="all",
            **({} if cfg.physics_check is None else {"measurement": "free_space"}))
        # The resample-move's stop evidence: the planner's fast model under the calibrated
        # outcome model (physics-estimated p(observed stop | predicted stop) per primitive).
        self.stop_config = dataclasses.replace(
            self.gain_config, measurement="calibrated",
            outcome_model=self.gain_config.outcome_model
            or gain.default_outcome_model(self.gain_config.contact_margin))
        self.scorer = gain.make_scorer(world.spec, cfg.planner_config(world.geom),
                                       sweep_fn=cfg.planner_sweep_fn(),
                                       sweep_args=(world.geom, world.params),
                                       q_weights=world.q_weights)
        # The cell-free stop of the re-scoring (EpisodeConfig.sdf_planning): the object's
        # field and the sphere model that covers the hand and the wrist's links.
        self.sdf_field: sdf.ObjectSDF | None = None
        self.sdf_geom: robot.RobotGeometry | None = None
        if cfg.sdf_planning is not None:
            sp = cfg.sdf_planning
            self.sdf_field = sdf.object_sdf(world.shapes[0], cell=sp.cell)
            self.sdf_geom = robot.RobotGeometry.from_mjmodel(
                world.model, sphere_cover=sp.sphere_cover, sphere_spacing=sp.sphere_spacing,
                arm_links=sp.arm_links)

    @classmethod
    def from_scene(cls, scene: scene_mod.Scene, config: Any = None, *,
                   seed: int = 0) -> Pipeline:
        """The pipeline for ``scene`` (default config: ``nbpe.auto_config()``)."""
        if config is None:
            from nbpe.episode import auto_config
            config = auto_config()
        return cls(World.build(scene, config, seed=seed))

    @property
    def config(self) -> Any:
        return self.world.config

    # ---------------------------------------------------------------- observe

    def capture(self, data: mujoco.MjData, *, key: Array) -> sensing.DepthView:
        """Render the simulated depth camera on the physics state ``data``."""
        return sensing.capture(self.world.scene, self.world.model, key=key, data=data)

    def integrate(self, view: sensing.DepthView, log_odds: Array | None = None
                  ) -> tuple[Array, occupancy.IntegrationStats]:
        """Integrate ``view`` into ``log_odds`` (default: the empty prior grid)."""
        sensor = self.config.sensor
        if log_odds is None:
            log_odds = occupancy.prior_log_odds(self.world.spec, sensor)
        return occupancy.integrate_view(log_odds, self.world.spec, view, sensor)

    def prior_stages(self, view: sensing.DepthView, log_odds: Array, *, key: Array,
                     index: int = 0) -> PriorStages:
        """The prior of object ``index`` stage by stage (see :class:`PriorStages`); with
        ``EpisodeConfig.rest`` of ``hypotheses=True`` the chains' poses are settled on the
        table (``nbpe.resting.settle_poses``) before they are weighed."""
        cfg = self.config
        sample = prior.sample_prior(self.world.surfaces[index], view, key=key,
                                    config=cfg.prior_config())
        if cfg.rest is not None and cfg.rest.hypotheses and cfg.gain.table_z is not None:
            settled, _ = resting_mod.settle_poses(
                np.asarray(sample.poses, np.float64), self.world.shapes[index].mesh,
                table_z=float(cfg.gain.table_z), config=cfg.rest)
            sample = replace(sample, poses=jnp.asarray(settled, jnp.float32))
        scored = belief_mod.make_belief(sample.poses, prior.prior_log_weights(sample),
                                        self.world.collisions[index], self.world.spec)
        reweighted = belief_mod.reweight_by_occupancy(scored, log_odds, cfg.sensor)
        if cfg.view_free_space is not None:
            reweighted = self._reweight_by_view(reweighted, view, index)
        return PriorStages(sample=sample, scored=scored, reweighted=reweighted,
                           belief=belief_mod.prune(reweighted, threshold=cfg.prune_threshold))

    def _reweight_by_view(self, b: Belief, view: sensing.DepthView, index: int) -> Belief:
        """``b`` weighed by the view's free space at its pixels
        (``EpisodeConfig.view_free_space``), the range image centred on ``b``'s mean
        position."""
        if not np.any(np.isfinite(np.asarray(b.log_w))):
            return b
        image = belief_mod.range_image(view, belief_mod.mean_pose(b)[:3],
                                       self.config.view_free_space)
        return belief_mod.reweight_by_view(b, image, self.world.surfaces[index].points,
                                           self.config.view_free_space)

    def prior_belief(self, view: sensing.DepthView, log_odds: Array, *, key: Array,
                     index: int = 0) -> Belief:
        """The prior belief of object ``index`` from its points in ``view``: eq. 1's chains,
        weighted by their score, reweighted by the grid's occupancy (eqs. 2-3) and pruned."""
        b = self.prior_stages(view, log_odds, key=key, index=index).belief
        belief_mod.check_belief(b)
        return b

    def initial_state(self, view: sensing.DepthView, log_odds: Array, *, key: Array
                      ) -> LoopState:
        """The loop's first state from a view already integrated into ``log_odds``: the
        prior belief (``key``), then, with ``EpisodeConfig.refine``, the view's evidence
        (``fold_in(key, 1)``) and a resample-move under it (``fold_in(key, 2)``)."""
        state = LoopState(belief=self.prior_belief(view, log_odds, key=key), log_odds=log_odds)
        if self.config.refine is None:
            return state
        ev = refine_mod.view_evidence(self.world.surfaces[0], view,
                                      key=jax.random.fold_in(key, 1),
                                      config=self.config.prior_config())
        return self.move(dataclasses.replace(state, view=ev), key=jax.random.fold_in(key, 2))

    def observe(self, view: sensing.DepthView, *, key: Array) -> LoopState:
        """The loop's first state from one depth view: grid, then :meth:`initial_state`."""
        log_odds, _ = self.integrate(view)
        return self.initial_state(view, log_odds, key=key)

    def move(self, state: LoopState, *, key: Array) -> LoopState:
        """Resample-move (``nbpe.refine.resample_move``) under everything measured so far: the
        view's eq. 1 score and the current grid's occupancy evidence (eqs. 2-3), which holds
        every executed action's swept free space. The particles can then get finer than the
        prior's. A collapsed belief is returned unchanged."""
        cfg = self.config
        if cfg.refine is None:
            raise ValueError("Pipeline.move needs EpisodeConfig.refine (it is None)")
        if state.view is None:
            raise ValueError("Pipeline.move needs the state's view evidence (LoopState.view); "
                             "build the state with Pipeline.initial_state or observe")
        w = self.world
        ev = refine_mod.evidence(state.view, state.log_odds, w.collisions[0], w.spec,
                                 cfg.sensor)
        target = refine_mod.accumulated_log_likelihood
        if cfg.refine.check_evidence:
            if state.checks is not None and state.checks.count > 0:
                ev = checked_evidence.CheckEvidence(base=ev, history=state.checks)
                target = checked_evidence.accumulated_with_checks
        elif cfg.refine.stop_evidence and state.executed is not None \
                and state.executed.count > 0:
            ev = refine_mod.stop_evidence(ev, w.collisions[0], state.executed,
                                          self.stop_config, w.q_weights)
            target = refine_mod.accumulated_with_stops
        b, stats = refine_mod.resample_move(state.belief, key=key, evidence=ev,
                                            collision=w.collisions[0], spec=w.spec,
                                            config=cfg.refine, log_likelihood=target)
        return dataclasses.replace(state, belief=b, moved=stats)

    def look_again(self, before: sensing.DepthView, after: sensing.DepthView,
                   state: LoopState, *, key: Array) -> motion_mod.MotionEstimate:
        """Did the object move between the view the belief rests on (``before``) and a new
        one (``after``)? ``nbpe.motion.detect_motion`` with the belief's best pose's centroid
        as the reference point and the grid box as the region of interest."""
        w = self.world
        centre = jnp.asarray(w.symmetries[0].center, jnp.float32)
        best = belief_mod.best_pose(state.belief)
        ref = se3.pose_apply(best, centre[None])[0]
        lower = jnp.asarray(w.spec.lower, jnp.float32)
        upper = jnp.asarray(w.spec.upper, jnp.float32)
        return motion_mod.detect_motion(before, after, key=key, config=self.config.look_again,
                                        reference=ref, lower=lower, upper=upper)

    def search_turn(self, state: LoopState, view: sensing.DepthView | None, estimate: Any,
                    actions: list[Actions], stops: list[tuple[int, float | None]], *,
                    key: Array, signatures: list[Any] | None = None
                    ) -> turn_search_mod.TurnSearchResult:
        """The reported ``estimate [7]`` refined by ``nbpe.turn_search.search_turn`` with
        ``EpisodeConfig.turn_search``: turned about the vertical (no further than the
        belief's rotation spread allows), each turn scored by the view's eq. 1 (``view``,
        subsample ``key``; ``None``: no view term), the current grid and physics' replays of
        the executed ``actions`` against their observed ``stops`` (``(stop_time,
        stop_progress)`` each; those since the belief was last built) and, where measured,
        their stop ``signatures`` (``Outcome.signature``). With ``TurnSearch.modes > 1`` the
        belief's other modes are searched too (``nbpe.turn_search.other_modes``) and the best
        reported (``choose_mode``)."""
        cfg = self.config
        if cfg.turn_search is None:
            raise ValueError("Pipeline.search_turn needs EpisodeConfig.turn_search (it is None)")
        search = cfg.turn_search
        w = self.world
        view_ev = None if view is None else refine_mod.view_evidence(
            w.surfaces[0], view, key=key, config=cfg.prior_config())
        ev = refine_mod.evidence(view_ev, state.log_odds, w.collisions[0], w.spec, cfg.sensor)
        spread = belief_mod.pose_spread(state.belief, w.symmetries[0])

        def search_from(pose: Any) -> turn_search_mod.TurnSearchResult:
            return turn_search_mod.search_turn(
                pose, model=w.model, geom=w.geom, params=w.params, actions=actions,
                stops=stops, symmetry=w.symmetries[0], evidence=ev,
                spread_deg=float(spread.rotation_deg), config=search, exec_config=cfg.execute,
                signatures=signatures)

        first = search_from(estimate)
        if search.modes <= 1 or first.skipped is not None:
            return first
        others = turn_search_mod.other_modes(state.belief.poses, state.belief.log_w, estimate,
                                             w.symmetries[0], config=search)
        return turn_search_mod.choose_mode([first] + [search_from(p) for p in others],
                                           config=search)

    def settle(self, estimate: Any) -> resting_mod.SettledPose:
        """The reported ``estimate [7]`` settled on the table top (``GainConfig.table_z``) by
        ``nbpe.resting.settle_pose`` with ``EpisodeConfig.rest`` (left as it is, with the
        reason, where the table is not modelled)."""
        cfg = self.config
        if cfg.rest is None:
            raise ValueError("Pipeline.settle needs EpisodeConfig.rest (it is None)")
        est = np.asarray(estimate, np.float64)
        if cfg.gain.table_z is None:
            return resting_mod.SettledPose(est, False, float("nan"), float("nan"),
                                           "no table modelled (GainConfig.table_z is None)")
        return resting_mod.settle_pose(est, self.world.shapes[0].mesh,
                                       table_z=float(cfg.gain.table_z), config=cfg.rest)

    def relocalise(self, state: LoopState, view: sensing.DepthView,
                   motion: motion_mod.MotionEstimate, *, key: Array) -> LoopState:
        """The state after a detected motion, from the new ``view``
        (``nbpe.motion.relocalise`` with ``EpisodeConfig.look_again.relocalise``): the grid
        from the new view alone, and the belief built again (``"reset"``, ``key``), moved
        by ``motion`` with its weights kept (``"transport"``), or half moved and half built
        again, weighed by the new view (``"mixture"``)."""
        cfg = self.config
        w = self.world
        if cfg.look_again is None or cfg.look_again.relocalise == "reset":
            return self.observe(view, key=key)
        rel = motion_mod.relocalise(view, w.surfaces[0], w.collisions[0], w.spec, key=key,
                                    mode=cfg.look_again.relocalise, belief=state.belief,
                                    motion=motion,
                                    prior_config=cfg.prior_config(), sensor=cfg.sensor,
                                    prune_threshold=cfg.prune_threshold)
        if rel.mode == "reset":  # not registered, or the new view contradicts every hypothesis
            return self.initial_state(view, rel.log_odds, key=key)
        new = LoopState(belief=rel.belief, log_odds=rel.log_odds)
        if cfg.refine is None:
            return new
        ev = refine_mod.view_evidence(w.surfaces[0], view, key=jax.random.fold_in(key, 1),
                                      config=cfg.prior_config())
        return self.move(dataclasses.replace(new, view=ev), key=jax.random.fold_in(key, 2))

    # ---------------------------------------------------------------- plan

    def candidates(self, belief: Belief, log_odds: Array, *, key: Array,
                   n: int | None = None) -> Actions:
        """``[A, ...]`` candidate actions aimed where the belief's hypotheses disagree."""
        w = self.world
        post = belief_mod.occupancy_posterior(belief, log_odds)
        return actions_mod.sample_candidates(
            w.geom, w.params, key=key, n=self.config.n_candidates if n is None else n,
            posterior=post, measured_log_odds=log_odds, spec=w.spec,
            config=self.config.action_config())

    def modes(self, belief: Belief) -> belief_mod.Modes | None:
        """The belief's modes the planner tells apart (``EpisodeConfig.mode_planning``);
        ``None`` without it."""
        planning = self.config.mode_planning
        if planning is None:
            return None
        return belief_mod.mode_labels(belief.poses, belief.log_w, self.world.symmetries[0],
                                      planning.split)

    def score(self, belief: Belief, log_odds: Array, candidates: Actions, *,
              modes: belief_mod.Modes | None = None) -> gain.GainResult:
        """Eqs. 8-19 for every candidate (one compiled, chunked call); with ``modes`` also
        each candidate's information about the mode (``GainResult.mode_gain``)."""
        return self.scorer(belief, log_odds, candidates, modes=self._one_hot(modes))

    def _one_hot(self, modes: belief_mod.Modes | None) -> np.ndarray | None:
        if modes is None:
            return None
        return modes.one_hot(self.config.mode_planning.split.max_modes)

    def plan(self, state: LoopState, *, key: Array, choice_key: Array | None = None) -> Plan:
        """Sample candidates (``key``), score them and choose one by the configured planner
        (``choice_key``: the random planner's draw)."""
        t0 = time.perf_counter()
        cands = self.candidates(state.belief, state.log_odds, key=key)
        modes = self.modes(state.belief)
        jax.block_until_ready(cands)
        t1 = time.perf_counter()
        res = self.score(state.belief, state.log_odds, cands, modes=modes)
        index = choose(res, cands, self.config.planner,
                       key=choice_key if choice_key is not None else key)
        jax.block_until_ready(res)
        timings = {"candidates_s": t1 - t0, "scoring_s": time.perf_counter() - t1}
        if self.config.sdf_planning is not None and self.config.planner == "information_gain":
            t2 = time.perf_counter()
            res, index = self._sdf_rescored(state.belief, state.log_odds, cands, res, index,
                                            modes)
            timings["sdf_planning_s"] = time.perf_counter() - t2
        physics = None
        planning = self.config.physics_planning
        if planning is not None and self.config.planner == "information_gain":
            t2 = time.perf_counter()
            index, physics = self._physics_rerank(state.belief, cands, res, index, planning)
            timings["physics_planning_s"] = time.perf_counter() - t2
        plan = Plan(candidates=cands, scores=res, index=index,
                    action=jax.tree.map(lambda x: x[index], cands),
                    n_valid=int(np.sum(np.asarray(res.valid))), timings=timings,
                    physics=physics, modes=modes)
        if self.config.push_check is not None and plan.n_valid > 0:
            t3 = time.perf_counter()
            plan = self._push_checked(state.belief, plan, self.config.push_check)
            plan.timings["push_check_s"] = time.perf_counter() - t3
        return plan

    def _push_checked(self, belief: Belief, plan: Plan,
                      check: physics_check.PushCheck) -> Plan:
        """The first of the planner's choices (``plan``, then :meth:`without`) that the push
        check lets through (``nbpe.physics_check.PushCheck``); the last one tried if none."""
        w = self.world
        refused = 0
        while refused < check.tries - 1:
            if not physics_check.push_refused(belief, w.model, w.geom, w.params, plan.action,
                                              config=check, exec_config=self.config.execute):
                break
            nxt = self.without(plan, plan.index)
            if nxt.n_valid == 0:
                break
            plan, refused = nxt, refused + 1
        return dataclasses.replace(plan, push_refused=plan.push_refused + refused)

    def sdf_stops(self, belief: Belief, cands: Actions) -> np.ndarray:
        """``[A, H]`` each hypothesis' stop for each of ``cands`` by the cell-free stop
        (``nbpe.sdf.first_touch`` in ``EpisodeConfig.sdf_planning``'s sphere model, every
        sphere rigid; the table's stop is the scorer's)."""
        if self.sdf_field is None:
            raise ValueError("EpisodeConfig.sdf_planning is off")
        return np.asarray(sdf.sweep_first_touch(
            self.sdf_field, self.sdf_geom, self.world.params, cands, belief.poses,
            jnp.float32(self.config.sdf_planning.margin)))

    def _sdf_rescored(self, belief: Belief, log_odds: Array, cands: Actions,
                      res: gain.GainResult, index: int,
                      modes: belief_mod.Modes | None = None) -> tuple[gain.GainResult, int]:
        """``res`` with the fields' best ``sdf_planning.candidates`` valid candidates scored
        again under the cell-free stop (their rows replaced), and the best of those; ``res``
        and ``index`` as they are when no candidate is valid."""
        k = self.config.sdf_planning.candidates
        order = _best_valid(res, k)
        if order.size == 0:
            return res, index
        padded = np.resize(order, k)  # a static size: the first ones repeated
        top = jax.tree.map(lambda x: np.asarray(x)[padded], cands)
        again = self.scorer(belief, log_odds, top, valid=np.asarray(res.valid)[padded],
                            stop=self.sdf_stops(belief, top), modes=self._one_hot(modes))
        n = order.size
        rows = {f: np.asarray(getattr(res, f)).copy() for f in _ROW_FIELDS
                if getattr(res, f) is not None}
        for f, arr in rows.items():
            arr[order] = np.asarray(getattr(again, f))[:n]
        mine = rows["score"][order]
        best = int(order[int(np.argmax(mine))] if np.isfinite(mine).any()
                   else np.argmax(rows["score"]))
        out = replace(res, **{f: jnp.asarray(v) for f, v in rows.items()},
                      best=jnp.asarray(best, jnp.int32))
        return out, best

    def _physics_rerank(self, belief: Belief, cands: Actions, res: gain.GainResult,
                        index: int, planning: physics_check.PhysicsPlanning
                        ) -> tuple[int, dict[str, np.ndarray] | None]:
        """The best of the fast model's ``planning.candidates`` best valid candidates by the
        physics check's expected information (``nbpe.physics_check.PhysicsPlanning``);
        ``index`` (eq. 19's choice) where no replayed candidate promises any."""
        order = _best_valid(res, planning.candidates)
        if order.size == 0 or not np.any(np.isfinite(np.asarray(belief.log_w))):
            return index, None
        w = self.world
        check = self.config.physics_check or physics_check.PhysicsCheck()
        gains, stops, checked = physics_check.physics_gains(
            belief, w.model, w.geom, w.params, jax.tree.map(lambda x: np.asarray(x)[order],
                                                            cands),
            planning=planning, config=check, exec_config=self.config.execute)
        physics = {"candidates": order, "gain": gains, "stops": stops, "checked": checked}
        if float(gains.max()) <= 1e-6:
            return index, physics
        return int(order[int(np.argmax(gains))]), physics

    # ---------------------------------------------------------------- execute

    def execute(self, plan: Plan, data: mujoco.MjData, *, key: Array | None = None,
                refuse_blocked: bool = True) -> execute.ExecutionResult:
        """Run the chosen action in MuJoCo (the stand-in robot) from the state ``data``, which
        is advanced in place; ``Outcome.from_execution`` gives what ``update`` reads.

        Raises ``nbpe.execute.StartBlocked`` (``data`` untouched) when the robot's start of
        the action penetrates the object (the candidate checks see only the measured
        occupancy, and the arm's links are not in the hand's sphere model); :meth:`without`
        gives the plan's next choice. ``refuse_blocked=False`` runs it anyway."""
        w = self.world
        return execute.execute_action(w.model, data, w.geom, w.params, plan.action,
                                      config=self.config.execute, key=key,
                                      refuse_blocked=refuse_blocked)

    def without(self, plan: Plan, index: int) -> Plan:
        """``plan`` with candidate ``index`` made invalid and the planner's next choice
        (:func:`choose` on the rest; the physics re-ranking's next best where it replayed one
        with a positive gain; for the random planner the first valid one left, itself a
        random draw); ``plan.n_valid`` is then 0 if none is left. No push check: see
        :meth:`next_choice`."""
        valid = np.asarray(plan.scores.valid).copy()
        valid[index] = False
        score = np.where(valid, np.asarray(plan.scores.score), -np.inf)
        res = replace(plan.scores, valid=jnp.asarray(valid),
                      score=jnp.asarray(score, jnp.float32),
                      best=jnp.asarray(int(np.argmax(score)), jnp.int32))
        physics = plan.physics
        if self.config.planner == "random":
            pool = np.flatnonzero(valid)
            new = int(pool[0]) if pool.size else 0
        else:
            # (the key is read by the random planner only)
            new = choose(res, plan.candidates, self.config.planner, key=jax.random.key(0))
        if physics is not None:
            keep = valid[physics["candidates"]]
            physics = {k: (v[keep] if k != "checked" else v) for k, v in physics.items()}
            if physics["gain"].size and float(physics["gain"].max()) > 1e-6:
                new = int(physics["candidates"][int(np.argmax(physics["gain"]))])
        return dataclasses.replace(plan, scores=res, index=new,
                                   action=jax.tree.map(lambda x: x[new], plan.candidates),
                                   n_valid=int(valid.sum()), physics=physics)

    def next_choice(self, state: LoopState, plan: Plan) -> Plan:
        """The choice after ``plan``'s (its candidate refused, e.g. a blocked start): the
        planner's next one (:meth:`without`), through the push check as :meth:`plan`'s own
        choice is (``EpisodeConfig.push_check``)."""
        nxt = self.without(plan, plan.index)
        if self.config.push_check is None or nxt.n_valid == 0:
            return nxt
        return self._push_checked(state.belief, nxt, self.config.push_check)

    # ---------------------------------------------------------------- update

    def measured_sweep(self, action: Actions, outcome: Outcome) -> Sweep:
        """The robot's sweep along the measured joints up to the stop, in the geometry of the
        hand that ran them (``EpisodeConfig.measured_sweep``)."""
        return self.config.measured_sweep(self.world.geom, self.world.params, action, outcome)

    def bayes_update(self, state: LoopState, plan: Plan, outcome: Outcome, *,
                     sweep: Sweep | None = None) -> LoopState:
        """Bayes update (eqs. 8-9) by the measured free space (and, with
        ``free_space_and_contact``, the stop; with ``EpisodeConfig.physics_check``, the stop
        against physics' replay at the heaviest hypotheses, ``nbpe.physics_check``), then
        pruning; the particles do not move.
        ``sweep``: :meth:`measured_sweep` of this plan and outcome, if the caller has it
        already. Raises ``ValueError`` for an outcome that does not fit the plan."""
        outcome.check(plan.action, int(np.shape(self.world.params.E)[0]))
        if sweep is None:
            sweep = self.measured_sweep(plan.action, outcome)
        b, log_odds = gain.update_belief(state.belief, state.log_odds, sweep, outcome.stop_time,
                                         self.world.spec, self.update_config,
                                         predicted_stop=plan.predicted_stop,
                                         primitive=plan.action.primitive,
                                         points=self.world.collisions[0].points
                                         if self.config.free_space_test == "surface"
                                         else None)
        checked = None
        if self.config.physics_check is not None and np.any(np.isfinite(np.asarray(b.log_w))):
            w = self.world
            b, checked = physics_check.check_outcome(
                b, w.model, w.geom, w.params, plan.action, int(outcome.stop_time),
                config=self.config.physics_check, exec_config=self.config.execute,
                observed_progress=outcome.stop_progress, observed_signature=outcome.signature)
        checks = state.checks
        if checked is not None and self.config.refine is not None \
                and self.config.refine.check_evidence:
            if checks is None:
                pc = self.config.physics_check
                checks = checked_evidence.CheckedHistory.empty(
                    self.config.max_actions,
                    max(self.config.n_hypotheses, int(np.shape(b.log_w)[0]))
                    if pc.unchecked == "kinematic" else pc.top_k)
            checks = checks.append(np.asarray(b.poses)[checked.scored],
                                   checked.log_lik[checked.scored])
        b = belief_mod.prune(b, threshold=self.config.prune_threshold)
        executed = state.executed
        if self.config.refine is not None and self.config.refine.stop_evidence \
                and not self.config.refine.check_evidence:
            w = self.world
            planned = self.config.planner_sweep_fn()(w.geom, w.params, plan.action)
            if executed is None:
                executed = refine_mod.ExecutedActions.empty(planned, self.config.max_actions)
            executed = executed.append(planned, int(outcome.stop_time),
                                       int(plan.action.primitive))
        return dataclasses.replace(state, belief=b, log_odds=log_odds, moved=None,
                                   checked=checked, executed=executed, checks=checks)

    def update(self, state: LoopState, plan: Plan, outcome: Outcome, *,
               key: Array | None = None) -> LoopState:
        """:meth:`bayes_update`, then (``EpisodeConfig.refine`` with ``after_updates``)
        :meth:`move` with ``key``. Check the result with ``nbpe.belief.check_belief``: every
        hypothesis may be contradicted (a collapsed belief is not moved)."""
        new = self.bayes_update(state, plan, outcome)
        if self.config.refine is None or not self.config.refine.after_updates:
            return new
        if key is None:
            raise ValueError("Pipeline.update needs key= when EpisodeConfig.refine is set "
                             "(the resample-move's draws)")
        if not bool(np.any(np.isfinite(np.asarray(new.belief.log_w)))):
            return new
        return self.move(new, key=key)


PLANNERS = ("information_gain", "random", "touch_only", "ignore_stop")


def choose(result: gain.GainResult, candidates: Actions, planner: str, *, key: Array) -> int:
    """Index of the candidate a planner executes: ``"information_gain"`` and ``"touch_only"``
    take eq. 19's argmax (the latter's scores come from its own measurement model),
    ``"random"`` a uniform valid candidate (``key``), ``"ignore_stop"`` the largest gain of the
    never-stopping outcome alone. Valid: ``result.valid`` (the scorer's checks too)."""
    valid = np.asarray(result.valid)
    if planner == "random":
        idx = np.flatnonzero(valid)
        if idx.size == 0:
            return 0
        return int(idx[int(jax.random.randint(key, (), 0, idx.size))])
    if planner == "ignore_stop":
        never = np.where(valid, np.asarray(result.kl)[:, -1], -np.inf)
        return int(np.argmax(never))
    return int(result.best)
