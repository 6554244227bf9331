# @package _global_
# Table I, intact eye without the chance constraint (the paper's baseline; here as MPC).
defaults:
  - override /eye: intact
  - override /drift: none
protocol:
  name: intact_no_cc
  controller: no_cc
  n_goals: 20
  stop_distance_mm: 0.1
  use_loose_stop: false
