"""The closed loop: sense, believe, plan, act, update, repeat (paper §I, §III, §IV-V).

    depth view -> occupancy grid -> prior belief (eq. 1) -> occupancy reweighting (eqs. 2-3)
    -> [ occupancy posterior (eqs. 4-5) -> candidate actions -> expected gain (eqs. 8-19)
         -> execute the best in physics (eqs. 10-11) -> update belief and grid (eqs. 8-9) ]*
    until the entropy of the belief is below a threshold or ``max_actions`` were executed.

What the robot knows after an action: the physics moves the true object when the hand pushes
it. With ``EpisodeConfig.look_again`` (the default) the camera looks again after every action
and ``nbpe.motion.detect_motion`` compares the new view with the one the belief rests on; a
detected motion rebuilds the belief from the new view, since the grid and the swept free
space describe where the object was. Pose errors are taken against where the object is at
each snapshot (``metrics.json`` also has the measured displacement of every action).
"""

from __future__ import annotations

import dataclasses
import platform as _platform
import time
from typing import Any, Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from nbpe import actions as actions_mod
from nbpe import belief as belief_mod
from nbpe import execute, gain, occupancy, prior, robot, se3
from nbpe import gentle as gentle_mod
from nbpe import motion as motion_mod
from nbpe import physics_check as physics_check_mod
from nbpe import refine as refine_mod
from nbpe import resting as resting_mod
from nbpe import scene as scene_mod
from nbpe import sdf as sdf_mod
from nbpe import turn_search as turn_search_mod
from nbpe import view_fit as view_fit_mod
from nbpe.pipeline import PLANNERS, Outcome, Pipeline, realised_gain
from nbpe.progress import Stages

Array = jax.Array


FINGER_STOPS = ("touch", "joint_offset")
ESTIMATORS = ("best", "densest", "mode_mean")


_SMALL_SPHERE = 0.01  # m: the SoftHand's phalanx spheres are 8-10 mm, its palm and wrist 15-20 mm


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Sizes and thresholds of one episode (hashable; every field has a working default).

    Attributes:
      n_hypotheses: pose hypotheses ``H`` (= prior chains).
      n_points: model surface points ``P``.
      n_candidates: candidate actions ``A`` scored per planning step.
      n_waypoints: waypoints ``T`` per action.
      prior_steps: annealing steps per prior chain.
      max_actions: most actions executed.
      entropy_threshold: stop once the belief's entropy (nats) is below this.
      prune_threshold: hypotheses below this fraction of the best weight are pruned (§IV).
      collision_scale: the collision model's scale (paper §IV: 0.95).
      measurement: measurement model of planner and update (see ``nbpe.gain``).
      planner: how the action is chosen among the valid candidates (the ablations of the paper's
        announced experiments): ``"information_gain"`` (eq. 19), ``"random"``, ``"touch_only"``
        (values only what the stop reveals, the next-best-touch view of Hebert et al. 2013: the
        contact measurement model with uninformative free space, beta = 0.5), or
        ``"ignore_stop"`` (assumes every action runs to its end: the gain of the
        never-stopping outcome alone).
      primitives: the primitives candidates may use (``nbpe.actions.PRIMITIVES``); the robot
        must offer each (``nbpe.robot.RobotDescription.primitives``).
      robot: path of the robot's MJCF (``None``: the built-in arm + SoftHand); another robot
        follows the conventions of ``nbpe.robot.description`` (``nbpe.robot_file`` checks it).
      hand: ``"soft"`` (the SoftHand) or ``"rigid"``, the same hand made rigid for the
        compliance ablation: in physics its finger joints cannot deflect under contact
        (``nbpe.robot.stiffen_hand``: joint stiffness, damping, armature and the synergy motor
        scaled by ``nbpe.robot.RIGID_HAND_FACTOR``, so the same synergy closure), and the
        planner's fast model treats every hand sphere as rigid (``robot.sweep(...,
        rigid_hand=True)``): a touch anywhere stops on the wrench threshold, like a rigid
        gripper with an F/T sensor, and every swept cell before the stop is free space.
      finger_stop: when the planner's fast model predicts that a compliant finger's contact
        stops the action. ``"touch"`` (default): at its first touch, as for a rigid link,
        which is what the executor does at its default thresholds: a finger touch trips the
        wrench rule (eq. 11) before its joint offset (eq. 10) reaches ``q_thres``
        (``experiments/calibrate_thresholds.py`` measures this). ``"joint_offset"``: the
        paper's eqs. 10-13 (fingers touch, deflect by eq. 12 and stop the action only once the
        offset exceeds ``q_thres``); only the rigid links' cells are then free-space evidence
        (``GainConfig.free_space_from``). ``hand = "rigid"`` always stops on touch.
      sphere_margin: grows every sphere of the planner's hand model by this much (m) for
        predicting the stop (``GainConfig.contact_margin``), not for the free space: the
        planner's predicted free space and the measured sweep the update reads keep the exact
        (inscribed) spheres, so the surface the hand stopped at is never declared free. The
        spheres are inscribed in the hand's collision geoms, so without a margin they touch
        later than the hand does (``experiments/validate_stop_model.py`` measures the lateness
        and the agreement per margin). Default 5 mm: the stops then agree with physics
        within half a waypoint on average, and in the closed loop the observed stop falls
        outside every hypothesis' predicted window far less often
        (``experiments/results/evaluate/README.md``, session 7); ``0``: the inscribed
        spheres. The gain's stencil grows to ``GainConfig.max_radius + sphere_margin``.
      free_space_margin: shrinks every sphere of the measured sweep by this much (m) for the
        free space the update writes (eqs. 8-9): a cell is measured free when its centre lies
        within a sphere, but the object's surface may lie anywhere in the cell (up to half a
        diagonal, 4.3 mm of a 5 mm cell, from its centre), so a path that passes a few mm from
        the true surface can declare free the cells the surface is in, and one completed
        action then takes the weight from the hypotheses nearest the truth. ``0``: the exact
        (inscribed) spheres.
      free_space_test: where the update tests a hypothesis against the measured free space.
        ``"cells"``: a hypothesis' cell counts as swept when the cell's centre lies within a
        sphere of the measured sweep (the grid's own test, the scorer's). ``"surface"``: only
        when one of the hypothesis' own model points in that cell does
        (``nbpe.gain.update_belief(points=...)``), so a path that passes a few mm from a
        hypothesis' surface does not count against it; the grid and the planner keep the
        cell test.
      contact_window: ``GainConfig.contact_window`` of ``free_space_and_contact``: how many
        waypoints the observed stop may lie from a hypothesis' predicted one and still count
        as its contact.
      success_position: position error (m) that counts as "pose known".
      success_rotation_deg: rotation error (degrees) that counts as "pose known".
      sensor: the occupancy sensor model (eqs. 2-3, 9) of the view, the prior's reweighting,
        the planner and the update.
      prior: the prior sampler's hyperparameters (``nbpe.prior.PriorConfig``); its chain and
        step counts come from ``n_hypotheses`` and ``prior_steps`` (leave them at their
        defaults there). :meth:`prior_config` is the sampler's full configuration.
      actions: the primitives' and the candidate sampler's settings
        (``nbpe.actions.ActionConfig``); ``n_waypoints`` and ``primitives`` come from here.
        :meth:`action_config`. The loop's default sweeps: 8 draws of (approach, roll, aimed
        hand point) per target, the hand that sweeps the most disagreement kept, and 4x the
        candidates built so that ``n_candidates`` valid ones are scored
        (``ActionConfig(sweep_directions=8, oversample=4)``; the plain sampler,
        ``ActionConfig()``, aims the tool point from one random direction).
      gain: the scorer's settings (``nbpe.gain.GainConfig``); ``measurement``,
        ``contact_window``, ``sensor`` come from here, ``q_thres`` from ``execute`` and the
        stencil from the robot's geometry. :meth:`gain_config`.
      refine: resample-move after the prior and (``RefineConfig.after_updates``) after
        every update
        (``nbpe.refine.RefineConfig``: MH moves under the view's eq. 1 score and the current
        grid's occupancy evidence), so the estimate can get finer than the prior's particles;
        ``None``: the paper's loop (the particles never move).
      look_again: after each action the camera looks again and
        ``nbpe.motion.detect_motion`` compares the new view with the one the belief rests on;
        a detected motion rebuilds the belief from the new view (the grid and the swept free
        space describe where the object was). ``None``: the paper's loop (no second look).
      spread_stop: stop once the belief's pose spread (``nbpe.belief.pose_spread``, modulo
        the object's symmetries) is below both bounds (``nbpe.belief.SpreadCriterion``);
        ``None``: the entropy threshold alone. Either criterion stops the loop.
      estimator: the pose the episode reports (:func:`estimate`): the heaviest hypothesis
        (``"best"``) or the centre of the heaviest 5 mm / 5 deg ball of hypotheses
        (``"densest"``), which a flat belief does not hand to one outlying particle, or the
        weighted mean of the heaviest 1 cm / 15 deg mode (``"mode_mean"``, the default), finer
        than the particles once the evidence has gathered the weight there (why it is the
        default: ``experiments/results/evaluate/README.md``, session 6).
      turn_search: once the loop has ended, the reported estimate turned about the vertical
        through its centroid, each turn scored by the view and by physics' replays of every
        executed action at the physics step, and the estimate moved to the posterior mean
        turn of its mode (``nbpe.turn_search.TurnSearch``, on by default): finer than the
        particles, which after a few actions lie a few degrees apart (why it is the default:
        ``experiments/results/evaluate/README.md``, session 11). ``None``: the estimator's
        pose.
      rest: the object rests on the known table on one of its stable faces, while the
        prior's 6-DoF hypotheses come out tilted by a few degrees, which the view and the
        touches barely see (``nbpe.resting``): once the loop has ended, before the turn
        search, the reported estimate is settled on the table (turned by the least rotation
        that puts its nearest stable face down, then set on the table top), and with
        ``RestConfig(hypotheses=True)`` so are the prior's hypotheses before they are
        weighed. On by default, the estimate alone (why:
        ``experiments/results/evaluate/README.md``, session 15). ``None``: neither.
      view_fit: a stop rule stops the loop only while the object model explains the view at
        the estimate (``nbpe.view_fit``: at most a small fraction of the object's view points
        far from the model's surface there); otherwise the loop goes on, and the result's
        ``view_fit`` says that the model does not explain the view. Why: a mesh that is not
        the object (session 22: an L bracket's convex hull simulated, the L modelled) made the
        belief confident in a wrong pose in 5 of 10 seeds. ``None``: the stop rules alone.
      physics_check: after each action, replay it in the executor's physics at the belief's
        heaviest hypotheses and weigh each by whether physics' stop there agrees with the
        observed one, and where the hand was pushed at the stop (the wrench's and joints'
        direction, ``Outcome.signature``) with the observed direction
        (``nbpe.physics_check.PhysicsCheck``); the update's fast-model evidence is then the
        swept free space alone. ``None``: the configured ``measurement`` alone.
      physics_planning: replay the planner's best candidates in the executor's physics at the
        heaviest hypotheses and execute the one whose stops the check will find most
        informative (``nbpe.physics_check.PhysicsPlanning``; with the information-gain
        planner). ``None``: eq. 19's argmax of the fast model.
      view_free_space: weigh the prior's hypotheses by the view's free space at its pixels:
        ``-nats`` per model point nearer to the camera than the surface it measured there
        (``nbpe.belief.ViewFreeSpace``, ``reweight_by_view``; why it is on:
        ``experiments/results/evaluate/README.md``, session 25); ``None``: the grid's free
        space alone (eqs. 2-3).
      mode_planning: add each candidate's expected information about the belief's mode to
        its score (``nbpe.gain.ModePlanning``: the belief split into modes before each plan,
        ``GainConfig.mode_weight``); ``None``: eq. 19's score.
      sdf_planning: score the fast model's best candidates again with each hypothesis' stop
        from the object's signed distance field, in a sphere model that covers the hand and
        the arm's links nearest the wrist (``nbpe.sdf.SdfPlanning``; with the
        information-gain planner, before ``physics_planning``). ``None``: the fields' stops.
      push_check: replay the chosen action at the heaviest hypotheses before running it and
        take the next choice while it would move the object more than a few mm there
        (``nbpe.physics_check.PushCheck``; on by default: with the 5 mm contact margin a
        grasp closing round the hidden handle dragged the mug 26 mm in one of 20 default
        seeds); ``None``: no check.
      max_blocked_starts: candidates tried per action when the robot's start of the chosen
        one penetrates the object (``nbpe.execute.StartBlocked``: the arm would run into it on
        its way there); the episode ends when as many were refused.
      execute: the executor's controller and stopping-rule settings
        (``nbpe.execute.ExecConfig``): the one source of the thresholds of eqs. 10-11, which
        the planner's fast model uses too.
      gentle: how the wrench threshold follows the object (``nbpe.gentle.GentleConfig``): set
        once per episode below the least force that slides or tips the scene's objects
        (``execute.wrench_threshold`` is then its upper bound); ``None``: the fixed threshold.

    Each value has one source: a field of a sub-config that the episode sets (listed above)
    must be left at its default there; ``ValueError`` otherwise.
    """

    n_hypotheses: int = 256
    n_points: int = 300
    n_candidates: int = 512
    n_waypoints: int = 32
    prior_steps: int = 200
    max_actions: int = 5
    entropy_threshold: float = 0.3
    prune_threshold: float = 1e-4
    collision_scale: float = 0.95
    measurement: Literal["free_space", "free_space_and_contact", "calibrated"] = "free_space"
    planner: Literal["information_gain", "random", "touch_only", "ignore_stop"] = \
        "information_gain"
    primitives: tuple[str, ...] = actions_mod.PRIMITIVES
    hand: Literal["soft", "rigid"] = "soft"
    robot: str | None = None
    finger_stop: Literal["touch", "joint_offset"] = "touch"
    contact_window: int = 0
    sphere_margin: float = 0.005
    free_space_margin: float = 0.0
    free_space_test: Literal["cells", "surface"] = "cells"
    success_position: float = 0.01
    success_rotation_deg: float = 15.0
    sensor: occupancy.SensorModel = occupancy.SensorModel()
    prior: prior.PriorConfig = prior.PriorConfig()
    actions: actions_mod.ActionConfig = actions_mod.ActionConfig(sweep_directions=8,
                                                                 oversample=4)
    gain: gain.GainConfig = gain.GainConfig()
    execute: execute.ExecConfig = execute.ExecConfig()
    gentle: gentle_mod.GentleConfig | None = gentle_mod.GentleConfig()
    refine: refine_mod.RefineConfig | None = None
    look_again: motion_mod.MotionConfig | None = motion_mod.MotionConfig()
    spread_stop: belief_mod.SpreadCriterion | None = belief_mod.SpreadCriterion()
    physics_check: physics_check_mod.PhysicsCheck | None = physics_check_mod.PhysicsCheck()
    view_free_space: belief_mod.ViewFreeSpace | None = belief_mod.ViewFreeSpace()
    physics_planning: physics_check_mod.PhysicsPlanning | None = None
    mode_planning: gain.ModePlanning | None = None
    sdf_planning: sdf_mod.SdfPlanning | None = None
    max_blocked_starts: int = 16
    push_check: physics_check_mod.PushCheck | None = physics_check_mod.PushCheck()
    estimator: Literal["best", "densest", "mode_mean"] = "mode_mean"
    turn_search: turn_search_mod.TurnSearch | None = turn_search_mod.TurnSearch()
    rest: resting_mod.RestConfig | None = resting_mod.RestConfig()
    view_fit: view_fit_mod.ViewFitCheck | None = view_fit_mod.ViewFitCheck()

    def __post_init__(self) -> None:
        for name in ("n_hypotheses", "n_points", "n_candidates", "n_waypoints", "prior_steps",
                     "max_actions", "max_blocked_starts"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"EpisodeConfig.{name} must be a positive integer, got {v!r}")
        if not 0.0 < self.collision_scale <= 1.0:
            raise ValueError(f"EpisodeConfig.collision_scale must lie in (0, 1], got "
                             f"{self.collision_scale}")
        if not 0.0 <= self.sphere_margin <= 0.02:
            raise ValueError(f"EpisodeConfig.sphere_margin must lie in [0, 0.02] m, got "
                             f"{self.sphere_margin}")
        if not 0.0 <= self.free_space_margin <= 0.01:
            raise ValueError(f"EpisodeConfig.free_space_margin must lie in [0, 0.01] m, got "
                             f"{self.free_space_margin}")
        if self.free_space_test not in ("cells", "surface"):
            raise ValueError(f"EpisodeConfig.free_space_test must be 'cells' or 'surface', "
                             f"got {self.free_space_test!r}")
        if not self.entropy_threshold >= 0:
            raise ValueError(f"EpisodeConfig.entropy_threshold must be >= 0, got "
                             f"{self.entropy_threshold}")
        if not 0.0 <= self.prune_threshold < 1.0:
            raise ValueError(f"EpisodeConfig.prune_threshold must lie in [0, 1), got "
                             f"{self.prune_threshold}")
        gain.GainConfig(measurement=self.measurement,  # validates the name and window
                        contact_window=self.contact_window,
                        outcome_model=self._outcome_model())
        if self.planner not in PLANNERS:
            raise ValueError(f"EpisodeConfig.planner must be one of {PLANNERS}, got "
                             f"{self.planner!r}")
        bad = [p for p in self.primitives if p not in actions_mod.PRIMITIVES]
        if bad or not self.primitives:
            raise ValueError(f"EpisodeConfig.primitives must be a non-empty subset of "
                             f"{actions_mod.PRIMITIVES}, got {self.primitives!r}")
        if self.finger_stop not in FINGER_STOPS:
            raise ValueError(f"EpisodeConfig.finger_stop must be one of {FINGER_STOPS}, got "
                             f"{self.finger_stop!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"EpisodeConfig.estimator must be one of {ESTIMATORS}, got "
                             f"{self.estimator!r}")
        if self.robot is not None and (not isinstance(self.robot, str) or not self.robot):
            raise ValueError(f"EpisodeConfig.robot must be None or an MJCF path, got "
                             f"{self.robot!r}")
        if self.hand not in robot.HANDS:
            raise ValueError(f"EpisodeConfig.hand must be one of {robot.HANDS}, got "
                             f"{self.hand!r}")
        for name, owned in _OWNED.items():
            _check_defaults(getattr(self, name), name, owned)

    def prior_config(self) -> prior.PriorConfig:
        """The prior sampler's configuration: ``prior`` with this episode's sizes."""
        return dataclasses.replace(self.prior, n_chains=self.n_hypotheses,
                                   n_steps=self.prior_steps)

    def _outcome_model(self) -> gain.OutcomeModel | None:
        """``gain.outcome_model``, else the shipped one for ``measurement="calibrated"``."""
        if self.gain.outcome_model is not None or self.measurement != "calibrated":
            return self.gain.outcome_model
        return gain.default_outcome_model(self.sphere_margin)

    def gain_config(self, geom: robot.RobotGeometry | None = None) -> gain.GainConfig:
        """The planner's model; its joint-offset threshold is the executor's. Given the
        robot's geometry, the stencil is sized to its largest sphere (+ margin), and the
        spheres up to 1 cm (+ margin; the SoftHand's phalanges, 65 of 89) get their own
        smaller one (``GainConfig.radius_classes``): the same fields, about half the raster
        work (the 2 cm stencil has 3x the cells). Without it, the default 2 cm (+ margin)."""
        max_radius = self.gain.max_radius + self.sphere_margin
        classes: tuple[tuple[float, int], ...] = ()
        if geom is not None:
            # 1 um of slack: a float32 radius a rounding step above its bound is still inside.
            radii = np.asarray(geom.sphere_radius, np.float64) + self.sphere_margin
            max_radius = float(radii.max()) + 1e-6
            small = _SMALL_SPHERE + self.sphere_margin + 1e-6
            if small < max_radius:
                classes = gain.radius_classes_for(radii, (small,))
        return dataclasses.replace(self.gain, measurement=self.measurement, sensor=self.sensor,
                                   q_thres=self.execute.q_thres,
                                   contact_window=self.contact_window, max_radius=max_radius,
                                   radius_classes=classes, contact_margin=self.sphere_margin,
                                   outcome_model=self._outcome_model(),
                                   mode_weight=0.0 if self.mode_planning is None
                                   else float(self.mode_planning.weight))

    def execution_model(self, scene: scene_mod.Scene) -> mujoco.MjModel:
        """The physics model the executor runs (the hand made rigid for ``hand="rigid"``)."""
        return execute.build_execution_model(
            scene, config=self.execute, robot_xml=self.robot,
            extras=robot.hand_extras(self.hand, robot_xml=self.robot))

    def planner_sweep_fn(self) -> robot.SweepModel:
        """``(geom, params, action_one) -> Sweep`` of the planner's fast model: every hand
        sphere counts as rigid (a touch stops) for the rigid hand and for
        ``finger_stop="touch"``."""
        return robot.SweepModel(rigid_hand=self.hand == "rigid" or self.finger_stop == "touch")

    def measured_sweep(self, geom: robot.RobotGeometry, params: robot.SynergyParams,
                       action_one: Any, result: execute.ExecutionResult) -> Any:
        """The sweep of the executed (measured) configurations, labelled like the hand that
        ran them (the executor labels it like the soft hand's nominal one), in the exact
        spheres (``sphere_margin`` grows only the planner's contact spheres), shrunk by
        ``free_space_margin``."""
        measured = execute.executed_sweep(geom, params, action_one, result)
        if self.free_space_margin > 0:
            radii = jnp.maximum(jnp.asarray(measured.radii) - self.free_space_margin, 0.0)
            measured = dataclasses.replace(measured, radii=radii.astype(measured.radii.dtype))
        return robot.rigid_hand_sweep(measured) if self.hand == "rigid" else measured

    def action_config(self) -> actions_mod.ActionConfig:
        """The candidate sampler's configuration: ``actions`` with this episode's waypoints and
        primitives, its table clearance at least ``sphere_margin``: paths are held that far
        above the table (``ActionConfig.hold_at_table``), so the stop model's table rule, which
        grows the spheres by the margin, does not predict a table stop the executor does not
        make."""
        return dataclasses.replace(
            self.actions, n_waypoints=self.n_waypoints, primitives=tuple(self.primitives),
            table_clearance=max(self.actions.table_clearance, self.sphere_margin))

    def planner_config(self, geom: robot.RobotGeometry | None = None) -> gain.GainConfig:
        """The scorer's model for the chosen planner (``geom``: see :meth:`gain_config`)."""
        cfg = self.gain_config(geom)
        if self.planner == "touch_only":
            return dataclasses.replace(cfg, measurement="free_space_and_contact",
                                       sensor=dataclasses.replace(cfg.sensor, beta=0.5))
        return cfg


# The fields of each sub-config that the episode sets itself (its one source of truth).
_OWNED: dict[str, tuple[str, ...]] = {
    "prior": ("n_chains", "n_steps"),
    "actions": ("n_waypoints", "primitives"),
    "gain": ("measurement", "contact_window", "sensor", "q_thres", "radius_classes",
             "contact_margin", "mode_weight"),
    "execute": (),
}


def _check_defaults(sub: Any, name: str, owned: tuple[str, ...]) -> None:
    """Refuse a sub-config that sets a value the episode owns (two sources of one value)."""
    defaults = type(sub)()
    for field in owned:
        if getattr(sub, field) != getattr(defaults, field):
            raise ValueError(f"EpisodeConfig.{name}.{field} is set by the episode; leave it at "
                             f"its default there and set the episode's own field instead")


# Sizes chosen by device: the CPU defaults finish ``nbpe run`` in minutes on 2 cores; on an
# accelerator the planner sweeps the sizes the paper's method is meant for.
# A = 512 on the CPU (128 before session 8): more candidates find the touches that tell the
# hidden feature's angle, for a fraction more time per episode (the physics check's replays
# dominate it); the measurement: experiments/results/evaluate/README.md, session 8.
_CPU_SIZES = dict(n_hypotheses=256, n_points=300, n_candidates=512, prior_steps=200)
_ACCEL_SIZES = dict(n_hypotheses=1024, n_points=500, n_candidates=4096, prior_steps=300)


def auto_config(*, backend: str | None = None, **overrides: Any) -> EpisodeConfig:
    """Default configuration for the current JAX backend (smaller on CPU), with overrides."""
    backend = backend or jax.default_backend()
    sizes = dict(_CPU_SIZES if backend == "cpu" else _ACCEL_SIZES)
    sizes.update(overrides)
    return EpisodeConfig(**sizes)


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """What happened in one planning + execution step (plain Python / numpy values);
    ``realised_gain`` is the Bayes update's (before any resample-move), ``ess_after`` the
    belief's at the end of the step, ``ess_before_move`` the update's (NaN without
    ``EpisodeConfig.refine``)."""

    index: int
    primitive: str
    expected_gain: float
    n_valid_candidates: int
    predicted_stop_distribution: list[float]
    stop_time: int
    stop_reason: str
    n_waypoints: int
    realised_gain: float
    entropy_before: float
    entropy_after: float
    ess_after: float
    position_error_after: float
    rotation_error_deg_after: float
    object_displacement: float
    object_rotation_deg: float
    wrist_path: np.ndarray
    timings: dict[str, float]
    hand_path: np.ndarray | None = None  # [T, S, 3] measured sweep's sphere centres (figures)
    sphere_radii: np.ndarray | None = None  # [S]
    predicted_stop: np.ndarray | None = None  # [H] each hypothesis' predicted stop waypoint
    ess_before_move: float = float("nan")
    motion_detected: bool | None = None
    motion_estimate: float = float("nan")
    # The physics check (EpisodeConfig.physics_check): weight of the replayed hypotheses and of
    # those whose replayed stop agreed with the observed one, before the check (NaN: none).
    physics_checked_mass: float = float("nan")
    physics_agreeing_mass: float = float("nan")
    # The check's own stop distribution before it weighed the hypotheses: each at its replayed
    # or kinematic stop ([T + 1]; None: no check, or nothing scored).
    checked_stop_distribution: list[float] | None = None
    # The physics re-ranking (EpisodeConfig.physics_planning): the check's expected information
    # of the chosen action (nats; NaN: no re-ranking).
    physics_expected_gain: float = float("nan")
    # Candidates refused before this one because the robot's start penetrated the object.
    blocked_starts: int = 0
    # Candidates the push check refused before this one (EpisodeConfig.push_check).
    push_refused: int = 0
    # EpisodeConfig.mode_planning: the chosen action's expected information about the
    # belief's mode, the Bayes update's realised one (nats) and the modes' weights before the
    # update (NaN / None without it).
    mode_gain_expected: float = float("nan")
    mode_gain_realised: float = float("nan")
    mode_mass: list[float] | None = None


@dataclasses.dataclass(frozen=True)
class BeliefSnapshot:
    """The belief at one moment (numpy): poses ``[H, 7]``, normalised log-weights ``[H]``; the
    estimate's error against the true pose modulo the object's symmetries (position at the
    object's centroid, m; rotation in degrees), the errors of every estimator (see
    :func:`estimate`) whichever the episode reports, and ``true_mass``: the belief's weight
    within the episode's success bounds of the object's pose at that moment, modulo its
    symmetries (``nbpe.belief.mass_within``; NaN when not computed)."""

    poses: np.ndarray
    log_w: np.ndarray
    entropy: float
    ess: float
    estimate: np.ndarray
    position_error: float
    rotation_error_deg: float
    position_spread: float = float("nan")
    rotation_spread_deg: float = float("nan")
    errors: dict = dataclasses.field(default_factory=dict)
    true_mass: float = float("nan")


@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    """Everything one episode produced, for metrics, figures and tests."""

    scene: scene_mod.Scene
    config: EpisodeConfig
    seed: int
    true_pose: np.ndarray
    final_object_pose: np.ndarray
    cloud: np.ndarray
    camera_origin: np.ndarray
    model_points: np.ndarray
    grid: occupancy.GridSpec
    occupancy_initial: np.ndarray
    occupancy_final: np.ndarray
    posterior_initial: np.ndarray
    posterior_final: np.ndarray
    snapshots: list[BeliefSnapshot]
    steps: list[StepRecord]
    termination: str
    timings: dict[str, float]
    integration_stats: dict[str, int]
    # EpisodeConfig.turn_search's refinement of the final estimate (None: off or not run).
    turn_search: turn_search_mod.TurnSearchResult | None = None
    # EpisodeConfig.rest's settling of the final estimate (None: off or not run).
    settled: resting_mod.SettledPose | None = None
    # How well the model explains the last view at the reported estimate (EpisodeConfig.
    # view_fit; None: off).
    view_fit: view_fit_mod.ViewFit | None = None

    @property
    def final(self) -> BeliefSnapshot:
        return self.snapshots[-1]

    def solved(self) -> bool:
        """Pose known: the estimate is within the success bounds of the initial true pose."""
        f = self.final
        return bool(f.position_error < self.config.success_position
                    and f.rotation_error_deg < self.config.success_rotation_deg)

    def summary(self) -> str:
        f0, f = self.snapshots[0], self.final
        text = (f"{len(self.steps)} action(s), entropy {f0.entropy:.2f} -> {f.entropy:.2f} "
                f"nats, pose error {f.position_error * 100:.2f} cm / "
                f"{f.rotation_error_deg:.1f} deg ({'solved' if self.solved() else 'not solved'}"
                f"; {self.termination})")
        if self.view_fit is not None and not self.view_fit.explained:
            text += (f"; the model does not explain the view at the estimate "
                     f"({self.view_fit.summary()}): is the mesh the object's?")
        if self.ambiguous():
            text += (f"; another mode of the belief explains the touches within "
                     f"{self.turn_search.mode_margin:.1f} nats of the estimate's: the pose may "
                     f"be that one (TurnSearch.modes)")
        return text

    def ambiguous(self) -> bool:
        """Whether the turn search over the belief's modes (``TurnSearch.modes > 1``) found
        another mode whose best turn scores within ``TurnSearch.switch_nats`` of the
        reported one: the executed actions do not tell the two apart."""
        search = self.config.turn_search
        return (search is not None and self.turn_search is not None
                and self.turn_search.mode_margin < search.switch_nats)


def _object_pose(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    body = model.body(scene_mod.OBJECT_BODY).id
    return np.concatenate([data.xpos[body], data.xquat[body]]).astype(np.float64)


def estimate(b: belief_mod.Belief, symmetry: se3.Symmetry,
             estimator: Literal["best", "densest", "mode_mean"] = "best") -> np.ndarray:
    """``[7]`` the belief's pose estimate: the heaviest hypothesis (``"best"``), the centre
    of the heaviest 5 mm / 5 deg ball (``"densest"``, ``nbpe.belief.densest_pose``) or the
    weighted mean of the heaviest 1 cm / 15 deg mode (``"mode_mean"``,
    ``nbpe.belief.mode_mean_pose``)."""
    if estimator == "densest":
        return np.asarray(belief_mod.densest_pose(b, symmetry)[0])
    if estimator == "mode_mean":
        return np.asarray(belief_mod.mode_mean_pose(b, symmetry))
    if estimator != "best":
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    return np.asarray(belief_mod.best_pose(b))


def snapshot(b: belief_mod.Belief, true_pose: np.ndarray, symmetry: se3.Symmetry, *,
             estimator: Literal["best", "densest", "mode_mean"] = "best",
             near: tuple[float, float] | None = None,
             refined: np.ndarray | None = None,
             settled: np.ndarray | None = None) -> BeliefSnapshot:
    """The belief now; the pose error of its :func:`estimate` is taken modulo the object's
    symmetries (a box turned over, a bottle turned about its axis are the same pose), the
    position at the centroid. ``near = (position m, rotation deg)``: also the weight within
    those bounds of ``true_pose`` (:attr:`BeliefSnapshot.true_mass`). ``refined [7]``: the
    estimator's pose refined by the turn search (``nbpe.turn_search``), then the reported
    estimate (``errors["turn_search"]``; the estimators' own errors are kept beside it).
    ``settled [7]``: the estimator's pose settled on the table (``nbpe.resting``;
    ``errors["settled"]``), the reported estimate where no ``refined`` is given."""
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    true = jnp.asarray(true_pose, jnp.float32)
    estimates = {name: estimate(b, symmetry, name) for name in ESTIMATORS}
    if settled is not None:
        estimates["settled"] = np.asarray(settled, np.float32)
        estimator = "settled"
    if refined is not None:
        estimates["turn_search"] = np.asarray(refined, np.float32)
        estimator = "turn_search"
    errors = {}
    for name, est in estimates.items():
        pos_err, rot_err = se3.pose_error_sym(true, jnp.asarray(est), symmetry)
        errors[name] = (float(pos_err), float(np.degrees(float(rot_err))))
    spread = belief_mod.pose_spread(b, symmetry)
    return BeliefSnapshot(
        poses=np.asarray(b.poses), log_w=np.asarray(b.log_w),
        entropy=float(belief_mod.entropy(b)), ess=float(belief_mod.effective_sample_size(b)),
        estimate=estimates[estimator], position_error=errors[estimator][0],
        rotation_error_deg=errors[estimator][1],
        position_spread=float(spread.position), rotation_spread_deg=float(spread.rotation_deg),
        errors=errors,
        true_mass=float("nan") if near is None else float(belief_mod.mass_within(
            b, true, symmetry, position=near[0], rotation_deg=near[1])),
    )


def known(config: EpisodeConfig, entropy: float, position_spread: float,
          rotation_spread_deg: float) -> str | None:
    """Why the loop may stop now (the pose is known), or ``None``: the weight entropy (nats)
    below ``entropy_threshold`` or the pose spread (``nbpe.belief.pose_spread``: position m,
    rotation deg) below ``spread_stop``. ``nbpe run``, ``nbpe plan`` and the evaluation share
    this one rule."""
    if entropy < config.entropy_threshold:
        return f"entropy below {config.entropy_threshold} nats"
    crit = config.spread_stop
    if crit is not None and crit.met(belief_mod.PoseSpread(position=position_spread,
                                                           rotation_deg=rotation_spread_deg)):
        return (f"pose spread below {crit.position * 1000:g} mm and {crit.rotation_deg:g} "
                "deg")
    return None


def episode_keys(seed: int) -> tuple[Array, Array, Array, Array]:
    """The episode's four streams: the view's noise, the prior's chains, the candidates of
    step ``k`` (``fold_in(k_plan, k)``) and the random planner's draw (``fold_in(k_choose,
    k)``)."""
    k_view, k_prior, k_plan, k_choose = jax.random.split(jax.random.key(seed), 4)
    return k_view, k_prior, k_plan, k_choose


def turn_search_key(seed: int) -> Array:
    """The PRNG key of the turn search's view subsample for ``seed`` (``nbpe run`` and
    ``nbpe update`` use the same one, so both report the same estimate)."""
    return jax.random.fold_in(episode_keys(seed)[0], 1 << 16)


def run_episode(scene: scene_mod.Scene, config: EpisodeConfig | None = None, *, seed: int = 0,
                progress: bool = True) -> EpisodeResult:
    """Run one episode on ``scene``; deterministic for a seed. See the module docstring."""
    config = config or auto_config()
    stages = Stages(enabled=progress)
    k_view, k_prior, k_plan, k_choose = episode_keys(seed)

    with stages("scene and models"):
        pipe = Pipeline.from_scene(scene, config, seed=seed)
        world = pipe.world
        data = world.new_data()
        true_pose = np.asarray(scene.object_pose, np.float64)

    with stages("depth view and occupancy grid"):
        view = pipe.capture(data, key=k_view)
        log_odds, stats = pipe.integrate(view)
        cloud = np.asarray(view.points)[np.asarray(view.valid)]

    with stages(f"prior belief ({config.n_hypotheses} chains)"):
        state = pipe.initial_state(view, log_odds, key=k_prior)
    posterior_initial = np.asarray(belief_mod.occupancy_posterior(state.belief, log_odds))
    occupancy_initial = np.asarray(log_odds)

    symmetry = world.symmetries[0]
    near = (config.success_position, config.success_rotation_deg)
    snapshots = [snapshot(state.belief, true_pose, symmetry, estimator=config.estimator,
                          near=near)]
    steps: list[StepRecord] = []
    # The actions and outcomes since the belief was last built (the turn search's evidence).
    executed: list[tuple[Any, Outcome]] = []
    termination = f"max_actions ({config.max_actions}) reached"

    def fit_of(pose: np.ndarray) -> view_fit_mod.ViewFit | None:
        if config.view_fit is None:
            return None
        pts = np.asarray(view.points)[np.asarray(view.valid)]
        return view_fit_mod.measure_view_fit(pts, pose, world.shapes[0], symmetry.center,
                                     check=config.view_fit)

    def stop_now() -> str | None:
        """A stop rule's reason, while the model explains the view at the estimate."""
        snap = snapshots[-1]
        why = known(config, snap.entropy, snap.position_spread, snap.rotation_spread_deg)
        if why is None:
            return None
        fit = fit_of(snapshots[-1].estimate)
        return why if fit is None or fit.explained else None

    for k in range(config.max_actions):
        why = stop_now()
        if why is not None:
            termination = why
            break
        with stages(f"action {k + 1}/{config.max_actions}: plan ({config.n_candidates} "
                    "candidates)"):
            plan = pipe.plan(state, key=jax.random.fold_in(k_plan, k),
                             choice_key=jax.random.fold_in(k_choose, k))
        timings = dict(plan.timings)
        if plan.n_valid == 0:
            termination = "no valid candidate action"
            break
        blocked = 0
        with stages(f"action {k + 1}: execute {plan.primitive}"):
            t0 = time.perf_counter()
            while True:
                try:
                    ex = pipe.execute(plan, data)
                    break
                except execute.StartBlocked:
                    # The robot's start would be inside the object: the next choice instead.
                    blocked += 1
                    plan = pipe.next_choice(state, plan)
                    if plan.n_valid == 0 or blocked >= config.max_blocked_starts:
                        ex = None
                        break
            timings["execute_s"] = time.perf_counter() - t0
        if ex is None:
            termination = (f"no candidate action could start ({blocked} started inside the "
                           "object)")
            break
        t0 = time.perf_counter()
        old_log_w = state.belief.log_w
        outcome = Outcome.from_execution(ex)
        executed.append((plan.action, outcome))
        measured = pipe.measured_sweep(plan.action, outcome)
        state = pipe.bayes_update(state, plan, outcome, sweep=measured)
        checked = state.checked
        timings["update_s"] = time.perf_counter() - t0
        collapsed = False
        try:
            belief_mod.check_belief(state.belief)
        except belief_mod.BeliefCollapsed:
            collapsed = True
        gained = 0.0 if collapsed else realised_gain(state.belief.log_w, old_log_w)
        mode_gained = float("nan") if plan.modes is None else 0.0 if collapsed else \
            belief_mod.mode_gain(plan.modes.mass_of(state.belief.log_w), plan.modes.mass)
        if config.refine is not None and config.refine.after_updates and not collapsed:
            t0 = time.perf_counter()
            state = pipe.move(state, key=jax.random.fold_in(jax.random.fold_in(k_plan, k), 1))
            timings["move_s"] = time.perf_counter() - t0
        detected, estimate = None, float("nan")
        if config.look_again is not None and not collapsed:
            # The camera looks again; a moved object's belief is rebuilt from the new view.
            t0 = time.perf_counter()
            k_look = jax.random.fold_in(k_view, k + 1)
            new_view = pipe.capture(data, key=k_look)
            est = pipe.look_again(view, new_view, state, key=jax.random.fold_in(k_look, 1))
            detected, estimate = bool(est.moved), float(est.displacement)
            if detected:
                executed = []  # the object moved: the old stops no longer hold
                view = new_view
                state = pipe.relocalise(state, view, est,
                                        key=jax.random.fold_in(k_prior, k + 1))
            timings["look_again_s"] = time.perf_counter() - t0
        # Errors against where the object is now: a belief must follow a pushed object.
        now = _object_pose(world.model, data)
        snap = snapshots[-1] if collapsed else snapshot(state.belief, now, symmetry,
                                                        estimator=config.estimator, near=near)
        steps.append(StepRecord(
            index=k, primitive=plan.primitive, expected_gain=plan.expected_gain,
            n_valid_candidates=plan.n_valid,
            predicted_stop_distribution=plan.stop_distribution.tolist(),
            stop_time=int(ex.stop_time), stop_reason=str(ex.reason),
            n_waypoints=config.n_waypoints,
            realised_gain=gained,
            ess_before_move=float("nan") if state.moved is None
            else float(state.moved.ess_before),
            motion_detected=detected, motion_estimate=estimate,
            entropy_before=snapshots[-1].entropy, entropy_after=snap.entropy,
            ess_after=snap.ess, position_error_after=snap.position_error,
            rotation_error_deg_after=snap.rotation_error_deg,
            object_displacement=float(ex.displacement_pos),
            object_rotation_deg=float(np.degrees(ex.displacement_angle)),
            wrist_path=np.asarray(plan.action.wrist), timings=timings,
            hand_path=np.asarray(measured.centers),
            sphere_radii=np.asarray(world.geom.sphere_radius),
            predicted_stop=np.asarray(plan.predicted_stop),
            physics_checked_mass=float("nan") if checked is None else checked.checked_mass,
            physics_agreeing_mass=float("nan") if checked is None else checked.agreeing_mass,
            checked_stop_distribution=None if checked is None or not checked.stop_distribution.size
            else checked.stop_distribution.tolist(),
            physics_expected_gain=plan.physics_gain, blocked_starts=blocked,
            push_refused=plan.push_refused, mode_gain_expected=plan.mode_gain,
            mode_gain_realised=mode_gained,
            mode_mass=None if plan.modes is None else plan.modes.mass.tolist(),
        ))
        if collapsed:
            termination = "belief collapsed (every hypothesis contradicted by the measurement)"
            break
        snapshots.append(snap)
    else:
        termination = stop_now() or termination

    searched = settled = None
    alive = bool(np.any(np.isfinite(np.asarray(state.belief.log_w))))
    reported = snapshots[-1].estimate
    if config.rest is not None and alive:
        settled = pipe.settle(reported)
        if settled.settled:
            reported = settled.pose
            snapshots[-1] = snapshot(state.belief, _object_pose(world.model, data), symmetry,
                                     estimator=config.estimator, near=near,
                                     settled=settled.pose)
    if config.turn_search is not None and executed and alive:
        with stages(f"turn search (at most {config.turn_search.offsets_deg.size} turns x "
                    f"{len(executed)} actions)"):
            searched = pipe.search_turn(
                state, view, reported, [a for a, _ in executed],
                [(o.stop_time, o.stop_progress) for _, o in executed],
                key=turn_search_key(seed), signatures=[o.signature for _, o in executed])
        if searched.skipped is None:
            snapshots[-1] = snapshot(
                state.belief, _object_pose(world.model, data), symmetry,
                estimator=config.estimator, near=near, refined=searched.pose,
                settled=None if settled is None or not settled.settled else settled.pose)

    return EpisodeResult(
        scene=scene, config=config, seed=seed, true_pose=true_pose,
        final_object_pose=_object_pose(world.model, data), cloud=cloud,
        camera_origin=np.asarray(view.origin), model_points=np.asarray(world.surfaces[0].points),
        grid=world.spec, occupancy_initial=occupancy_initial,
        occupancy_final=np.asarray(state.log_odds),
        posterior_initial=posterior_initial,
        posterior_final=np.asarray(belief_mod.occupancy_posterior(state.belief,
                                                                  state.log_odds)),
        snapshots=snapshots, steps=steps, termination=termination,
        timings=dict(stages.timings), integration_stats=stats.as_dict(),
        turn_search=searched, settled=settled,
        view_fit=fit_of(snapshots[-1].estimate) if alive else None,
    )


def versions() -> dict[str, str]:
    """Library versions and the device, for ``metrics.json``."""
    import optax
    import trimesh

    return {"python": _platform.python_version(), "jax": jax.__version__,
            "mujoco": mujoco.__version__, "numpy": np.__version__, "trimesh": trimesh.__version__,
            "optax": optax.__version__, "device": str(jax.devices()[0]),
            "machine": _platform.machine(), "platform": _platform.platform()}
