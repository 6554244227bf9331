# Saccade-like head motion: two sudden jumps of 1.5 mm in random directions, each over
# 30-60 ms (within one or two camera frames), at random times in the first 5 s, at least
# 1 s apart.
defaults:
  - drift_schema
  - _self_
kind: jumps
amplitude_mm: 1.5
n_moves: 2
move_duration_s: [0.03, 0.06]
window_s: [1.0, 5.0]
