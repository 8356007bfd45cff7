"""The estimator interface shared by the isothermal reference and the Kalman filter.

An estimator is pure: no I/O, no clock. Time comes from the measurements' timestamps,
so replay and the live daemon produce identical estimates from identical inputs.
"""

from __future__ import annotations

from typing import Protocol

from rtrate.samples import Estimate, Measurement

ESTIMATOR_CODES = {"isothermal": 0, "kalman": 1}  # DIAG_Estimator values


class Estimator(Protocol):
    """Turns paired measurements, in timestamp order, into estimates."""

    name: str

    def update(self, measurement: Measurement) -> Estimate:
        """Consume one measurement and return the estimate at its timestamp."""
        ...

    def reset(self) -> None:
        """Forget all state (after an input outage or a timestamp jump)."""
        ...
