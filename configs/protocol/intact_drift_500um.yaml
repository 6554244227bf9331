# @package _global_
# Beyond the paper: head drift of +-0.5 mm (the paper lost the view past +-0.25 mm).
defaults:
  - override /eye: intact
  - override /drift: random_500um
protocol:
  name: intact_drift_500um
  controller: mpc
  n_goals: 20
  use_loose_stop: true
  track_drift: true
