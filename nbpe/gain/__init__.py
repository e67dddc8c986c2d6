"""Next best touch or non-touch: the fast stop model (paper eqs. 10-15), the measurement update
(eqs. 8-9) and the expected information gain (eqs. 16-19), for thousands of actions at once.

Shapes: ``A`` actions, ``H`` hypotheses, ``P`` model points, ``T`` timesteps, ``S`` robot
spheres, ``L`` compliant links, ``NJ`` hand joints, ``G`` grid cells, ``NF = 1 + L`` fields.

Model
-----
**Robot occupancy.** A sphere (centre ``c``, radius ``r``) occupies the cells whose *centres*
lie within ``r`` of ``c`` (no half-cell margin: a margin would let a 6 mm phalanx claim a 15 mm
wide band of 5 mm cells and stop on hypotheses it only grazes). Radii above
``GainConfig.max_radius`` (or above their radius class) are clipped to it (the static
rasterisation stencil is sized for it) and flagged in ``GainResult.truncated``.

**Fields.** For one action, field ``F_0[j]`` is the first timestep at which any rigid sphere
occupies cell ``j`` and ``F_{1+l}[j]`` the first timestep at which a sphere of compliant link
``l`` does; ``T`` means never. They are built by scatter-mins of the timestep: each sphere at
each timestep is a static stencil of C z-columns around its centre's cell, and in each column
the covered cells form the interval ``|z_j - c_z| <= sqrt(r^2 - d_xy^2)`` (the exact centre-in-
sphere test, computed once per column, not per cell). A cell that the same sphere already
occupied at ``t - 1`` is skipped at ``t``: this is exact (its first time is already
``<= t - 1``) and removes most memory writes when spheres move less than their radius per step.
The first time *any* sphere occupies ``j`` is
``F_all = min_k F_k``. A hypothesis' first contact times are then gathers of the fields at its
cells ``J(x_i)`` followed by a min over its points (DESIGN.md's lookup; eqs. 6-7 in the
point-to-cell direction): one row gather per model point per action replaces a check against
every sphere at every timestep (``occupancy="direct"`` does that check, as a baseline).

**Stop model (eqs. 10-15).** With ``t_rigid(i) = min_p F_0[J_p(x_i)]`` (Gamma of eq. 13: any
rigid sphere overlapping the hypothesis' 95 %-scaled model points), ``t_l(i) = min_p
F_{1+l}[J_p(x_i)]`` and ``n_l(i)`` the table normal ``n(i, j)`` at the *first* point attaining
that minimum, link ``l`` is taken to press with a unit force along ``n_l`` from ``t_l`` on for
the rest of the path (approximation: the contact persists, its magnitude stays 1 N and the
object does not move; the outward normal is the direction in which the object pushes the
finger). The hand deflects by eq. 12 under that force,
``dq(t) = C sum_{l: t_l <= t} J_l(t)^T n_l`` with ``C = Sweep.compliance`` and
``J_l(t) = Sweep.contact_jac[t, l]``, and the joint offset of eq. 10 is
``dq_M(t) = ||dq(t)||_M`` with ``M = diag(q_weights)`` (``q_weights = 1 / sigma_q^2``). The
action stops at ``s(a, i) = min(t_rigid, first t with dq_M(t) > q_thres)``, or runs to the end
(``s = T``, "never"). Eq. 13 is deterministic per hypothesis, so eq. 14 is
``p(stop at tau) = sum_i w_i [s_i = tau]`` and eq. 15 is read as the survival function
``S(tau) = sum_i w_i [s_i > tau]`` (the paper's product over timesteps of per-step "not
stopped" probabilities reduces to this when each hypothesis stops deterministically; its
uniform prior ``1 / tau_max`` over timesteps cancels in the normalisation).

**Measurement (eqs. 8-9).** If the action stopped at ``tau`` (``tau = T``: never), the robot
occupied every cell with ``F_all[j] < tau`` (the configuration at the stop itself is in contact
and is not measured free). Those cells become ``swept_log_odds(l_j)`` (eq. 9, from
``nbpe.occupancy``), and eq. 3 in ratio form gives each hypothesis the log-likelihood
``L_i(tau) = sum_p [F_all[J_p(x_i)] < tau] log(p'_j / p_j)`` with ``p = sigmoid(l)``: J(x) is
deduplicated, so each cell counts once. All ``T + 1`` outcomes come at once from a scatter-add of
each point's ratio into bin ``F_all + 1`` and a cumulative sum over bins. The nominal,
contact-free hand is taken as the swept volume. By default (``free_space_from="rigid"``) only
the rigid spheres' field ``F_0`` is free-space evidence: a compliant finger may touch the true
object below the joint-offset threshold, deflect and go on, so its nominal cells after that
contact are not free, and counting them would let the outcome a hypothesis itself generates
contradict it. Compliant links then inform through the stop model alone. After execution the
*measured* configuration can be swept with ``free_space_from="all"`` (a deflected finger does
not overlap what it touches).

``free_space`` is the paper's model: only free space is measured. ``free_space_and_contact``
(beyond the paper) adds the stop time itself as evidence, with noise ``eps = contact_noise``:
``p(tau | i) = 1 - eps`` if ``s_i = tau`` and ``eps / T`` for each of the ``T`` other outcomes
(a proper distribution over the ``T + 1`` outcomes). Hypotheses that predict no contact by
``tau``, or an earlier one, lose about ``log(T / eps)`` nats. With ``contact_window = k > 0``
the ``1 - eps`` is spread over the ``n_i`` stops within ``k`` timesteps of ``s_i`` and
``eps`` over the other ``T + 1 - n_i`` outcomes. ``calibrated`` replaces that ad-hoc noise
by ``p(tau | s_i, primitive)`` estimated from physics rollouts (:mod:`nbpe.gain.outcome`:
smoothed tables of the offset observed - predicted, a stop elsewhere, a missed stop, a stop
where none was predicted). With ``contact_margin > 0`` the stop ``s_i`` is predicted from the
spheres grown by that margin while the free space stays the sweep's own spheres' (two sets of
fields), so a geometry grown to touch when the real hand does never declares free the surface
it stopped at.

**Gain (eqs. 16-19).** ``w'_i(tau) ∝ w_i exp(L_i(tau) [+ log p(tau | i)])`` and
``KL(tau) = sum_i w'_i (log w'_i - log w_i)``. The expected gain is
``sum_{tau=0..T} p(tau) KL(tau)`` where ``p(tau)`` is eq. 14's stop distribution under
``free_space`` (as in the paper: the stop only weights the outcomes) and the predictive
``sum_i w_i p(tau | i)`` under ``free_space_and_contact`` (the expected gain is then the mutual
information between pose and outcome). Eq. 17's gain density is ``KL`` per outcome, returned as
``GainResult.kl``. ``a* = argmax`` of ``gain - impact_weight * impact`` over valid actions, with
``impact`` the probability of a rigid-contact stop (the F/T-threshold stops that push the
object); ``impact_weight = 0`` (default) is the paper's criterion.

Scale
-----
The scorer maps over chunks of ``chunk_size`` actions (``lax.map`` over chunks, ``vmap`` within
one), so memory grows with the chunk, not with ``A``. Within a chunk the fields are laid out
action-minor, ``[R, C, NF]``: each model point gathers one contiguous row holding all ``C``
actions' first times (one random access per point per chunk, coalesced on GPUs). The fields
cover only the bounding box of the belief's cells (``GainConfig.region``), which is all any
hypothesis reads: less memory to clear per action and a working set that stays in cache.
:func:`bytes_per_action` estimates one
action's working set; for the SoftHand-like robot (89 spheres, 65 of them in a 1 cm radius
class, L = 15, NJ = 19), P = 500 and 5 mm cells: about 19 MB at H = 512, T = 32 on a 64^3 grid
(fields 5.3, raster 5.4, gathered rows 3.9, deflection 4.0) and about 52 MB at H = 1024,
T = 64 on a 96^3 grid (fields 16.5, raster 10.8, gathered 7.8, deflection 16.0): a chunk of 32
needs under 2 GB, whatever ``A``. Per action the work is a raster of ``T * sum_s C_s W_s`` cells
(the scatter), ``H * P`` row gathers of ``NF`` bytes, and ``T * H * 3 L * NJ`` multiply-adds
for the deflection. With a mesh
the action axis is split over devices by ``shard_map`` (belief and grid replicated) and every
device maps over its own chunks: results are identical to one device because every chunk runs
the same program.
"""

from nbpe.gain.config import GainConfig, GainResult, radius_classes_for
from nbpe.gain.outcome import OutcomeModel, default_outcome_model
from nbpe.gain.scorer import bytes_per_action, make_scorer
from nbpe.gain.update import first_occupancy, outcome_posteriors, swept_cells, update_belief

__all__ = [
    "GainConfig", "GainResult", "OutcomeModel", "bytes_per_action", "default_outcome_model",
    "first_occupancy", "make_scorer", "outcome_posteriors", "radius_classes_for", "swept_cells",
    "update_belief",
]
