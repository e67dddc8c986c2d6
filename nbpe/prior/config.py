"""The prior's configuration (:class:`PriorConfig`: chains, annealing schedules, bandwidths,
table constraint, scene->model term) and its result (:class:`PriorSample`)."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from nbpe.types import pytree_dataclass

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """Static configuration of the prior sampler (hashable; passed as a static jit argument).

    Lengths marked "x extent" are fractions of the object's extent (see module docstring).

    Attributes:
      n_chains: number of chains ``H`` (= hypotheses in the belief).
      n_steps: annealing steps per chain.
      n_model_points: model points drawn (with replacement) per chain and step for the
        Monte-Carlo estimate of eq. 1 inside the chains; the current and the proposed pose are
        scored with the same draw, so the MH ratio compares like with like.
      n_score_points: model points (a fixed random subset shared by all chains) for the
        refinement and the final exact score; all ``P`` points if ``P`` is smaller.
      n_scene_points: static size of the scene subsample (usable points only, seeded) that
        the density, the exact score and the jumps are built from.
      normal_radius: neighbourhood width (x extent) for re-estimating the scene normals by
        PCA (:func:`smooth_normals`); 0 keeps the view's normals.
      n_levels: bandwidth levels of the gridded density; step ``t`` uses level
        ``floor(t * n_levels / n_steps)``.
      grid_size: lattice nodes per axis of each level (memory ``n_levels * grid_size^3 * 16``
        bytes).
      sigma_pos_start, sigma_pos_end: position kernel bandwidth (x extent), geometric over
        the levels.
      kappa_start, kappa_end: normal kernel concentration (at ``kappa = 8`` a 30 degree normal
        difference multiplies the kernel by 0.34, 90 degrees by 3e-4).
      temperature_start, temperature_end: annealing temperature, in log-score units.
      step_pos_start, step_pos_end: std of the local position perturbation (x extent).
      step_rot_start, step_rot_end: std of the local rotation perturbation (rad, per axis).
      p_jump: fraction of steps whose proposal is a data-driven jump (evenly spaced steps,
        the same for all chains, so a step computes only the proposal kind it uses). A jump
        proposes the best of ``jump_tries`` random alignments; it is accepted with the plain
        Metropolis ratio (the reverse proposal density is not computed): the chains are an
        annealed search, and the hypotheses are weighted by their final exact score.
      jump_tries: random alignments scored per jump proposal.
      p_frame: probability that an alignment also matches the two points' principal
        curvature directions (:func:`principal_directions`) instead of drawing the angle
        about the normal uniformly; used only where both directions are distinct.
      frame_aniso: anisotropy above which a principal direction counts as distinct.
      frame_radius: neighbourhood width (x extent) for the principal directions.
      jump_jitter: std (rad) of the angle noise added to a frame-matched alignment.
      init_jumps: the first steps are all jumps; they place the chains (which start parked
        far from the scene, so the first jump is always accepted).
      reject_ratio: a chain is rejected when its final score is below ``reject_ratio`` times
        the best chain's score (``0`` keeps every chain).
      refine_steps: Adam steps of the final gradient-ascent refinement (0 = off).
      refine_lr: Adam learning rate in units of the final scales (position step
        ``~ refine_lr * sigma_pos_end * extent``, rotation ``~ refine_lr * step_rot_end``).
      table_constraint: penalise poses whose model points sink into the table top, and drop
        scene points on the table from the density (the support plane is known, it is not
        the object). On by default: the scenes here are table scenes.
      table_z: height (m) of the table top, world frame.
      table_tolerance: depth (m) below ``table_z`` a model point may reach unpenalised
        (absorbs depth noise and the point sampling of a flat bottom).
      table_rest: with the table constraint, also penalise floating: the object rests on
        the table, so its lowest model point should be within ``table_tolerance`` of it. (On
        a table, sliding along a visible wall is otherwise almost free under eq. 1.)
      table_weight: the penalty ``table_weight * (mean_p relu((table_z - tol - z_p) / tol)^2
        + relu((min_p z_p - table_z - tol) / tol)^2)`` (the second term with ``table_rest``),
        over all ``P`` model points, is subtracted from the log-score (smooth almost
        everywhere, so the refinement can use it).
      table_crop: scene points below ``table_z + table_crop`` (m) are table, not object.
      explain_weight: weight ``w`` (nats) of the scene->model term added to the log-score:
        ``-w * (1 - e(x))``, ``e(x)`` the fraction of the scene points the hypothesis'
        surface explains (:func:`explained_fraction`). Eq. 1 asks whether the model's points
        land on the scene; this asks whether the scene's points are accounted for, so a
        hypothesis that hides an observed feature (a handle in view) loses ``w`` times the
        feature's share of the view. ``0`` is eq. 1 alone.
      explain_margin: distance (m) from the model surface within which a scene point is
        fully explained (depth noise, the surface's sampling); beyond it the kernel falls off
        as a Gaussian of the step's position bandwidth.
      explain_points: scene points drawn per chain and step for the term inside the chains
        (current and proposed pose share the draw); the refinement and the final scores use
        every scene point.
      explain_disc: the model surface is the union of discs (surfels) of radius
        ``explain_disc`` times the median nearest-neighbour spacing of the model points,
        centred on them and normal to their normals.
      explain_grid: lattice nodes per axis of the object-frame distance field of that surface.
      chunk: chains per batch in the refinement and the final scoring (bounds memory).
      overlap_form: how the exact eq. 1 overlap (the final scores, :func:`overlap_score`) is
        computed: ``"matmul"`` (default), the squared distances and the normals' dot products
        as full-precision matrix products of centred points, then one reduction; ``"fused"``,
        one elementwise expression with the coordinate sums nested in the sum over scene
        points. The same score to float32 rounding; the default because a GPU's compiler is
        slow on the fused form's nested reduction at the accelerator sizes (measured in
        ``experiments/results/evaluate/README.md``, session 20).
    """

    n_chains: int = 1024
    n_steps: int = 300
    n_model_points: int = 32
    n_score_points: int = 128
    n_scene_points: int = 2048
    normal_radius: float = 0.08
    n_levels: int = 4
    grid_size: int = 64
    sigma_pos_start: float = 0.10
    sigma_pos_end: float = 0.02
    kappa_start: float = 2.0
    kappa_end: float = 8.0
    temperature_start: float = 1.0
    temperature_end: float = 0.02
    step_pos_start: float = 0.10
    step_pos_end: float = 0.01
    step_rot_start: float = 0.5
    step_rot_end: float = 0.05
    p_jump: float = 0.2
    jump_tries: int = 8
    p_frame: float = 0.75
    frame_aniso: float = 0.3
    frame_radius: float = 0.15
    jump_jitter: float = 0.1
    init_jumps: int = 8
    reject_ratio: float = 0.1
    refine_steps: int = 20
    refine_lr: float = 0.2
    table_constraint: bool = True
    table_z: float = 0.0
    table_rest: bool = True
    table_tolerance: float = 0.003
    table_weight: float = 100.0
    table_crop: float = 0.005
    explain_weight: float = 100.0
    explain_margin: float = 0.004
    explain_points: int = 32
    explain_disc: float = 2.0
    explain_grid: int = 64
    chunk: int = 256
    overlap_form: str = "matmul"

    def __post_init__(self) -> None:
        if self.overlap_form not in ("matmul", "fused"):
            raise ValueError(f"PriorConfig.overlap_form must be 'matmul' or 'fused', got "
                             f"{self.overlap_form!r}")
        for name in ("n_chains", "n_steps", "n_model_points", "n_score_points",
                     "n_scene_points", "n_levels", "chunk", "jump_tries", "init_jumps",
                     "explain_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"PriorConfig.{name} must be a positive integer, got {v!r}")
        for name in ("grid_size", "explain_grid"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 4:
                raise ValueError(f"PriorConfig.{name} must be an integer >= 4, got {v!r}")
        if isinstance(self.refine_steps, bool) or not isinstance(self.refine_steps,
                                                                 int | np.integer) \
                or self.refine_steps < 0:
            raise ValueError(f"PriorConfig.refine_steps must be an integer >= 0, got "
                             f"{self.refine_steps!r}")
        for name in ("sigma_pos_start", "sigma_pos_end", "temperature_start", "temperature_end",
                     "step_pos_start", "step_pos_end", "step_rot_start", "step_rot_end",
                     "refine_lr", "table_tolerance", "frame_radius", "explain_disc"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"PriorConfig.{name} must be a positive finite number, "
                                 f"got {v!r}")
        for name in ("kappa_start", "kappa_end", "table_weight", "table_crop", "jump_jitter",
                     "normal_radius", "explain_weight", "explain_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"PriorConfig.{name} must be finite and >= 0, got {v!r}")
        for name in ("p_jump", "reject_ratio", "p_frame", "frame_aniso"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"PriorConfig.{name} must lie in [0, 1], got {v!r}")
        if not math.isfinite(self.table_z):
            raise ValueError(f"PriorConfig.table_z must be finite, got {self.table_z!r}")


@pytree_dataclass
class PriorSample:
    """Output of :func:`sample_prior`.

    Attributes:
      poses: ``[H, 7]`` final chain poses, position + wxyz quaternion, world frame.
      log_score: ``[H]`` exact log of eq. 1's estimate at the final bandwidth (table penalty
        included) on a model-point set common to all chains, so scores are comparable, plus
        the scene->model term over every scene point when ``explain_weight > 0``.
      accepted: ``[H]`` bool, score within ``reject_ratio`` of the best chain's.
    """

    poses: Array
    log_score: Array
    accepted: Array
