# A wide drift: random XY stage moves within +-1 mm (beyond the paper) per axis.
defaults:
  - drift_schema
  - _self_
kind: random
amplitude_mm: 1.0
n_moves: 1
move_duration_s: [0.6, 1.5]
window_s: [1.0, 4.0]
