# @package _global_
# Scleral-force study: 10 MPC goals (the paper: mean 11.97 mN, max < 30 mN).
defaults:
  - override /eye: intact
  - override /drift: none
protocol:
  name: force_mpc
  controller: mpc
  n_goals: 10
  use_loose_stop: true
