# @package _global_
# Scleral-force study: one goal 10 times, each with a random +-0.5 mm drift (paper: < 60 mN).
defaults:
  - override /eye: intact
  - override /drift: random_500um
protocol:
  name: force_drift
  controller: mpc
  n_goals: 10
  same_goal: true
  use_loose_stop: true
  track_drift: true
