# @package _global_
# Table I, head drift (+-0.25 mm stage moves), 0.1 mm stop; goal and RCM tracked by optical flow.
defaults:
  - override /eye: intact
  - override /drift: random_250um
protocol:
  name: intact_drift_100um
  controller: mpc
  n_goals: 20
  stop_distance_mm: 0.1
  use_loose_stop: false
  track_drift: true
