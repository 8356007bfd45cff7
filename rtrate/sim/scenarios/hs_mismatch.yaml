# The container exchanges heat twice as well as the estimator is told (h_i S_i is
# uncertain by about x2, MEASUREMENT.md). Use --set container.hs_w_k=0.56 for the half case.
base: paper
description: "paper case with true h_i S_i = 2x the configured 1.12 W/K"
container:
  hs_w_k: 2.24
nominal:
  hs_w_k: 1.12
