# Differential sensor with a zero offset of tens of pascals and a slow drift.
base: paper
description: "paper case with a +40 Pa zero offset and +5 Pa/s drift on the differential sensor"
sensors:
  pd:
    offset_pa: 40.0
    drift_pa_s: 5.0
