# Lost frames (1 % at random) and outages: 12 ms of PD during the application (longer
# than the alive counter's 3-frame gap, so a counter jump), 50 ms of PI in the hold,
# 3 ms of both during the exhaust, and lost temperature frames.
base: paper
description: "paper case with 1 % lost frames and PD/PI outages (12 ms, 50 ms, 3 ms)"
sensors:
  pi:
    loss_probability: 0.01
    outages: [[0.70, 0.05], [1.10, 0.003]]
  pd:
    loss_probability: 0.01
    outages: [[0.25, 0.012], [1.10, 0.003]]
  ti:
    loss_probability: 0.05
