# @package _global_
# The open-sky CPU recipe on a cache with cross-goal samples (prepare.cross_goals=1: each
# frame also paired with a nearby goal of another trajectory), which takes the straight-line
# shortcut away from depth (docs/perception.md).
#   retnav-prepare input_dir=data/cpu_small/rec/open_sky output_dir=data/cpu_small/cache/open_sky_cross \
#       prepare.input=fovea prepare.image_size=96 prepare.far_stride=2 prepare.cross_goals=1
#   retnav-train +experiment=cpu_small_cross
defaults:
  - cpu_small
  - _self_
output_dir: data/runs/cpu_small_cross
data:
  cache_dir: data/cpu_small/cache/open_sky_cross
max_time_min: 25
