"""Parameters of the temperature-correction Kalman estimator (``estimator.kalman``)."""

from __future__ import annotations

from dataclasses import dataclass

from rtrate.config.schema import Section


@dataclass(frozen=True, slots=True)
class KalmanConfig:
    """Noise levels, gates and the robustness options of the Kalman estimator (SI units)."""

    # measurement noise
    pi_noise_pa: float  # p_i sensor noise (1 σ)
    pi_resolution_pa: float  # p_i quantisation step (PI_Pressure: 20 Pa/bit)
    pd_noise_pa: float  # p_d sensor noise (1 σ), enters the process model as input noise
    timestamp_jitter_s: float  # uncertainty of a sample's timestamp (1 σ)
    # process noise
    theta_process_noise_k2_s: float  # random-walk intensity of the container temperature
    heat_transfer_process_noise_per_s: float  # random-walk intensity of ln(h_i·S_i), 1/s
    flow_model_error: float  # relative error of the laminar flow law (1 σ, white)
    # optional TI_SENSOR
    theta_sensor_noise_k: float  # TI_SENSOR noise (1 σ)
    theta_sensor_lag_s: float  # TI_SENSOR first-order lag
    theta_sensor_period_s: float  # a reading is used at most this often
    # gating and health
    gate_sigma: float  # innovations beyond this many σ are rejected
    max_rejections: int  # this many rejected p_i samples in a row: model error, open P up
    theta_init_sigma_k: float  # θ uncertainty at a cold start (system at rest)
    theta_reset_sigma_k: float  # θ uncertainty after a reset in operation
    theta_valid_sigma_k: float  # above this θ uncertainty the correction is unavailable
    rate_valid_sigma_pa_s: float  # ... and above this uncertainty of dp_i/dt (from P)
    warmup_s: float  # INITIALISING this long after a cold start
    max_gap_s: float  # a gap between PD samples longer than this resets the filter
    compressible_flow: bool  # G from p_b² − p_i² (exact) rather than the paper's 2 p_i p_d
    # gas temperature in the capillaries
    tube_gas_temperature: str  # "ntu": heat exchange with the walls (ε-NTU); "ambient"
    tube_nusselt: float  # laminar Nusselt number of a capillary (constant wall θ: 3.66)
    tube_gas_conductivity_w_m_k: float  # thermal conductivity of the gas
    chamber_temperature_process_noise_k2_s: float  # random walk of the chamber gas θ_b
    chamber_temperature_lag_s: float  # θ_b relaxes to θ_a with this time constant
    chamber_temperature_sigma_k: float  # prior uncertainty of θ_b at a (re)start
    chamber_temperature_max_sigma_k: float  # its uncertainty never grows beyond this
    # h_i·S_i
    estimate_heat_transfer: bool
    heat_transfer_sigma_rel: float  # prior uncertainty of h_i·S_i, relative (1 σ of ln(1 + σ))
    heat_transfer_ratio_limit: float  # the estimate stays within nominal ×/÷ this
    # p_d zero offset
    estimate_pd_offset: bool
    pd_offset_limit_pa: float
    offset_window_s: float  # length of a rest window
    offset_rate_limit_pa_s: float  # |dp_i/dt| below this counts as p_i steady
    offset_smoothing: float  # α of b ← b + α (b_obs − b)
    rest_theta_tolerance_k: float  # rest needs |θ − θ_a| below this
    heat_transfer_excitation_k: float  # h is held while |θ − θ_a| is below this
    # output rate smoother (after the lag compensation)
    rate_smoother_jerk_pa_s3: float  # typical |d²(dp_b/dt)/dt²|; 0 turns smoothing off
    rate_smoother_jump_sigma: float  # a raw rate this many σ off restarts the smoother


def parse_kalman_config(s: Section) -> KalmanConfig:
    """Validate the ``estimator.kalman`` section."""
    config = KalmanConfig(
        pi_noise_pa=s.number("pi_noise_pa", 40.0, min_value=0.0, max_value=1e5, exclusive_min=True, unit="Pa"),
        pi_resolution_pa=s.number("pi_resolution_pa", 20.0, min_value=0.0, max_value=1e4, unit="Pa"),
        pd_noise_pa=s.number("pd_noise_pa", 2.0, min_value=0.0, max_value=1e4, exclusive_min=True, unit="Pa"),
        timestamp_jitter_s=s.number("timestamp_jitter_s", 2e-5, min_value=0.0, max_value=0.01, unit="s"),
        theta_process_noise_k2_s=s.number("theta_process_noise_k2_s", 1.0, min_value=0.0, max_value=1e6, unit="K²/s"),
        heat_transfer_process_noise_per_s=s.number(
            "heat_transfer_process_noise_per_s", 0.05, min_value=0.0, max_value=1e4, unit="1/s"),
        flow_model_error=s.number("flow_model_error", 0.002, min_value=0.0, max_value=0.5),
        theta_sensor_noise_k=s.number("theta_sensor_noise_k", 0.5, min_value=0.0, max_value=50.0, exclusive_min=True, unit="K"),
        theta_sensor_lag_s=s.number("theta_sensor_lag_s", 2.0, min_value=0.0, max_value=600.0, unit="s"),
        theta_sensor_period_s=s.number("theta_sensor_period_s", 0.1, min_value=0.0, max_value=60.0, unit="s"),
        gate_sigma=s.number("gate_sigma", 5.0, min_value=1.0, max_value=100.0, unit="σ"),
        max_rejections=s.integer("max_rejections", 3, min_value=1, max_value=100000),
        theta_init_sigma_k=s.number("theta_init_sigma_k", 1.0, min_value=0.0, max_value=100.0, exclusive_min=True, unit="K"),
        theta_reset_sigma_k=s.number("theta_reset_sigma_k", 10.0, min_value=0.0, max_value=100.0, exclusive_min=True, unit="K"),
        theta_valid_sigma_k=s.number("theta_valid_sigma_k", 10.0, min_value=0.0, max_value=100.0, exclusive_min=True, unit="K"),
        rate_valid_sigma_pa_s=s.number("rate_valid_sigma_pa_s", 2.0e4, min_value=0.0, max_value=1e7, exclusive_min=True, unit="Pa/s"),
        warmup_s=s.number("warmup_s", 0.01, min_value=0.0, max_value=10.0, unit="s"),
        max_gap_s=s.number("max_gap_s", 0.02, min_value=0.001, max_value=10.0, unit="s"),
        compressible_flow=s.boolean("compressible_flow", True),
        tube_gas_temperature=s.choice("tube_gas_temperature", ("ntu", "ambient"), "ntu"),
        tube_nusselt=s.number("tube_nusselt", 3.66, min_value=0.0, max_value=1000.0, exclusive_min=True),
        tube_gas_conductivity_w_m_k=s.number(
            "tube_gas_conductivity_w_m_k", 0.0257, min_value=0.0, max_value=10.0, exclusive_min=True, unit="W/(m·K)"),
        chamber_temperature_process_noise_k2_s=s.number(
            "chamber_temperature_process_noise_k2_s", 500.0, min_value=0.0, max_value=1e7, unit="K²/s"),
        chamber_temperature_lag_s=s.number(
            "chamber_temperature_lag_s", 2.0, min_value=0.0, max_value=1e4, exclusive_min=True, unit="s"),
        chamber_temperature_sigma_k=s.number(
            "chamber_temperature_sigma_k", 10.0, min_value=0.0, max_value=200.0, exclusive_min=True, unit="K"),
        chamber_temperature_max_sigma_k=s.number(
            "chamber_temperature_max_sigma_k", 40.0, min_value=0.0, max_value=500.0, exclusive_min=True, unit="K"),
        estimate_heat_transfer=s.boolean("estimate_heat_transfer", True),
        heat_transfer_sigma_rel=s.number("heat_transfer_sigma_rel", 0.5, min_value=0.0, max_value=10.0),
        heat_transfer_ratio_limit=s.number("heat_transfer_ratio_limit", 25.0, min_value=1.0, max_value=100.0),
        estimate_pd_offset=s.boolean("estimate_pd_offset", True),
        pd_offset_limit_pa=s.number("pd_offset_limit_pa", 100.0, min_value=0.0, max_value=3200.0, unit="Pa"),
        offset_window_s=s.number("offset_window_s", 0.03, min_value=0.01, max_value=60.0, unit="s"),
        offset_rate_limit_pa_s=s.number("offset_rate_limit_pa_s", 2000.0, min_value=0.0, max_value=1e6, unit="Pa/s"),
        offset_smoothing=s.number("offset_smoothing", 0.3, min_value=0.0, max_value=1.0, exclusive_min=True),
        rest_theta_tolerance_k=s.number("rest_theta_tolerance_k", 1.0, min_value=0.0, max_value=50.0, exclusive_min=True, unit="K"),
        heat_transfer_excitation_k=s.number("heat_transfer_excitation_k", 2.0, min_value=0.0, max_value=100.0, unit="K"),
        rate_smoother_jerk_pa_s3=s.number("rate_smoother_jerk_pa_s3", 1e8, min_value=0.0, max_value=1e15, unit="Pa/s³"),
        rate_smoother_jump_sigma=s.number("rate_smoother_jump_sigma", 4.0, min_value=1.0, max_value=1e3, unit="σ"),
    )
    s.done()
    return config
