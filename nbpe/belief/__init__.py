"""Particle belief over the object's pose (paper §III-B, §III-C; eqs. 2-7).

A :class:`Belief` holds ``H`` pose hypotheses with normalised log-weights and their grid
footprint ``J(x)`` (the cells the scaled collision model covers) with world normals. The
functions here are pure maps ``Belief -> Belief`` (or to derived arrays), jitted at their
boundary; shapes never change (a pruned or collapsed hypothesis keeps its slot with
``log_w = -inf``), so nothing recompiles between planning steps. They never produce NaN: a
belief whose weights all vanish comes back with ``log_w`` all ``-inf``, and
:func:`check_belief` turns that into :class:`BeliefCollapsed` at the Python level.

Modules: ``particles`` (the belief, its weights, entropy, ESS, pruning), ``evidence`` (the
occupancy grid's evidence, eqs. 2-3), ``cells`` (occupancy posterior and cell tables,
eqs. 4-7), ``spread`` (pose spread modulo symmetries, :class:`SpreadCriterion`), ``modes``
(the belief's separate modes, :func:`mode_labels`), ``view_space`` (the depth view's free space
at its pixels, :func:`reweight_by_view`).
"""

from nbpe.belief.cells import CellTable, cell_table, hypotheses_of, normals_of, occupancy_posterior
from nbpe.belief.evidence import OccupancyEvidence, occupancy_log_ratio, reweight_by_occupancy
from nbpe.belief.modes import Modes, ModeSplit, mode_gain, mode_labels
from nbpe.belief.particles import (
    Belief,
    BeliefCollapsed,
    best_pose,
    check_belief,
    effective_sample_size,
    entropy,
    log_normalize,
    make_belief,
    mean_pose,
    prune,
)
from nbpe.belief.spread import (
    PoseSpread,
    SpreadCriterion,
    densest_pose,
    mass_within,
    mode_mean_pose,
    pose_spread,
)
from nbpe.belief.view_space import (
    RangeImage,
    ViewFreeSpace,
    points_in_front,
    range_image,
    reweight_by_view,
)

__all__ = [
    "Belief", "BeliefCollapsed", "CellTable", "ModeSplit", "Modes", "OccupancyEvidence",
    "PoseSpread", "RangeImage", "SpreadCriterion", "ViewFreeSpace", "best_pose", "cell_table",
    "check_belief", "densest_pose", "effective_sample_size", "entropy", "hypotheses_of",
    "log_normalize", "make_belief",
    "mass_within", "mean_pose", "mode_gain", "mode_labels", "mode_mean_pose", "normals_of",
    "occupancy_log_ratio", "occupancy_posterior", "points_in_front", "pose_spread", "prune",
    "range_image", "reweight_by_occupancy", "reweight_by_view",
]
