"""The paper's isothermal estimator: dp_i/dt = p_i p_d R θ_a/(r_s V) = K p_i p_d (eq. 10)."""

from __future__ import annotations

from rtrate.config import Config
from rtrate.physics import (
    LAMINAR_REYNOLDS_LIMIT,
    mass_flow_kg_s,
    reynolds_number,
    time_constant_s,
    viscosity_pa_s,
)
from rtrate.samples import (
    HEALTH_LAMINAR_LIMIT,
    HEALTH_TEMP_SENSOR_USED,
    Estimate,
    Health,
    Measurement,
)


class IsothermalEstimator:
    """Reference estimator: the container is assumed to stay at ambient temperature.

    RATE_DpDt carries dp_i/dt, as in the paper. The status is DEGRADED while the
    capillaries' Reynolds number exceeds the laminar limit (eq. 11) or p_d is at the
    differential sensor's full scale, where Poiseuille's law no longer holds.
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

    def reset(self) -> None:
        """The isothermal formula keeps no state."""

    def update(self, measurement: Measurement) -> Estimate:
        """Rate, brake pressure and operating point for one paired measurement."""
        p_i = measurement.p_i_pa
        p_d = measurement.p_d_pa
        # dp_i/dt = K p_i p_d  (eq. 10)
        rate_pa_s = self._k_per_pa_s * p_i * p_d
        # Re = 2 |G|/(n π r μ), G = V/(R θ_a) dp_i/dt  (eqs. 4, 11)
        g_kg_s = mass_flow_kg_s(rate_pa_s, self._volume_m3, self._theta_a_k, self._gas)
        reynolds = reynolds_number(g_kg_s, self._tube, self._mu_pa_s)
        bits = 0
        health = Health.OK
        if reynolds > self._re_limit or abs(p_d) >= self._pd_full_scale_pa:
            bits |= HEALTH_LAMINAR_LIMIT
            health = Health.DEGRADED
        theta = self._theta_a_k
        if measurement.theta_sensor_k is not None:
            theta = measurement.theta_sensor_k
            bits |= HEALTH_TEMP_SENSOR_USED
        return Estimate(
            timestamp_s=measurement.timestamp_s,
            rate_pa_s=rate_pa_s,
            # p_b = p_i + p_d
            pressure_pa=p_i + p_d,
            temperature_k=theta,
            health=health,
            reynolds=reynolds,
            # T = 1/(K p_i)  (eq. 15)
            time_constant_s=time_constant_s(max(p_i, 1.0), self._k_per_pa_s),
            health_bits=bits,
        )
