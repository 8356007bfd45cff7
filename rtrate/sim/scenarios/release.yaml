# Release from full pressure to atmosphere: chamber and container start at the supply
# pressure with the push rod in equilibrium, then the exhaust opens.
base: paper
description: "release from full supply pressure to atmosphere"
duration_s: 2.5
initial:
  pressure_pa: 701325.0
valve:
  schedule:
    - [0.1, exhaust]
