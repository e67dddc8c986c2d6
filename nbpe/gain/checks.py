"""Input validation shared by the scorer and the one-action functions: shapes of sweeps,
beliefs and grids, and whether a value is concrete (not traced) so it can be range-checked."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from nbpe.belief import Belief
from nbpe.gain.config import _DTYPES, GainConfig
from nbpe.occupancy import GridSpec
from nbpe.types import Sweep


def _sweep_sizes(sweep: Sweep) -> tuple[int, int, int, int]:
    """``(T, S, L, NJ)`` of one (unbatched) sweep; ``ValueError`` on inconsistent shapes."""
    if not isinstance(sweep, Sweep):
        raise ValueError(f"sweep_fn must return an nbpe.types.Sweep, got {type(sweep).__name__}")
    c = jnp.shape(sweep.centers)
    if len(c) != 3 or c[-1] != 3:
        raise ValueError(f"Sweep.centers must be [T, S, 3] for one action, got {c}")
    t, s = c[0], c[1]
    if t < 1:
        raise ValueError("Sweep.centers has no timesteps (T = 0)")
    for name in ("radii", "rigid", "link"):
        if jnp.shape(getattr(sweep, name)) != (s,):
            raise ValueError(f"Sweep.{name} must be [S] = [{s}], got "
                             f"{jnp.shape(getattr(sweep, name))}")
    j = jnp.shape(sweep.contact_jac)
    if len(j) != 4 or j[0] != t or j[2] != 3:
        raise ValueError(f"Sweep.contact_jac must be [T, L, 3, NJ] with T = {t}, got {j}")
    nl, nj = j[1], j[3]
    if jnp.shape(sweep.compliance) != (nj, nj):
        raise ValueError(f"Sweep.compliance must be [NJ, NJ] = [{nj}, {nj}], got "
                         f"{jnp.shape(sweep.compliance)}")
    return t, s, nl, nj


def _check_time_dtype(t: int, config: GainConfig) -> None:
    limit = int(jnp.iinfo(_DTYPES[config.field_dtype]).max)
    if t > limit:
        raise ValueError(f"Sweep has T = {t} timesteps but field_dtype={config.field_dtype!r} "
                         f"holds at most {limit}; use a wider GainConfig.field_dtype")


def _check_belief(belief: Belief, spec: GridSpec) -> tuple[int, int]:
    if not isinstance(belief, Belief):
        raise ValueError(f"belief must be an nbpe.belief.Belief, got {type(belief).__name__}")
    cs = jnp.shape(belief.cells)
    if len(cs) != 2:
        raise ValueError(f"belief.cells must be [H, P], got {cs}")
    h, p = cs
    if jnp.shape(belief.log_w) != (h,):
        raise ValueError(f"belief.log_w must be [H] = [{h}], got {jnp.shape(belief.log_w)}")
    if jnp.shape(belief.normals) != (h, p, 3):
        raise ValueError(f"belief.normals must be [H, P, 3] = [{h}, {p}, 3], got "
                         f"{jnp.shape(belief.normals)}")
    if not jnp.issubdtype(jnp.result_type(belief.cells), jnp.integer):
        raise ValueError(f"belief.cells must be integer flat cell indices, got "
                         f"{jnp.result_type(belief.cells)}")
    if h < 1:
        raise ValueError("belief has no hypotheses (H = 0)")
    return h, p


def _check_log_odds(log_odds: Any, spec: GridSpec) -> None:
    if jnp.shape(log_odds) != (spec.num_cells,):
        raise ValueError(f"log_odds must be [G] = [{spec.num_cells}] for grid {spec.shape}, got "
                         f"{jnp.shape(log_odds)}")


def _is_traced(x: Any) -> bool:
    """Whether ``x`` is a tracer (an abstract value under ``jit``/``vmap``), which has no value
    to validate or to size a compiled program from.

    JAX has no public predicate for this; ``jax.core.Tracer`` is the base class of every traced
    value. This is the package's only use of it, and ``tests/test_gain.py`` fails loudly if it
    moves."""
    return isinstance(x, jax.core.Tracer)
