"""The paper's isothermal estimator: dp_i/dt = p_i p_d R θ_a/(r_s V) = K p_i p_d (eq. 10).

With ``estimator.rate_output: dpb_dt`` it adds the lag compensation of
rtrate.estimators.lagcomp (β = K p_i, φ = −K p_d dp_i/dt), so that RATE_DpDt carries
dp_b/dt = dp_i/dt + dp_d/dt; the default (null or dpi_dt) is the paper's dp_i/dt.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from rtrate.config.model import Config
from rtrate.estimators.base import EstimateValues, EstimatorBase
from rtrate.estimators.lagcomp import lag_compensated_rate
from rtrate.physics import LAMINAR_REYNOLDS_LIMIT, mass_flow_kg_s, viscosity_pa_s
from rtrate.values import (
    HEALTH_LAMINAR_LIMIT,
    HEALTH_TEMP_SENSOR_USED,
    Health,
)

_OK, _DEGRADED = Health.OK, Health.DEGRADED  # bound once: an enum lookup 0.3 µs, a global 0.02


class IsothermalEstimator(EstimatorBase):
    """Reference estimator: the container is assumed to stay at ambient temperature.

    RATE_DpDt carries dp_i/dt, as in the paper (dp_b/dt with rate_output dpb_dt). The
    status is DEGRADED while the capillaries' Reynolds number exceeds the laminar limit
    (eq. 11) or p_d is at the differential sensor's full scale, where Poiseuille's law no
    longer holds.
    """

    name = "isothermal"

    def __init__(self, config: Config) -> None:
        self._gas = config.gas
        self._tube = config.device.tube
        self._volume_m3 = config.device.volume_m3
        self._theta_a_k = config.ambient.temperature_k
        self._k_per_pa_s = config.rate_coefficient_per_pa_s()
        self._mu_pa_s = viscosity_pa_s(self._theta_a_k, self._gas)
        self._pd_full_scale_pa = config.device.pd_full_scale_pa
        self._re_limit = min(config.device.max_reynolds, LAMINAR_REYNOLDS_LIMIT)
        # Per-frame constants, each evaluated exactly as rtrate.physics evaluates it:
        # G = V/(R θ_a) · dp_i/dt (mass_flow_kg_s), Re = 2 |G| / (n π r μ) (reynolds_number)
        self._g_per_rate = mass_flow_kg_s(1.0, self._volume_m3, self._theta_a_k, self._gas)
        tube = self._tube
        self._re_denominator = tube.channels * math.pi * tube.radius_m * self._mu_pa_s
        # rate_output dpb_dt: dp_b/dt with the lag compensation (default: the paper's dp_i/dt)
        self._dpb_output = config.estimator.rate_output == "dpb_dt"
        self._last: tuple[float, float] | None = None  # (t, p_d) of the previous sample
        self.rates_many: Callable[[np.ndarray, np.ndarray],
                                  tuple[np.ndarray, np.ndarray, np.ndarray]] | None = (
            None if self._dpb_output else self._rates_many)
        """(RATE_DpDt Pa/s, p_b Pa, DEGRADED) of many samples at once (numpy arrays of p_i and
        p_d, Pa), as :meth:`update_values` computes them one by one: the same IEEE operations
        in the same order. None with the lag compensation (rate_output dpb_dt), whose every
        sample depends on the one before (rtrate.pipeline.runs then goes frame by frame)."""

    def reset(self) -> None:
        """The isothermal formula keeps no state (the lag compensation its last sample)."""
        self._last = None

    def update_values(
        self,
        t_s: float,
        p_i_pa: float,
        p_d_pa: float,
        theta_sensor_k: float | None,
        p_i_timestamp_s: float | None,
    ) -> EstimateValues:
        """Rate, brake pressure and operating point for one paired measurement (floats)."""
        # dp_i/dt = K p_i p_d  (eq. 10)
        rate_i = self._k_per_pa_s * p_i_pa * p_d_pa
        rate_pa_s = self._lag_compensated(t_s, p_i_pa, p_d_pa, rate_i) if self._dpb_output else rate_i
        # Re = 2 |G|/(n π r μ), G = V/(R θ_a) dp_i/dt  (eqs. 4, 11)
        reynolds = 2.0 * abs(self._g_per_rate * rate_i) / self._re_denominator
        bits = 0
        health = _OK
        if reynolds > self._re_limit or abs(p_d_pa) >= self._pd_full_scale_pa:
            bits |= HEALTH_LAMINAR_LIMIT
            health = _DEGRADED
        theta = self._theta_a_k
        if theta_sensor_k is not None:
            theta = theta_sensor_k
            bits |= HEALTH_TEMP_SENSOR_USED
        # T = 1/(K p_i), p_i at least 1 Pa  (eq. 15, physics.time_constant_s)
        p_i_floor = 1.0 if 1.0 > p_i_pa else p_i_pa  # noqa: FURB136 (max(): 0.4 µs, this 0.05)
        time_constant = 1.0 / (self._k_per_pa_s * p_i_floor)
        # p_b = p_i + p_d
        return (t_s, rate_pa_s, p_i_pa + p_d_pa, theta, health, reynolds, time_constant, bits)

    def _rates_many(self, p_i_pa: np.ndarray, p_d_pa: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:attr:`rates_many`."""
        # dp_i/dt = K p_i p_d  (eq. 10)
        rate_i = self._k_per_pa_s * p_i_pa * p_d_pa
        # Re = 2 |G|/(n π r μ), G = V/(R θ_a) dp_i/dt  (eqs. 4, 11)
        reynolds = 2.0 * np.abs(self._g_per_rate * rate_i) / self._re_denominator
        degraded = (reynolds > self._re_limit) | (np.abs(p_d_pa) >= self._pd_full_scale_pa)
        # p_b = p_i + p_d
        return rate_i, p_i_pa + p_d_pa, degraded

    def _lag_compensated(self, t: float, p_i: float, p_d: float, rate_i: float) -> float:
        """dp_b/dt = dp_i/dt + dp_d/dt|_k (lagcomp.py with β = K p_i, φ = −K p_d dp_i/dt)."""
        last, self._last = self._last, (t, p_d)
        if last is None or not 0.0 < t - last[0] < 0.05 or not math.isfinite(p_d - last[1]):
            return rate_i
        k = self._k_per_pa_s
        rate_b, _ = lag_compensated_rate(rate_i, p_d - last[1], t - last[0], k * p_i, -k * p_d * rate_i)
        return rate_b
