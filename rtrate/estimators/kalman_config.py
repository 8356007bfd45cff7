"""Parameters of the temperature-correction Kalman estimator (``estimator.kalman``)."""

from __future__ import annotations

from dataclasses import dataclass

from rtrate.configschema import Section


@dataclass(frozen=True, slots=True)
class KalmanConfig:
    """Noise levels, gates and the robustness options of the Kalman estimator."""

    pi_noise_pa: float  # p_i measurement noise (1 σ)
    pd_noise_pa: float  # p_d measurement noise (1 σ)
    theta_process_noise_k2_s: float  # random-walk intensity of the container temperature
    theta_sensor_noise_k: float  # TI_SENSOR noise (1 σ)
    theta_sensor_lag_s: float  # TI_SENSOR first-order lag
    gate_sigma: float  # innovations beyond this many σ are rejected
    estimate_heat_transfer: bool
    estimate_pd_offset: bool
    pd_offset_limit_pa: float
    pd_derivative_cutoff_hz: float  # low-pass of the dp_d/dt lag compensation


def parse_kalman_config(s: Section) -> KalmanConfig:
    """Validate the ``estimator.kalman`` section."""
    config = KalmanConfig(
        pi_noise_pa=s.number("pi_noise_pa", 40.0, min_value=0.0, max_value=1e5, exclusive_min=True, unit="Pa"),
        pd_noise_pa=s.number("pd_noise_pa", 2.0, min_value=0.0, max_value=1e4, exclusive_min=True, unit="Pa"),
        theta_process_noise_k2_s=s.number("theta_process_noise_k2_s", 1.0, min_value=0.0, max_value=1e6, unit="K²/s"),
        theta_sensor_noise_k=s.number("theta_sensor_noise_k", 0.5, min_value=0.0, max_value=50.0, exclusive_min=True, unit="K"),
        theta_sensor_lag_s=s.number("theta_sensor_lag_s", 2.0, min_value=0.0, max_value=600.0, unit="s"),
        gate_sigma=s.number("gate_sigma", 5.0, min_value=1.0, max_value=100.0, unit="σ"),
        estimate_heat_transfer=s.boolean("estimate_heat_transfer", True),
        estimate_pd_offset=s.boolean("estimate_pd_offset", True),
        pd_offset_limit_pa=s.number("pd_offset_limit_pa", 100.0, min_value=0.0, max_value=3200.0, unit="Pa"),
        pd_derivative_cutoff_hz=s.number("pd_derivative_cutoff_hz", 80.0, min_value=1.0, max_value=500.0, unit="Hz"),
    )
    s.done()
    return config
