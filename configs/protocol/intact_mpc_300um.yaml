# @package _global_
# Table I, intact eye, MPC, plus the stop on (distance < 0.3 mm and XY error < 2.3 px).
defaults:
  - override /eye: intact
  - override /drift: none
protocol:
  name: intact_mpc_300um
  controller: mpc
  n_goals: 20
  stop_distance_mm: 0.1
  use_loose_stop: true
  loose_stop_distance_mm: 0.3
  loose_stop_xy_px: 2.3
