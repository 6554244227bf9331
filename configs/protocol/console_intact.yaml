# @package _global_
# The console's default: the intact eye, MPC with the chance constraint, the 300 um stop
# rule, and the goal tracker on, so that the page's head-drift button is followed. The eye
# moves only when the page asks (drift none); protocol=intact_drift_300um etc. also work.
defaults:
  - override /eye: intact
  - override /drift: none
protocol:
  name: console_intact
  controller: mpc
  n_goals: 1
  stop_distance_mm: 0.1
  use_loose_stop: true
  loose_stop_distance_mm: 0.3
  loose_stop_xy_px: 2.3
  track_drift: true
  max_duration_s: 30.0
