# rtrate configuration (version 1). SI units in key names; relative paths resolve
# against this file's directory. Unknown keys are rejected.
version: 1
log_level: info

device:                       # the paper's final design (Hu et al. 2022, section 2.2)
  container_volume_m3: 4.0e-5 # isothermal container, cylinder Ø50 × 20 mm
  tube_channels: 54           # parallel capillaries in the laminar flow resistance tube
  tube_radius_m: 0.4e-3
  tube_length_m: 0.100
  heat_transfer_w_k: 1.12     # h_i·S_i = 10 W/(m²·K) × 0.112 m² (copper wire 300 kg/m³)
  pi_max_pa: 8.0e5            # top of the container pressure range (absolute); p_i above it + 5 % is rejected
  pd_full_scale_pa: 5000.0    # differential sensor range ±5 kPa; |p_d| at it DEGRADED, above it + 5 % rejected
  max_rate_pa_s: 2.0e6        # design maximum rate: 2000 kPa/s (supply 0.6 MPa, C = 2.2 dm³/(s·bar))
  max_time_constant_s: 0.05   # brake response up to 20 Hz
  max_reynolds: 2000.0        # laminar limit of the capillaries

gas:                          # dry air
  gas_constant_j_kg_k: 287.0
  cv_j_kg_k: 718.0
  sutherland_mu0_pa_s: 1.716e-5
  sutherland_t0_k: 273.15
  sutherland_c_k: 110.4

ambient:
  pressure_pa: 101325.0
  temperature_k: 293.0
  density_kg_m3: null         # derived from pressure and temperature; set only on purpose

can:
  interface: socketcan
  channel: can0
  bitrate: null               # SocketCAN: the bitrate is the interface's (systemd-networkd)
  dbc: ../dbc/rtrate.dbc
  inputs:
    p_i: {message: PI_SENSOR, signal: PI_Pressure, counter_signal: PI_Counter, crc_signal: PI_CRC, e2e: true, data_id: 0xFF50}
    p_d: {message: PD_SENSOR, signal: PD_Pressure, counter_signal: PD_Counter, crc_signal: PD_CRC, e2e: true, data_id: 0xFF51}
    theta_i: {enabled: false, message: TI_SENSOR, signal: TI_Temperature, counter_signal: TI_Counter, crc_signal: TI_CRC, e2e: true, data_id: 0xFF52}
  outputs:
    brake_rate: {message: BRAKE_RATE, e2e: true, data_id: 0xFF60}
    diag: {message: RTRATE_DIAG, e2e: true, data_id: 0xFF61}
  kernel_keepalives: true     # SocketCAN: idle keep-alives from the kernel (CAN_BCM), else the loop's

timing:
  max_skew_s: 0.002           # a PD sample pairs only with a PI sample this close
  stale_timeout_s: 0.005      # no valid pair for this long: INVALID_INPUT keep-alive
  keepalive_period_s: 0.010
  diag_period_s: 0.100
  temperature_stale_s: 0.5
  timestamp_jump_s: 1.0       # larger gaps (or time going backwards) reset the pipeline
  shed_after_s: 0.1           # live: sensor frames older than this when read are skipped (counted)

estimator:
  kind: isothermal            # isothermal (paper eq. 10) | kalman (temperature correction)
  rate_output: null           # dpi_dt | dpb_dt; null: isothermal → dpi_dt, kalman → dpb_dt
  isothermal:
    min_p_i_pa: 2.0e4
  kalman:                     # EKF on the container: x = [p_i, θ, ln h_i·S_i, θ_s, θ_b] (docs: rtrate/estimators/kalman.py)
    # measurement noise
    pi_noise_pa: 40.0           # p_i sensor noise (1 σ)
    pi_resolution_pa: 20.0      # PI_Pressure step (0.02 kPa/bit)
    pd_noise_pa: 2.0            # p_d sensor noise (1 σ), enters as input noise
    timestamp_jitter_s: 2.0e-5  # receive-time jitter of a sample (1 σ)
    # process noise
    theta_process_noise_k2_s: 1.0
    heat_transfer_process_noise_per_s: 0.05   # random walk of ln(h_i·S_i)
    flow_model_error: 0.002     # relative error of the laminar flow law (1 σ)
    # optional TI_SENSOR (can.inputs.theta_i.enabled)
    theta_sensor_noise_k: 0.5
    theta_sensor_lag_s: 2.0     # first-order lag of the sensor
    theta_sensor_period_s: 0.1  # a reading is used at most this often
    # gating and health
    gate_sigma: 5.0             # p_i innovations beyond this many σ are rejected
    max_rejections: 3           # ... this many in a row are model error: P is opened up
    theta_init_sigma_k: 1.0     # θ uncertainty at a cold start (at rest)
    theta_reset_sigma_k: 10.0   # ... after a reset in operation
    theta_valid_sigma_k: 10.0   # DEGRADED (correction unavailable) above this σ of θ
    rate_valid_sigma_pa_s: 2.0e4  # ... or above this σ of dp_i/dt
    warmup_s: 0.01              # INITIALISING after a cold start
    max_gap_s: 0.02             # a longer gap between PD samples resets the filter
    compressible_flow: true     # G ∝ p_b² − p_i² (exact laminar flow) instead of 2 p_i p_d
    # gas temperature in the capillaries
    tube_gas_temperature: ntu   # ntu: heat exchange with the tube walls | ambient (the paper)
    tube_nusselt: 3.66          # laminar flow, constant wall temperature
    tube_gas_conductivity_w_m_k: 0.0257
    chamber_temperature_process_noise_k2_s: 500.0
    chamber_temperature_lag_s: 2.0
    chamber_temperature_sigma_k: 10.0
    chamber_temperature_max_sigma_k: 40.0
    # h_i·S_i (device.heat_transfer_w_k is the nominal value)
    estimate_heat_transfer: true
    heat_transfer_sigma_rel: 0.5
    heat_transfer_ratio_limit: 25.0   # the estimate stays within nominal ×/÷ this
    heat_transfer_excitation_k: 2.0   # h is held while |θ − θ_a| is below this
    # p_d zero offset, learned at rest
    estimate_pd_offset: true
    pd_offset_limit_pa: 100.0
    offset_window_s: 0.03       # rest windows of this length
    offset_rate_limit_pa_s: 2000.0  # |dp_i/dt| below this counts as p_i steady
    offset_smoothing: 0.3
    rest_theta_tolerance_k: 1.0
    # output: RATE_DpDt smoother after the lag compensation
    rate_smoother_jerk_pa_s3: 1.0e8   # 0 turns smoothing off
    rate_smoother_jump_sigma: 4.0     # a raw rate this many σ off restarts it (valve switching)
