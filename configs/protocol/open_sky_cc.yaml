# @package _global_
# Table I, open-sky rows with the chance constraint (same scheme as open_sky_no_cc).
defaults:
  - override /eye: open_sky
  - override /drift: none
protocol:
  name: open_sky_cc
  controller: open_sky
  n_goals: 20
  use_loose_stop: false
  open_sky_replan: false   # beyond the paper: plan again at geometry.refit_distance_mm (docs/perception.md)
