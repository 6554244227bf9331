# @package _global_
# Beyond the paper: head drift of +-1 mm.
defaults:
  - override /eye: intact
  - override /drift: random_1mm
protocol:
  name: intact_drift_1mm
  controller: mpc
  n_goals: 20
  use_loose_stop: true
  track_drift: true
