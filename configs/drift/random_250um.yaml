# The paper's head drift: random XY stage moves within +-0.25 mm per axis.
defaults:
  - drift_schema
  - _self_
kind: random
amplitude_mm: 0.25
n_moves: 1
move_duration_s: [0.6, 1.5]
window_s: [1.0, 4.0]
