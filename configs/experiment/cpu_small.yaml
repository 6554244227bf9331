# @package _global_
# The CPU recipe: trains on a 2-core machine in <= 45 min (README, "CPU recipe").
#   make cpu-recipe      # = the three commands below
#   retnav-collect eye=open_sky eye.seed=0 collect.num_eyes=8 collect.trajectories_per_eye=120 \
#       output_dir=data/cpu_small stage=all
#   retnav-train +experiment=cpu_small
#   (evaluation runs at the end of training; report in data/runs/cpu_small/eval/report.md)
# Eye 7 is held out entirely, to measure generalisation to an unseen eye.
defaults:
  - override /model: resnet18
  - override /trainer: cpu
  - override /data: open_sky
output_dir: data/runs/cpu_small
data:
  cache_dir: data/cpu_small/cache/open_sky
  batch_size: 64
  holdout_eyes: [7]
model:
  input_size: 128
  lr: 0.002
  schedule: onecycle
  warmup_frac: 0.1
  label_sigma_bins: 3.0    # Gaussian soft targets (0.06 mm): ordinal structure, much faster to learn
trainer:
  max_epochs: 3
  precision: bf16-mixed    # AMX/AVX-512 bf16 on this CPU: ~3x fp32 with channels_last
  log_every_n_steps: 25
max_time_min: 38
eval_max_samples: 2000
