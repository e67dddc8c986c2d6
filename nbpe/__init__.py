"""nbpe: next best touch or non-touch — active object pose estimation with compliant hands.

The public API, by stage (each module's docstring has the details):

- poses: :mod:`nbpe.se3`; errors modulo an object's symmetries: :func:`symmetries`,
  :func:`pose_error_sym`, :func:`adds`
- objects and scenes: :func:`load_object`, :func:`sample_surface`, :func:`scale_surface`,
  :class:`Scene`, :func:`default_scene`, :func:`load_scene`, :func:`build_model`
- sensing: :func:`capture`, :func:`render_depth`, :func:`load_cloud`
- occupancy: :class:`GridSpec`, :class:`SensorModel`, :func:`integrate_view`,
  :func:`integrate_cloud`, :func:`integrate_swept`
- belief: :class:`Belief`, :func:`make_belief`, :func:`reweight_by_occupancy`
  (:class:`OccupancyEvidence`),
  :func:`occupancy_posterior`, :func:`cell_table`, :func:`entropy`, :func:`prune`,
  :class:`BeliefCollapsed`; prior: :class:`PriorConfig`, :func:`sample_prior`
- robot and actions: :class:`RobotGeometry`, :class:`SynergyParams`, :func:`sweep`,
  :func:`solve_ik`, :func:`stiffen_hand` (the rigid-hand variant), :class:`ActionConfig`,
  :func:`sample_candidates`
- planning: :class:`GainConfig`, :func:`make_scorer`, :func:`update_belief`; the stop in the
  executor's own geometry: :func:`kinematic_stops` (:func:`contact_free_motion`), by which
  the physics check (:class:`PhysicsCheck`) can weigh the hypotheses it does not replay;
  the cell-free stop: the object's signed distance field (:func:`object_sdf`,
  :class:`ObjectSDF`, :func:`signed_distance`) read at the robot's spheres
  (:func:`first_touch`; of whole actions: :func:`sweep_first_touch`), by which the planner can
  re-score its best candidates (:class:`SdfPlanning`)
- the loop as one object (the step API): :class:`Pipeline` (``observe``, ``plan``,
  ``execute``, ``update``), :class:`World`, :class:`LoopState`, :class:`Plan`,
  :class:`Outcome`; resample-move: :class:`RefineConfig`, :func:`resample_move` (under the
  physics check's replays: :class:`CheckedHistory`, :func:`accumulated_with_checks`); when the
  pose is known: :func:`pose_spread`, :class:`SpreadCriterion`; the belief's separate modes:
  :func:`mode_labels` (:class:`ModeSplit`, :class:`Modes`), told apart by the planner with
  :class:`ModePlanning`
- the loop: :class:`EpisodeConfig`, :func:`run_episode`, :func:`write_run`
- the reported pose settled on the table on its nearest stable face: :class:`RestConfig`,
  :func:`settle_pose`, :func:`resting_downs` (:class:`SettledPose`)
- the persistent compilation cache, safe to share between processes:
  :func:`enable_compile_cache`, :func:`compile_cache_environ`
- several objects: :class:`ObjectSpec`, :func:`capture_objects`, :func:`run_multi_episode`,
  :func:`joint_gain`, :func:`write_multi_run`

Imports are lazy (PEP 562): ``import nbpe`` loads no submodule (so the command line answers
``--help`` without importing JAX or MuJoCo); the first use of a name, ``nbpe.X`` or
``from nbpe import X``, imports the module that defines it.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    name: module
    for module, names in {
        "nbpe.actions": ("PRIMITIVES", "ActionConfig", "sample_candidates"),
        "nbpe.belief": (
            "Belief", "BeliefCollapsed", "ModeSplit", "Modes", "OccupancyEvidence", "PoseSpread",
            "SpreadCriterion", "best_pose", "cell_table", "check_belief", "densest_pose",
            "effective_sample_size", "entropy", "make_belief", "mass_within", "mean_pose",
            "mode_labels", "mode_mean_pose",
            "occupancy_log_ratio", "occupancy_posterior", "pose_spread", "prune",
            "reweight_by_occupancy",
        ),
        "nbpe.checked_evidence": (
            "CheckEvidence", "CheckedHistory", "accumulated_with_checks", "check_log_likelihood",
        ),
        "nbpe.compile_cache": ("compile_cache_environ", "enable_compile_cache"),
        "nbpe.episode": ("EpisodeConfig", "EpisodeResult", "auto_config", "run_episode"),
        "nbpe.execute": (
            "ExecConfig", "ExecutionResult", "MjxRolloutResult", "build_execution_model",
            "execute_action", "make_mjx_rollout",
        ),
        "nbpe.gain": (
            "GainConfig", "GainResult", "ModePlanning", "make_scorer", "outcome_posteriors",
            "swept_cells", "update_belief",
        ),
        "nbpe.gentle": ("GentleConfig", "PushResistance", "push_resistance", "wrench_threshold"),
        "nbpe.joint": ("JointGain", "joint_gain", "joint_gain_contact"),
        "nbpe.kinematic_stop": ("contact_free_motion", "kinematic_stops"),
        "nbpe.motion": (
            "MotionConfig", "MotionEstimate", "detect_motion", "relocalise", "transport_belief",
        ),
        "nbpe.multi": ("MultiConfig", "MultiEpisodeResult", "run_multi_episode"),
        "nbpe.objects": (
            "ObjectModel", "load_object", "sample_surface", "scale_surface", "symmetries",
        ),
        "nbpe.occupancy": (
            "GridSpec", "SensorModel", "integrate_cloud", "integrate_swept", "integrate_view",
            "prior_log_odds",
        ),
        "nbpe.pipeline": (
            "LoopState", "Outcome", "Pipeline", "Plan", "PriorStages", "World", "choose",
            "realised_gain",
        ),
        "nbpe.physics_check": (
            "PhysicsCheck", "PhysicsCheckResult", "PhysicsPlanning", "PushCheck", "check_outcome",
            "check_outcome_table", "expected_check_gain", "physics_gains", "predicted_push",
            "push_refused", "replay_config", "signature_log_likelihood", "stop_log_likelihood",
        ),
        "nbpe.prior": (
            "PriorConfig", "PriorSample", "overlap_score", "prior_log_weights", "sample_prior",
        ),
        "nbpe.refine": ("RefineConfig", "RefineStats", "resample_move"),
        "nbpe.report": ("write_multi_run", "write_run"),
        "nbpe.resting": (
            "RestConfig", "SettledPose", "resting_downs", "settle_pose", "settle_poses",
        ),
        "nbpe.robot": (
            "HANDS", "RobotDescription", "RobotGeometry", "SweepModel", "SynergyParams",
            "describe", "solve_ik", "stiffen_hand", "sweep",
        ),
        "nbpe.scene": ("ObjectSpec", "Scene", "build_model", "default_scene", "load_scene"),
        "nbpe.sdf": (
            "ObjectSDF", "SdfPlanning", "first_touch", "object_sdf", "signed_distance",
            "sweep_first_touch",
        ),
        "nbpe.se3": ("Symmetry", "adds", "pose_error_sym", "rotation_error_sym"),
        "nbpe.sensing": (
            "capture", "capture_objects", "load_cloud", "render_depth", "segment_view",
        ),
        "nbpe.stop_rule": ("first_stop", "joint_offset_norm", "wrench_offset_norm"),
        "nbpe.turn_search": (
            "TurnSearch", "TurnSearchResult", "choose_mode", "other_modes", "search_turn",
            "turned_poses",
        ),
        "nbpe.types": ("Actions", "DepthView", "SurfaceModel", "Sweep"),
        "nbpe.validation": ("StopValidation", "stop_agreement", "validate_stop_model"),
        "nbpe.view_fit": ("ViewFit", "ViewFitCheck", "measure_view_fit"),
    }.items()
    for name in names
}

_SUBMODULES: tuple[str, ...] = ("se3",)
"""Submodules exported under their own name."""

__all__ = sorted([*_EXPORTS, *_SUBMODULES, "__version__"])


def __getattr__(name: str) -> Any:
    """Import the module of a public name (or a submodule, ``nbpe.episode``) on first use."""
    module = _EXPORTS.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
        globals()[name] = value  # later lookups skip this function
        return value
    if name.startswith("_"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:  # a submodule: importing it also binds it as an attribute of the package
        return importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__name__}.{name}":
            raise
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS, *_SUBMODULES})
