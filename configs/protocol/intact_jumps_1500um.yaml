# @package _global_
# Beyond the paper: the intact eye jumps twice by 1.5 mm (saccade-like) during navigation.
defaults:
  - override /eye: intact
  - override /drift: jumps_1500um
protocol:
  name: intact_jumps_1500um
  controller: mpc
  n_goals: 20
  use_loose_stop: true
  track_drift: true
