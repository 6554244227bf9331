# @package _global_
# The perception A/B (docs/perception.md), arm A: the paper's full-frame early-fusion input
# at 128 px, on the CPU recipe's open-sky recordings, for the same wall-clock budget as arm B.
#   retnav-prepare input_dir=data/cpu_small/rec/open_sky output_dir=data/cpu_small/cache/open_sky_frame \
#       prepare.input=frame prepare.image_size=128 prepare.far_stride=2
#   retnav-train +experiment=ab_frame
defaults:
  - cpu_small
  - override /model: resnet18
  - _self_
output_dir: data/runs/ab_frame
data:
  cache_dir: data/cpu_small/cache/open_sky_frame
model:
  input_size: 128
max_time_min: 15
eval_max_samples: 4000
