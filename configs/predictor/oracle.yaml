# Ground truth from the world plus a modelled network error (no network needed).
defaults:
  - predictor_schema
  - _self_
kind: oracle
error_std_at_0_mm: [0.004, 0.004, 0.008]   # per-axis noise std at the goal (mm)
error_std_per_mm: [0.01, 0.01, 0.02]       # ... growing with the distance |d| (mm per mm)
error_from: null                           # or an artifact: use its measured per-group errors
seed: 0
