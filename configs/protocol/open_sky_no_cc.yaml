# @package _global_
# Table I, open-sky rows without the chance constraint: straight line to 2 mm from the
# predicted goal, then one DDP trajectory followed without re-prediction.
defaults:
  - override /eye: open_sky
  - override /drift: none
protocol:
  name: open_sky_no_cc
  controller: open_sky_no_cc
  n_goals: 20
  use_loose_stop: false
  open_sky_replan: false   # beyond the paper: plan again at geometry.refit_distance_mm (docs/perception.md)
