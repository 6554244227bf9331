# @package _global_
# Table I, head drift (+-0.25 mm), 300 um stop condition.
defaults:
  - override /eye: intact
  - override /drift: random_250um
protocol:
  name: intact_drift_300um
  controller: mpc
  n_goals: 20
  stop_distance_mm: 0.1
  use_loose_stop: true
  loose_stop_distance_mm: 0.3
  loose_stop_xy_px: 2.3
  track_drift: true
