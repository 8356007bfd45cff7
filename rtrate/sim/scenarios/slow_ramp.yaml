# Slow service ramp: a proportional valve throttled to a small conductance, so the
# pressure creeps up over seconds (rates of a few hundred kPa/s at most).
base: paper
description: "slow service ramp through a throttled valve (C = 3e-9 m3/(s Pa)), hold, slow release"
duration_s: 4.0
valve:
  apply: {conductance_m3_s_pa: 3.0e-9}
  exhaust: {conductance_m3_s_pa: 3.0e-9}
  schedule:
    - [0.1, apply]
    - [2.8, hold]
    - [3.0, exhaust]
