"""The suite's one tiny configuration of the default loop, and the test group that shares it.

Compiling the loop's programs (the prior's chains, the candidates, the sweep, the scorer) takes
most of a tiny test's time, and a program compiled once serves every later pipeline of equal
sizes and settings in the same process. So the tests that only need *a* small default loop take
these sizes (``TINY_SIZES``; ``TINY_CLI`` the same as ``nbpe run`` flags, ``TINY_SCRIPT`` with
the prior's steps too, for ``nbpe estimate`` and the experiment scripts) and set
``XDIST_GROUP = GROUP`` in their module: ``conftest.py`` marks each test with its module's group
(its file otherwise), and ``--dist loadgroup`` runs one group's tests in one worker, which then
compiles the loop once for all of them."""

from __future__ import annotations

GROUP = "tiny_default_loop"

TINY_SIZES = dict(n_hypotheses=16, n_points=80, n_candidates=8, n_waypoints=8, prior_steps=30)

_FLAGS = {"n_hypotheses": "--hypotheses", "n_points": "--points", "n_candidates": "--candidates",
          "n_waypoints": "--waypoints", "prior_steps": "--prior-steps"}


def _flags(*names: str) -> list[str]:
    return [x for name in names for x in (_FLAGS[name], str(TINY_SIZES[name]))]


# nbpe run has no --prior-steps (its CPU default is the episode's).
TINY_CLI = _flags("n_hypotheses", "n_points", "n_candidates", "n_waypoints")
TINY_SCRIPT = _flags(*_FLAGS)

# The README's library example's sizes, which test_episode's end-to-end learning assertion
# needs (the true pose keeps weight): those two files form a second group.
SMALL_GROUP = "small_default_loop"

SMALL_SIZES = dict(n_hypotheses=32, n_points=120, n_candidates=16, n_waypoints=12,
                   prior_steps=60)
