"""Next best touch or non-touch: the fast stop model (paper eqs. 10-15), the measurement update
(eqs. 8-9) and the expected information gain (eqs. 16-19), for thousands of actions at once.

Shapes: ``A`` actions, ``H`` hypotheses, ``P`` model points, ``T`` timesteps, ``S`` robot
spheres, ``L`` compliant links, ``NJ`` hand joints, ``G`` grid cells, ``NF = 1 + L`` fields.

Modules, in the order of the computation:

- :mod:`~nbpe.gain.config`: :class:`GainConfig` (static, hashable), :class:`GainResult`,
  :class:`ModePlanning`, :func:`radius_classes_for`;
- :mod:`~nbpe.gain.raster`: the robot's first-occupancy fields on the grid (eqs. 6-7);
- :mod:`~nbpe.gain.stop`: the stop model (eqs. 10-15);
- :mod:`~nbpe.gain.stop_kernel`: the deflection stop as one Pallas kernel on NVIDIA GPUs;
- :mod:`~nbpe.gain.outcome`: the calibrated outcome model ``p(tau | s_i, primitive)``;
- :mod:`~nbpe.gain.measurement`: the free-space (and contact) likelihood of every outcome
  (eqs. 8-9) and the gain terms (eqs. 16-18);
- :mod:`~nbpe.gain.scorer`: :func:`make_scorer`, the chunked, sharded scorer and the argmax
  (eq. 19), and :func:`bytes_per_action`;
- :mod:`~nbpe.gain.update`: one executed action: :func:`update_belief`,
  :func:`outcome_posteriors`, :func:`swept_cells`, :func:`first_occupancy`; and the stop
  evidence of several at any poses, :func:`executed_stop_log_likelihood` (from
  :func:`executed_stop_fields`);
- :mod:`~nbpe.gain.checks`: input validation.
"""

from nbpe.gain.config import GainConfig, GainResult, ModePlanning, radius_classes_for
from nbpe.gain.outcome import OutcomeModel, default_outcome_model
from nbpe.gain.scorer import bytes_per_action, make_scorer
from nbpe.gain.update import (
    executed_stop_fields,
    executed_stop_log_likelihood,
    first_occupancy,
    outcome_posteriors,
    swept_cells,
    update_belief,
)

__all__ = [
    "GainConfig", "GainResult", "ModePlanning", "OutcomeModel", "bytes_per_action",
    "default_outcome_model",
    "executed_stop_fields", "executed_stop_log_likelihood",
    "first_occupancy", "make_scorer", "outcome_posteriors",
    "radius_classes_for", "swept_cells", "update_belief",
]
