"""Prior pose belief from one depth view (paper §III-A, eq. 1; Detry & Piater 2010).

The scene surface is a kernel density over position and surface normal, built from the view's
points; a pose ``x`` is scored by the Monte-Carlo estimate of eq. 1, the mean over model points
``a`` (moved by ``x``) of the scene density at ``t_x(a)``:

    phi_B(y, n) = (1 / N) sum_k exp(-|y - b_k|^2 / (2 sigma^2)) * exp(kappa (n . n_k - 1))

a Gaussian position kernel times a von-Mises-Fisher-like kernel on the angle between normals.
Kernels are unnormalised (each lies in ``[0, 1]``): eq. 1's normaliser ``N`` cancels in the
Metropolis-Hastings ratios and in the weight normalisation, and dropping it keeps log-scores
comparable while the bandwidth anneals. Hidden model points simply find no density (eq. 1 is
not visibility-aware: that is the occupancy reweighting's job, eqs. 2-3, which therefore counts
only the observed free space: ``nbpe.belief.OccupancyEvidence``).

The scene: the view's usable points (valid, finite and, for table scenes, above the table top:
the known support plane is not the object) subsampled to a static size, with normals
re-estimated by PCA over a neighbourhood (depth-image normals are noisy).

Poses are sampled by ``H`` independent simulated-annealing Metropolis-Hastings chains run at
once (``vmap`` over chains, ``lax.scan`` over steps). A proposal is either a data-driven jump
(the best of a few alignments of a random model point + normal with a random scene point +
normal; the angle about the normal either matches the two points' principal curvature
directions or is uniform) or a local Gaussian SE(3) perturbation; temperature, kernel
bandwidth, normal concentration and perturbation scale anneal geometrically from start to end
values. The chains' final poses are optionally refined by Adam on the smooth score (tangent
coordinates: position offset + rotation vector), scored once more exactly with a model-point
set common to all chains, and chains far below the best are marked rejected (slots kept, so
``H`` is static). For table scenes a smooth penalty keeps the object on, not in or above, the
table.

Speed: the exact estimate costs ``M x N`` kernel evaluations per pose (model x scene points).
The chains therefore score poses on a *gridded* copy of the same density: for each of
``n_levels`` bandwidths the scene points are splatted (trilinear) onto a ``grid_size^3`` lattice
around the visible object and blurred with the Gaussian position kernel (separable, as
matrix products), giving the density ``D(y)`` and the normal-weighted density ``V(y)``; a pose
is then scored from ``8`` trilinear gathers per model point, with the normal kernel evaluated
at the local mean normal direction and widened by the local spread of the scene normals (see
:func:`_grid_log_overlap`). Without the normal kernel this is the same KDE up to
interpolation; with it, it ranks poses like the exact score (correlation > 0.95 in the tests).
The refinement uses the finest level; the final scores that weight the hypotheses and decide
rejection are the exact pairwise estimate (:func:`overlap_score`).

The scene->model term (``explain_weight > 0``). Eq. 1 asks whether the model's points land on
the scene, never whether the scene's points are accounted for: a hypothesis that turns an
observed feature (a mug's handle in view) behind the body loses almost nothing under eq. 1,
and the occupancy evidence, which counts only the free space it enters, cannot see what it
leaves unexplained. The term adds ``-w (1 - e(x))`` to the log-score, ``e(x)`` the fraction of
the scene points within ``explain_margin`` (softly, at the step's bandwidth) of the model
surface at ``x`` (:func:`explained_fraction`); a hypothesis hiding a feature that is a share
``f`` of the view loses ``w f`` nats. The model surface is the union of discs around the model
points (the points alone are a few mm apart); its distance is tabulated once per call on an
object-frame lattice (:class:`ModelField`), so a scene point costs one inverse pose and one
trilinear lookup. The chains use ``explain_points`` random scene points per step (shared by
the current and the proposed pose), the refinement a fixed subset, the final scores every
scene point. Scene points that no pose can explain (clutter, an unsegmented neighbour) lower
``e`` by the same share for every hypothesis, so the term is robust to them by construction;
points on the table are cropped before.

Bandwidths are tied to the object's size: ``extent`` is the largest edge of the axis-aligned
bounding box of the surface samples in the object frame (0.113 m for the built-in mug with its
handle), so ``sigma_pos_end = 0.02 * extent`` is about 2.3 mm and ``sigma_pos_start = 0.1 *
extent`` about 1.1 cm.
"""

from nbpe.prior.config import PriorConfig, PriorSample
from nbpe.prior.density import SceneDensity, build_scene_density
from nbpe.prior.explain import (
    ModelField,
    build_model_field,
    explained_fraction,
    surfel_distance,
    surfel_radius,
)
from nbpe.prior.overlap import object_extent_of, overlap_score, prepare_scene
from nbpe.prior.proposals import principal_directions, smooth_normals
from nbpe.prior.sampler import prior_log_weights, sample_prior, score_poses

__all__ = [
    "ModelField", "PriorConfig", "PriorSample", "SceneDensity", "build_model_field",
    "build_scene_density", "explained_fraction", "object_extent_of", "overlap_score",
    "prepare_scene", "principal_directions", "prior_log_weights", "sample_prior",
    "score_poses", "smooth_normals", "surfel_distance", "surfel_radius",
]
