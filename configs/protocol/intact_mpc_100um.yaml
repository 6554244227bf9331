# @package _global_
# Table I, intact eye, MPC, stop when the predicted distance < 0.1 mm.
defaults:
  - override /eye: intact
  - override /drift: none
protocol:
  name: intact_mpc_100um
  controller: mpc
  n_goals: 20
  stop_distance_mm: 0.1
  use_loose_stop: false
