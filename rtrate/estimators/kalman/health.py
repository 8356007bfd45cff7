"""The Kalman estimator's input checks, health bits and status (kalman.py).

Health bits of an estimate (rtrate.values, DIAG_Health)::

    FILTER_RESET            after a reset in operation or a model mismatch, until converged
    CORRECTION_UNAVAILABLE  not converged: σ_θ > theta_valid_sigma or σ(ṗ_i) > rate_valid_sigma,
                            or the mean NIS above 6 (the filter does not fit the data)
    LAMINAR_LIMIT           Re > min(max_reynolds, 2000), or |p_d| at the sensor's full scale
    OFFSET_AT_BOUND         the learned p_d offset at its limit
    TEMP_SENSOR_USED        a TI_SENSOR reading passed the gate within 2 periods + 0.5 s

Health is INITIALISING during the warm-up, else DEGRADED if any but TEMP_SENSOR_USED is
set, else OK. :class:`FilterGuard` keeps the filter itself healthy: x physical, P positive
definite, and a diverged filter (θ implausible, p_i ≤ 0, not finite) detected.
"""

from __future__ import annotations

import math

from rtrate.config.model import Config
from rtrate.estimators.kalman.core import ContainerEKF
from rtrate.estimators.kalman.model import I_CHAMBER, I_H, I_P, I_SENSOR, I_THETA
from rtrate.physics import LAMINAR_REYNOLDS_LIMIT
from rtrate.values import (
    HEALTH_CORRECTION_UNAVAILABLE,
    HEALTH_FILTER_RESET,
    HEALTH_LAMINAR_LIMIT,
    HEALTH_OFFSET_AT_BOUND,
    HEALTH_TEMP_SENSOR_USED,
    Estimate,
    Health,
    Measurement,
)

_PD_SIGNAL_LIMIT_PA = 32255.0  # PD_Pressure range
_PI_SIGNAL_LIMIT_PA = 1.2851e6  # PI_Pressure range
_THETA_PLAUSIBLE_K = (150.0, 500.0)
_NIS_DIVERGING = 6.0  # mean NIS above this: the filter does not fit the data
_FLOOR_EVERY = 64  # steps between eigenvalue checks of P
DEGRADING_BITS = (HEALTH_FILTER_RESET | HEALTH_CORRECTION_UNAVAILABLE | HEALTH_LAMINAR_LIMIT
              | HEALTH_OFFSET_AT_BOUND)


def measurement_ok(m: Measurement, min_p_i_pa: float) -> bool:
    """Finite, within the signals' ranges, p_b > 0, and a plausible temperature reading."""
    t, p_i, p_d = m.timestamp_s, m.p_i_pa, m.p_d_pa
    if not (math.isfinite(t) and math.isfinite(p_i) and math.isfinite(p_d)):
        return False
    if (not min_p_i_pa <= p_i <= _PI_SIGNAL_LIMIT_PA or abs(p_d) > _PD_SIGNAL_LIMIT_PA
            or p_i + p_d <= 0.0):
        return False
    if m.p_i_timestamp_s is not None and not math.isfinite(m.p_i_timestamp_s):
        return False
    th = m.theta_sensor_k
    lo, hi = _THETA_PLAUSIBLE_K
    return th is None or (math.isfinite(th) and lo <= th <= hi)


class HealthRules:
    """The thresholds of the health bits, from the config; see the module docstring."""

    __slots__ = ("_pd_full_scale_pa", "_re_limit", "_temp_sensor_window_s",
                 "rate_valid_sigma_pa_s", "theta_valid_var_k2")

    def __init__(self, config: Config) -> None:
        kc = config.estimator.kalman
        dev = config.device
        self.theta_valid_var_k2 = kc.theta_valid_sigma_k**2  # K²
        self.rate_valid_sigma_pa_s = kc.rate_valid_sigma_pa_s
        self._re_limit = min(dev.max_reynolds, LAMINAR_REYNOLDS_LIMIT)
        self._pd_full_scale_pa = dev.pd_full_scale_pa
        self._temp_sensor_window_s = 2.0 * kc.theta_sensor_period_s + 0.5

    def converged(self, var_theta_k2: float, sigma_rate_pa_s: float) -> bool:
        """True when σ_θ² (K²) and σ of dp_i/dt (Pa/s) are within the valid limits."""
        return (var_theta_k2 <= self.theta_valid_var_k2
                and sigma_rate_pa_s <= self.rate_valid_sigma_pa_s)

    def bits(
        self, resetting: bool, converged: bool, nis: float, reynolds: float, p_d_pa: float,
        offset_at_bound: bool, since_theta_ok_s: float,
    ) -> int:
        """The health bits of one estimate (``resetting``: a reset not yet converged)."""
        bits = 0
        if resetting:
            bits |= HEALTH_FILTER_RESET
        if not converged or nis > _NIS_DIVERGING:
            bits |= HEALTH_CORRECTION_UNAVAILABLE
        if reynolds > self._re_limit or abs(p_d_pa) >= self._pd_full_scale_pa:
            bits |= HEALTH_LAMINAR_LIMIT
        if offset_at_bound:
            bits |= HEALTH_OFFSET_AT_BOUND
        if since_theta_ok_s <= self._temp_sensor_window_s:
            bits |= HEALTH_TEMP_SENSOR_USED
        return bits


class FilterGuard:
    """Keeps x physical and P positive definite; tells a diverged filter (see module doc)."""

    __slots__ = ("_ln_h_range", "_theta_b_range", "_var_b_max")

    def __init__(self, config: Config) -> None:
        kc = config.estimator.kalman
        theta_a = config.ambient.temperature_k
        ln_h_nominal = math.log(config.device.heat_transfer_w_k)
        self._ln_h_range = (ln_h_nominal - math.log(kc.heat_transfer_ratio_limit),
                            ln_h_nominal + math.log(kc.heat_transfer_ratio_limit))
        self._theta_b_range = (theta_a - 80.0, theta_a + 150.0)
        self._var_b_max = kc.chamber_temperature_max_sigma_k**2

    def condition(self, ekf: ContainerEKF, steps: int) -> bool:
        """Clamp x and repair P after step ``steps`` (1, 2, ...); False if the filter diverged."""
        # (the clamps and cap_variance's test written out: three calls fewer a step)
        x = ekf.x
        lo, hi = self._ln_h_range
        v = x[I_H]
        if v < lo:
            x[I_H] = lo
        elif v > hi:
            x[I_H] = hi
        lo, hi = self._theta_b_range
        v = x[I_CHAMBER]
        if v < lo:
            x[I_CHAMBER] = lo
        elif v > hi:
            x[I_CHAMBER] = hi
        P = ekf.P
        if P[I_CHAMBER][I_CHAMBER] > self._var_b_max:
            ekf.cap_variance(I_CHAMBER, self._var_b_max)  # θ_b unobserved for long
        if (steps % _FLOOR_EVERY == 0 or P[0][0] <= 0.0 or P[1][1] <= 0.0 or P[2][2] <= 0.0
                or P[3][3] <= 0.0 or P[4][4] <= 0.0):
            ekf.floor_eigenvalues()
        lo, hi = _THETA_PLAUSIBLE_K
        return lo < x[I_THETA] < hi and x[I_P] > 0.0 and x[I_SENSOR] > 0.0 and ekf.finite()


def health_of(bits: int, t_s: float, warm_until_s: float) -> Health:
    """INITIALISING before ``warm_until_s``, else DEGRADED for a degrading bit, else OK."""
    if t_s < warm_until_s:
        return Health.INITIALISING
    return Health.DEGRADED if bits & DEGRADING_BITS else Health.OK


def invalid_estimate(
    t_s: float, temperature_k: float, heat_transfer_w_k: float, pd_offset_pa: float
) -> Estimate:
    """The estimate for a measurement that failed :func:`measurement_ok`: no rate, DEGRADED."""
    return Estimate(
        timestamp_s=t_s,
        rate_pa_s=math.nan,
        pressure_pa=math.nan,
        temperature_k=temperature_k,
        health=Health.DEGRADED,
        reynolds=0.0,
        time_constant_s=0.0,
        health_bits=HEALTH_CORRECTION_UNAVAILABLE,
        pd_offset_pa=pd_offset_pa,
        heat_transfer_w_k=heat_transfer_w_k,
    )
