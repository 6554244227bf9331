# @package _global_
# Beyond the paper: open_sky_cc with two looks nearer the goal (the retina fitted and the plan
# made again at 1.2 and 0.5 mm) and the frame's shared depth error in the chance constraint
# (docs/perception.md, "Further looks" and "The frame's shared depth error").
defaults:
  - override /eye: open_sky
  - override /drift: none
protocol:
  name: open_sky_cc_looks
  controller: open_sky
  n_goals: 20
  use_loose_stop: false
  open_sky_replan: true
geometry:
  refit_distance_mm: 1.2
  refit_then_mm: [0.5]
  shared_error_scale: 0.5
