# The paper's simulation case (Hu et al., Sensors 2022, §3 and Figs. 13-14): supply
# 0.6 MPa gauge, one valve with C = 2.2 dm3/(s bar), b = 0.38, Table 1 chamber, the final
# device (V = 4.0e-5 m3, n = 54, r = 0.4 mm, L = 100 mm, h_i S_i = 1.12 W/K).
# Inflate, hold, exhaust, so the log has both flow directions.
description: "paper case: 0.6 MPa gauge supply, C = 2.2 dm3/(s bar); apply at 0.05 s, hold at 0.65 s, exhaust at 0.8 s"
duration_s: 2.0
supply:
  pressure_pa: 701325.0      # 0.6 MPa gauge + 101325 Pa
  temperature_k: 293.0
valve:
  apply: {conductance_m3_s_pa: 2.2e-8, critical_ratio: 0.38}
  exhaust: {conductance_m3_s_pa: 2.2e-8, critical_ratio: 0.38}
  schedule:
    - [0.05, apply]
    - [0.65, hold]
    - [0.8, exhaust]
container:
  volume_m3: 4.0e-5
  hs_w_k: 1.12
tube:
  channels: 54
  radius_m: 4.0e-4
  length_m: 0.1
