"""The estimator interface shared by the isothermal reference and the Kalman filter.

An estimator is pure: no I/O, no clock. Time comes from the measurements' timestamps,
so replay and the live daemon produce identical estimates from identical inputs.

One update, two spellings::

    update_values(t_s, p_i_pa, p_d_pa, theta_sensor_k, p_i_timestamp_s) → EstimateValues
    update(measurement) = Estimate(*update_values(*measurement fields))

The pipeline calls ``update_values`` on plain floats (:func:`values_update`), so that it
builds no Measurement per frame; an estimator that has only ``update`` (the
:class:`Estimator` protocol) gets an adapter there. :class:`EstimatorBase` is the other
direction: an estimator written on floats inherits ``update``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Protocol

from rtrate.values import Estimate, Health, Measurement

ESTIMATOR_CODES = {"isothermal": 0, "kalman": 1}  # DIAG_Estimator values

EstimateValues = tuple[float, float, float, float, Health, float, float, int]
"""An Estimate's first eight fields, in order: timestamp_s, rate_pa_s, pressure_pa,
temperature_k, health, reynolds, time_constant_s, health_bits (the rest at their defaults).
An :class:`~rtrate.values.Estimate` is such a tuple, with three more fields."""

MeasurementValues = tuple[float, float, float, float | None, float | None]
"""A Measurement's fields, in order: timestamp_s, p_i_pa, p_d_pa, theta_sensor_k,
p_i_timestamp_s (what the pairer hands the estimator per PD frame)."""

UpdateValues = Callable[[float, float, float, float | None, float | None], "EstimateValues | Estimate"]
"""``update_values`` as the pipeline calls it."""


class Estimator(Protocol):
    """Turns paired measurements, in timestamp order, into estimates."""

    name: str

    def update(self, measurement: Measurement) -> Estimate:
        """Consume one measurement and return the estimate at its timestamp."""
        ...

    def reset(self) -> None:
        """Forget all state (after an input outage or a timestamp jump)."""
        ...


class EstimatorBase(ABC):
    """An estimator written on floats: subclasses give ``update_values`` and ``reset``."""

    name: str

    @abstractmethod
    def update_values(
        self,
        t_s: float,
        p_i_pa: float,
        p_d_pa: float,
        theta_sensor_k: float | None,
        p_i_timestamp_s: float | None,
    ) -> EstimateValues:
        """Consume one measurement given as floats; the Estimate's first eight fields."""

    @abstractmethod
    def reset(self) -> None:
        """Forget all state (after an input outage or a timestamp jump)."""

    def update(self, measurement: Measurement) -> Estimate:
        """Consume one measurement and return the estimate at its timestamp."""
        m = measurement
        return Estimate(*self.update_values(
            m.timestamp_s, m.p_i_pa, m.p_d_pa, m.theta_sensor_k, m.p_i_timestamp_s
        ))


def values_update(estimator: Estimator) -> UpdateValues:
    """The estimator's ``update_values``, or ``update`` on a Measurement built from the floats."""
    update_values: UpdateValues | None = getattr(estimator, "update_values", None)
    if update_values is not None:
        return update_values
    update = estimator.update

    def via_update(
        t_s: float,
        p_i_pa: float,
        p_d_pa: float,
        theta_sensor_k: float | None,
        p_i_timestamp_s: float | None,
    ) -> Estimate:
        return update(Measurement(t_s, p_i_pa, p_d_pa, theta_sensor_k, p_i_timestamp_s))

    return via_update
