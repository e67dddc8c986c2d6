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
- planning: :class:`GainConfig`, :func:`make_scorer`, :func:`update_belief`
- the loop: :class:`EpisodeConfig`, :func:`run_episode`, :func:`write_run`
- several objects: :class:`ObjectSpec`, :func:`capture_objects`, :func:`run_multi_episode`,
  :func:`joint_gain`, :func:`write_multi_run`
"""

from nbpe import se3
from nbpe.actions import PRIMITIVES, ActionConfig, sample_candidates
from nbpe.belief import (
    Belief,
    BeliefCollapsed,
    CellTable,
    OccupancyEvidence,
    best_pose,
    cell_table,
    check_belief,
    effective_sample_size,
    entropy,
    make_belief,
    mean_pose,
    occupancy_log_ratio,
    occupancy_posterior,
    prune,
    reweight_by_occupancy,
)
from nbpe.episode import EpisodeConfig, EpisodeResult, auto_config, run_episode
from nbpe.execute import ExecConfig, ExecutionResult, execute_action
from nbpe.gain import GainConfig, GainResult, make_scorer, update_belief
from nbpe.multi import (
    MultiConfig,
    MultiEpisodeResult,
    joint_gain,
    joint_gain_contact,
    run_multi_episode,
)
from nbpe.objects import ObjectModel, load_object, sample_surface, scale_surface, symmetries
from nbpe.occupancy import (
    GridSpec,
    SensorModel,
    integrate_cloud,
    integrate_swept,
    integrate_view,
)
from nbpe.prior import PriorConfig, PriorSample, overlap_score, prior_log_weights, sample_prior
from nbpe.report import write_multi_run, write_run
from nbpe.robot import (
    HANDS,
    RobotGeometry,
    SynergyParams,
    hand_extras,
    inflate_sweep,
    rigid_hand_sweep,
    solve_ik,
    stiffen_hand,
    sweep,
)
from nbpe.scene import ObjectSpec, Scene, build_model, default_scene, load_scene
from nbpe.se3 import Symmetry, adds, pose_error_sym, rotation_error_sym
from nbpe.sensing import capture, capture_objects, load_cloud, render_depth, segment_view
from nbpe.types import Actions, DepthView, SurfaceModel, Sweep

__version__ = "0.1.0"

__all__ = [
    "PRIMITIVES", "ActionConfig", "CellTable", "EpisodeConfig", "EpisodeResult", "ExecConfig",
    "ExecutionResult", "PriorSample", "auto_config", "best_pose", "check_belief",
    "effective_sample_size", "execute_action", "mean_pose", "overlap_score", "prior_log_weights",
    "run_episode", "sample_candidates", "write_run",
    "Actions", "Belief", "BeliefCollapsed", "DepthView", "GainConfig", "GainResult", "GridSpec",
    "ObjectModel", "PriorConfig", "RobotGeometry", "Scene", "SensorModel", "SurfaceModel",
    "Sweep", "SynergyParams", "__version__", "build_model", "capture", "cell_table",
    "default_scene", "entropy", "integrate_cloud", "integrate_swept", "integrate_view",
    "load_cloud", "load_object", "load_scene", "make_belief", "make_scorer", "occupancy_posterior",
    "prune", "render_depth", "reweight_by_occupancy", "sample_prior", "sample_surface",
    "scale_surface", "se3", "solve_ik", "sweep", "update_belief",
    "HANDS", "OccupancyEvidence", "hand_extras", "inflate_sweep", "occupancy_log_ratio",
    "rigid_hand_sweep",
    "stiffen_hand", "Symmetry", "adds", "pose_error_sym", "rotation_error_sym", "symmetries",
    "MultiConfig", "MultiEpisodeResult", "ObjectSpec", "capture_objects", "joint_gain",
    "joint_gain_contact", "run_multi_episode", "segment_view", "write_multi_run",
]
