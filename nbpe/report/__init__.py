"""Figures of a run, as PNG files (headless), and the run folder.

Every figure is drawn on a :class:`matplotlib.figure.Figure` with the Agg canvas directly, never
through ``pyplot``: nothing needs a display, no global figure state leaks between calls, and
importing this module does not change the backend of a user's interactive session.
Every function writes its PNG atomically (temp file in the same folder, then rename), creates
the parent folder, and returns the path written.

Modules: ``figures`` (pose belief, occupancy and episode figures), ``run_folder``
(``metrics.json`` and its schema, ``report.md``, :func:`write_run`, :func:`write_multi_run`).
"""

from nbpe.report.figures import (
    plot_action,
    plot_belief_cloud,
    plot_episode_curves,
    plot_occupancy,
    plot_turn_search,
)
from nbpe.report.run_folder import (
    METRICS_SCHEMA,
    STEP_SCHEMA,
    metrics_of,
    validate_metrics,
    write_multi_run,
    write_run,
)

__all__ = [
    "METRICS_SCHEMA", "STEP_SCHEMA", "metrics_of", "plot_action", "plot_belief_cloud",
    "plot_episode_curves", "plot_occupancy", "plot_turn_search", "validate_metrics",
    "write_multi_run", "write_run",
]
