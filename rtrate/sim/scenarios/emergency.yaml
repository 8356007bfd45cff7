# Fast full application: a relay valve with about twice the paper valve's conductance
# on both paths. Peak rate above the laminar design limit (Re > 2000 at ~2.6 MPa/s):
# the simulator's tube stays Poiseuille, see docs/SIMULATOR.md.
base: paper
description: "fast full application (relay valve C = 5e-8 m3/(s Pa)), hold, quick release"
duration_s: 1.4
valve:
  apply: {conductance_m3_s_pa: 5.0e-8}
  exhaust: {conductance_m3_s_pa: 5.0e-8}
  schedule:
    - [0.05, apply]
    - [0.6, hold]
    - [0.9, exhaust]
