# @package _global_
# The perception A/B (docs/perception.md), arm B: the goal-centred fovea, same recordings,
# same split, same wall-clock budget as arm A (ab_frame).
#   retnav-train +experiment=ab_fovea
defaults:
  - cpu_small
  - _self_
output_dir: data/runs/ab_fovea
max_time_min: 15
eval_max_samples: 4000
