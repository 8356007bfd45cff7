"""The estimator interface shared by the isothermal reference and the Kalman filter.

An estimator is pure: no I/O, no clock. Time comes from the measurements' timestamps,
so replay and the live daemon produce identical estimates from identical inputs.

An estimator may also offer ``update_values`` (:class:`ValuesEstimator`): the same update
on plain floats, returning the Estimate's fields as a tuple, so that the pipeline builds no
Measurement or Estimate per frame. ``Estimate(*values)`` is then what ``update`` returns.
"""

from __future__ import annotations

from typing import Protocol

from rtrate.values import Estimate, Health, Measurement

ESTIMATOR_CODES = {"isothermal": 0, "kalman": 1}  # DIAG_Estimator values

EstimateValues = tuple[float, float, float, float, Health, float, float, int]
"""An Estimate's first eight fields, in order: timestamp_s, rate_pa_s, pressure_pa,
temperature_k, health, reynolds, time_constant_s, health_bits (the rest at their defaults)."""


class Estimator(Protocol):
    """Turns paired measurements, in timestamp order, into estimates."""

    name: str

    def update(self, measurement: Measurement) -> Estimate:
        """Consume one measurement and return the estimate at its timestamp."""
        ...

    def reset(self) -> None:
        """Forget all state (after an input outage or a timestamp jump)."""
        ...


class ValuesEstimator(Estimator, Protocol):
    """An estimator with a per-frame fast path on floats (optional; see the module doc)."""

    def update_values(
        self,
        t_s: float,
        p_i_pa: float,
        p_d_pa: float,
        theta_sensor_k: float | None,
        p_i_timestamp_s: float | None,
    ) -> EstimateValues:
        """``update(Measurement(t_s, p_i_pa, ...))``'s fields as a tuple, same state change."""
        ...
