# ABS-like modulation: apply to about 4.5 bar, then 8 Hz cycles of exhaust (35 ms),
# hold (40 ms), apply (30 ms), hold (20 ms) around a roughly steady level; final release.
# Generated schedule (125 ms cycles from 0.30 s), edit freely.
base: paper
description: "ABS modulation: 8 Hz exhaust/hold/apply/hold cycles after a 0.25 s application"
duration_s: 1.6
valve:
  schedule:
    - [0.05, apply]
    - [0.300, exhaust]
    - [0.335, hold]
    - [0.375, apply]
    - [0.405, hold]
    - [0.425, exhaust]
    - [0.460, hold]
    - [0.500, apply]
    - [0.530, hold]
    - [0.550, exhaust]
    - [0.585, hold]
    - [0.625, apply]
    - [0.655, hold]
    - [0.675, exhaust]
    - [0.710, hold]
    - [0.750, apply]
    - [0.780, hold]
    - [0.800, exhaust]
    - [0.835, hold]
    - [0.875, apply]
    - [0.905, hold]
    - [0.925, exhaust]
    - [0.960, hold]
    - [1.000, apply]
    - [1.030, hold]
    - [1.050, exhaust]
    - [1.085, hold]
    - [1.125, apply]
    - [1.155, hold]
    - [1.175, exhaust]
    - [1.210, hold]
    - [1.250, apply]
    - [1.280, hold]
    - [1.300, exhaust]
