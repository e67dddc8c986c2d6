"""Static configuration of the stop model, measurement model and scorer, and the scorer's
result type.

Shapes: ``A`` actions, ``H`` hypotheses, ``T`` timesteps (outcomes ``tau = 0..T``, ``T``: the
action never stopped).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from nbpe.belief.modes import ModeSplit
from nbpe.gain.outcome import OutcomeModel
from nbpe.occupancy import SensorModel
from nbpe.stop_rule import Q_THRES
from nbpe.types import pytree_dataclass

Array = jax.Array

_MEASUREMENTS = ("free_space", "free_space_and_contact", "calibrated")
_OCCUPANCY = ("fields", "direct")
_DTYPES = {"int8": jnp.int8, "int16": jnp.int16, "int32": jnp.int32}


@dataclasses.dataclass(frozen=True)
class GainConfig:
    """Static configuration of the stop model, measurement model and scorer (hashable).

    Attributes:
      measurement: ``"free_space"`` (the paper: only the swept free space is evidence),
        ``"free_space_and_contact"`` (the stop time is evidence too, with noise
        ``contact_noise`` over ``contact_window``, see the module docstring) or
        ``"calibrated"`` (the stop time is evidence through ``outcome_model``, per primitive).
      outcome_model: the ``"calibrated"`` model's ``p(observed stop | predicted stop,
        primitive)`` (:class:`~nbpe.gain.outcome.OutcomeModel`); required for it. The scorer
        reads each action's primitive from ``Actions.primitive``.
      contact_margin: the stop is predicted from the spheres grown by this much (m), the free
        space (predicted and measured) from the sweep's own spheres: a contact geometry that
        touches as early as the real hand without declaring free the surface it stopped at.
        0: one set of fields for both. Otherwise a second set of fields is rastered (about
        twice the raster work); ``max_radius`` and ``radius_classes`` must hold the grown
        radii.
      table_z: height (m) of the table top, a known obstacle: an action stops (the wrench
        rule) at the first waypoint where a sphere, grown by ``contact_margin``, reaches below
        it, whatever the object's pose, so every hypothesis' stop is at most that waypoint.
        ``None``: the table is not modelled (the stop comes from the object alone). Candidate
        paths are held above the table by at least the margin
        (``nbpe.actions.ActionConfig.hold_at_table``; the simulated executor's twin reference
        does not feel the table), so for them this rule does not fire; it stands for actions
        built without the hold.
      contact_noise: ``eps`` in (0, 1) of ``free_space_and_contact``: probability that the
        observed stop time is not the one the stop model predicts for the true pose (a false or
        missed contact detection, or a stop model error), spread uniformly over the ``T`` other
        outcomes. Small values make the stop nearly decisive.
      contact_window: tolerance (timesteps) of ``free_space_and_contact``'s stop evidence: the
        probability ``1 - eps`` is spread evenly over the stops within this many timesteps of
        the predicted one (0: that timestep only). A stop model that predicts contact a step or
        two late (the 95 % collision model, the sphere model of the hand) then still credits
        the hypotheses whose contact the real stop most likely was.
      q_thres: joint-offset threshold of eq. 13 on ``||dq||_M`` (dimensionless: ``M`` is
        ``diag(1 / sigma_q^2)``); default the executor's (``nbpe.stop_rule.Q_THRES``), so a
        default config predicts the stops the default executor makes.
      chunk_size: actions per chunk (``vmap`` width). ``None``: 1 on CPU (per-action gathers
        are fastest there), 32 on accelerators.
      impact_weight: weight (nats per unit probability) of the expected rigid-contact stop in the
        impact-aware score ``gain - impact_weight * impact``; 0 = the paper's criterion.
      mode_weight: weight of the expected information about the belief's mode (the scorer's
        ``modes=``; ``GainResult.mode_gain``) added to the score, ``gain + mode_weight *
        mode_gain - impact_weight * impact``: ``gain`` already holds it once (``I(pose; y) =
        I(mode; y) + I(pose; y | mode)``), so a weight > 0 prefers the touches that tell the
        modes apart over those that refine one. 0: the paper's criterion.
      max_start_contact: an action is valid only if its probability of stopping at waypoint 0,
        ``p_stop[0]`` (the hand placed at its pre-action pose already in contact), is at most
        this. A real hand reaches that pose through what the belief says may be the object,
        and the executor places it there in one step: either way it knocks the object before
        the stopping rule can act. ``None``: no such check (the paper's criterion).
      sensor: occupancy sensor model; ``beta`` is eq. 9's false-positive rate.
      max_radius: largest robot sphere radius (m) the static stencil covers; larger spheres are
        clipped to it and flagged.
      field_dtype: integer type of the first-occupancy fields (holds 0..T): ``"int8"`` (T <= 127,
        least memory), ``"int16"`` or ``"int32"`` (native atomics on GPUs).
      occupancy: ``"fields"`` (scatter fields, gather per point: the fast path) or ``"direct"``
        (check every model point against every sphere at every timestep: the baseline the fields
        avoid, O(H P T S) per action; same results).
      keep_stop_time: return ``GainResult.stop_time [A, H]`` (set False for very large ``A``).
      free_space_from: which spheres' swept cells are free-space evidence. ``"rigid"`` (the
        planner's default): only rigid links. A compliant finger that meets the true object
        below the joint-offset threshold deflects and keeps going, so the cells its *nominal*
        configuration occupies after that contact are not free; counting them would make a
        hypothesis contradict its own outcome. With only the stop time as the outcome, the
        consistent model is that compliant links inform through the stop model (eqs. 12-13)
        alone. ``"all"``: every sphere, for an update from the *measured* configuration of an
        executed action (a deflected finger does not overlap the object it touches).
      radius_classes: smaller stencils for small spheres, ``((r_1, n_1), (r_2, n_2), ...)``
        with ascending ``r_k <= max_radius``: after sorting each action's spheres by radius, the
        first ``n_1`` are rasterised with a stencil for ``r_1``, the next ``n_2`` for ``r_2``,
        the rest for ``max_radius``. A sphere larger than its class radius is clipped to it and
        flagged, so the counts must come from the robot (:func:`radius_classes_for`). The
        SoftHand's many ~9 mm phalanx spheres need ~1/4 of the 2 cm stencil's cells.
      region: which cells the scorer's fields cover. ``"belief"`` (default): the bounding box
        of the belief's cells (rounded up to 8 cells; it only grows between calls of one
        scorer, so a shrinking belief does not recompile): no hypothesis reads a cell outside
        it, so results are identical to ``"grid"`` (the whole grid) with less memory to clear
        and fewer windows to write. A belief passed as a tracer (the scorer called inside
        ``jit``) uses the whole grid.
      deflection_precision: matmul algorithm of the deflection (eq. 12) on accelerators:
        ``"float32"`` (exact float32 products) or ``"tf32x3"`` (three TF32 tensor-core passes,
        about float32 accuracy, relative error ~1e-6, much faster on NVIDIA GPUs). The CPU
        always computes in float32. A joint offset within that relative error of ``q_thres``
        may then stop one timestep apart.
      deflection_kernel: how the deflection stop is computed on NVIDIA GPUs: ``"matmul"``
        (batched matmuls over ``[T, H, 3 L]`` force arrays) or ``"pallas"`` (one Pallas kernel
        per chunk that keeps those arrays in registers, ``nbpe.gain.stop_kernel``; float32
        products summed in another order, so an offset within rounding of ``q_thres`` may stop
        one timestep apart). Other backends always use ``"matmul"``.
    """

    measurement: Literal["free_space", "free_space_and_contact", "calibrated"] = "free_space"
    contact_noise: float = 0.01
    contact_window: int = 0
    q_thres: float = Q_THRES
    chunk_size: int | None = None
    impact_weight: float = 0.0
    mode_weight: float = 0.0
    max_start_contact: float | None = 0.01
    sensor: SensorModel = SensorModel()
    max_radius: float = 0.02
    field_dtype: Literal["int8", "int16", "int32"] = "int8"
    occupancy: Literal["fields", "direct"] = "fields"
    keep_stop_time: bool = True
    free_space_from: Literal["rigid", "all"] = "rigid"
    radius_classes: tuple[tuple[float, int], ...] = ()
    region: Literal["belief", "grid"] = "belief"
    deflection_precision: Literal["float32", "tf32x3"] = "float32"
    deflection_kernel: Literal["matmul", "pallas"] = "matmul"
    outcome_model: OutcomeModel | None = None
    contact_margin: float = 0.0
    table_z: float | None = 0.0

    def __post_init__(self) -> None:
        if self.measurement not in _MEASUREMENTS:
            raise ValueError(f"GainConfig.measurement must be one of {_MEASUREMENTS}, got "
                             f"{self.measurement!r}")
        if self.occupancy not in _OCCUPANCY:
            raise ValueError(f"GainConfig.occupancy must be one of {_OCCUPANCY}, got "
                             f"{self.occupancy!r}")
        if self.field_dtype not in _DTYPES:
            raise ValueError(f"GainConfig.field_dtype must be one of {tuple(_DTYPES)}, got "
                             f"{self.field_dtype!r}")
        if not (isinstance(self.contact_window, int | np.integer) and self.contact_window >= 0):
            raise ValueError(f"GainConfig.contact_window must be an int >= 0, got "
                             f"{self.contact_window!r}")
        if not 0.0 < self.contact_noise < 1.0:
            raise ValueError(f"GainConfig.contact_noise must lie in (0, 1), got "
                             f"{self.contact_noise}")
        if not (np.isfinite(self.q_thres) and self.q_thres > 0):
            raise ValueError(f"GainConfig.q_thres must be positive and finite, got {self.q_thres}")
        if self.chunk_size is not None and (not isinstance(self.chunk_size, int | np.integer)
                                            or self.chunk_size < 1):
            raise ValueError(f"GainConfig.chunk_size must be a positive int or None, got "
                             f"{self.chunk_size!r}")
        if not (np.isfinite(self.mode_weight) and self.mode_weight >= 0):
            raise ValueError(f"GainConfig.mode_weight must be finite and >= 0, got "
                             f"{self.mode_weight}")
        if not (np.isfinite(self.impact_weight) and self.impact_weight >= 0):
            raise ValueError(f"GainConfig.impact_weight must be finite and >= 0, got "
                             f"{self.impact_weight}")
        if self.max_start_contact is not None and not 0.0 <= self.max_start_contact <= 1.0:
            raise ValueError(f"GainConfig.max_start_contact must be None or in [0, 1], got "
                             f"{self.max_start_contact}")
        if not (np.isfinite(self.max_radius) and self.max_radius > 0):
            raise ValueError(f"GainConfig.max_radius must be positive (m), got {self.max_radius}")
        rc = tuple((float(r), int(n)) for r, n in self.radius_classes)
        object.__setattr__(self, "radius_classes", rc)
        radii = [r for r, _ in rc]
        if any(not 0 < r <= self.max_radius for r in radii) or radii != sorted(radii) or any(
                n < 0 for _, n in rc):
            raise ValueError(f"GainConfig.radius_classes must be ((radius, count), ...) with "
                             f"ascending radii in (0, max_radius] and counts >= 0, got {rc}")
        if self.region not in ("belief", "grid"):
            raise ValueError(f"GainConfig.region must be 'belief' or 'grid', got "
                             f"{self.region!r}")
        if self.deflection_precision not in ("float32", "tf32x3"):
            raise ValueError(f"GainConfig.deflection_precision must be 'float32' or 'tf32x3', "
                             f"got {self.deflection_precision!r}")
        if self.deflection_kernel not in ("matmul", "pallas"):
            raise ValueError(f"GainConfig.deflection_kernel must be 'matmul' or 'pallas', got "
                             f"{self.deflection_kernel!r}")
        if self.free_space_from not in ("rigid", "all"):
            raise ValueError(f"GainConfig.free_space_from must be 'rigid' or 'all', got "
                             f"{self.free_space_from!r}")
        if self.measurement == "calibrated" and not isinstance(self.outcome_model, OutcomeModel):
            raise ValueError("GainConfig.measurement='calibrated' needs an OutcomeModel in "
                             f"outcome_model, got {type(self.outcome_model).__name__}")
        if self.outcome_model is not None and not isinstance(self.outcome_model, OutcomeModel):
            raise ValueError(f"GainConfig.outcome_model must be an OutcomeModel or None, got "
                             f"{type(self.outcome_model).__name__}")
        if self.table_z is not None:
            if not np.isfinite(self.table_z):
                raise ValueError(f"GainConfig.table_z must be finite or None, got {self.table_z}")
            object.__setattr__(self, "table_z", float(self.table_z))
        if not (np.isfinite(self.contact_margin) and 0.0 <= self.contact_margin):
            raise ValueError(f"GainConfig.contact_margin must be finite and >= 0 (m), got "
                             f"{self.contact_margin}")
        object.__setattr__(self, "contact_margin", float(self.contact_margin))
        if not isinstance(self.sensor, SensorModel):
            raise ValueError(f"GainConfig.sensor must be a SensorModel, got {type(self.sensor)}")


_DEFAULT_CONFIG = GainConfig()  # the default of every function's ``config`` (immutable)


@dataclasses.dataclass(frozen=True)
class ModePlanning:
    """Planning that tells the belief's modes apart (``nbpe.EpisodeConfig.mode_planning``).

    Before each plan the belief is split into modes (``nbpe.belief.mode_labels`` with
    ``split``) and every candidate's expected information about the mode, ``I(mode; y) =
    sum_tau p(tau) KL(W'(tau) || W)`` over the modes' weights ``W``, is added to eq. 19's
    score with ``weight`` (``GainConfig.mode_weight``). Eq. 18's gain counts a touch that
    separates an upside-down mode of 40 % of the weight no more than one that halves the
    spread of a single mode, though only the first decides whether the pose is right.

    Attributes:
      weight: nats of score per nat of mode information, > 0.
      split: how the belief is split (``nbpe.belief.ModeSplit``).
    """

    weight: float = 1.0
    split: ModeSplit = ModeSplit()

    def __post_init__(self) -> None:
        if isinstance(self.weight, bool) or not isinstance(self.weight, int | float) or not (
                np.isfinite(self.weight) and self.weight > 0):
            raise ValueError(f"ModePlanning.weight must be a positive finite number, got "
                             f"{self.weight!r}")
        if not isinstance(self.split, ModeSplit):
            raise ValueError(f"ModePlanning.split must be an nbpe.belief.ModeSplit, got "
                             f"{type(self.split).__name__}")


@pytree_dataclass
class GainResult:
    """Scores of ``A`` candidate actions (produced by the scorer of :func:`make_scorer`).

    Attributes:
      gain: ``[A]`` expected information gain (nats, eq. 18), >= 0.
      mode_gain: ``[A]`` expected information about the belief's mode (nats, ``<= gain``; 0
        when the scorer had no ``modes``).
      score: ``[A]`` ``gain + mode_weight * mode_gain - impact_weight * impact``; ``-inf``
        for invalid actions.
      kl: ``[A, T + 1]`` KL divergence of the posterior from the prior for each outcome ``tau``
        (``tau = T``: the action never stopped), >= 0.
      p_stop: ``[A, T + 1]`` eq. 14: probability of stopping at ``tau`` (``tau = T``: never).
      p_outcome: ``[A, T + 1]`` outcome distribution the expectation uses (``p_stop`` under
        ``free_space``, the noisy predictive under ``free_space_and_contact``); sums to 1.
      survival: ``[A, T + 1]`` eq. 15: probability of not having stopped by ``tau``
        (``sum_i w_i [s_i > tau]``), non-increasing, 0 at ``tau = T``.
      stop_time: ``[A, H]`` int32 stop timestep per hypothesis (``T`` = never), or ``None`` when
        ``keep_stop_time`` is off.
      impact: ``[A]`` probability that the action stops on a rigid contact.
      expected_stop: ``[A]`` expected stop timestep ``sum_tau tau p_stop(tau)``.
      truncated: ``[A]`` bool, a sphere radius exceeded ``max_radius`` and was clipped.
      valid: ``[A]`` bool, the validity the argmax respected: the candidates' own, and
        ``p_stop[:, 0] <= max_start_contact``.
      best: ``[]`` int32 index of the best valid action (eq. 19; 0 if none is valid).
    """

    gain: Array
    mode_gain: Array
    score: Array
    kl: Array
    p_stop: Array
    p_outcome: Array
    survival: Array
    stop_time: Array | None
    impact: Array
    expected_stop: Array
    truncated: Array
    valid: Array
    best: Array


def radius_classes_for(radii: Any, bounds: Sequence[float]) -> tuple[tuple[float, int], ...]:
    """``GainConfig.radius_classes`` for a robot whose spheres have radii ``radii [S]`` (m):
    for each ascending bound ``b_k``, the number of spheres with radius in ``(b_{k-1}, b_k]``.
    E.g. ``radius_classes_for(geom.sphere_radius, (0.01,))`` for the SoftHand's phalanges."""
    r = np.sort(np.asarray(radii, np.float64).reshape(-1))
    bounds = [float(b) for b in bounds]
    if bounds != sorted(bounds) or any(b <= 0 for b in bounds):
        raise ValueError(f"bounds must be ascending positive radii (m), got {bounds}")
    out, lo = [], 0
    for b in bounds:
        hi = int(np.searchsorted(r, b, side="right"))
        out.append((b, hi - lo))
        lo = hi
    return tuple(out)
