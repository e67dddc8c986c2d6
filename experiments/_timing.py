"""Timing helpers shared by the benchmark and validation scripts."""

from __future__ import annotations

import jax


class CompileClock:
    """Sums JAX's compile-stage durations (trace, lowering, XLA compile) while ``active``."""

    def __init__(self) -> None:
        self.total = 0.0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._on)

    def _on(self, name: str, secs: float, **_: object) -> None:
        if self.active and name.startswith("/jax/core/compile/"):
            self.total += secs
