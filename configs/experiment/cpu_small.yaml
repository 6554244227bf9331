# @package _global_
# The CPU recipe, open-sky eyes (README, "CPU recipe"): the goal-centred fovea network.
#   make cpu-recipe      # collects, prepares, trains and evaluates both eye kinds
#   retnav-train +experiment=cpu_small
# Eyes 0-15 train (75/25 split by trajectory); eye 100 is held out entirely, recorded with
# its light pipe outside the training range of azimuths (Makefile). The learning rate warms
# up and anneals over the wall-clock budget (model.schedule=time_cosine), so the run ends
# annealed however fast this machine is today.
defaults:
  - override /model: resnet18_fovea
  - override /trainer: cpu
  - override /data: open_sky
output_dir: data/runs/cpu_small
data:
  cache_dir: data/cpu_small/cache/open_sky
  batch_size: 64
  holdout_eyes: [100]
  augment:
    brightness: 0.06
    contrast: 0.15
    noise_std: 2.0
    color: 0.06
    gamma: 0.15
model:
  # 64 px views at x1, x2, x4, x8 (native resolution at the goal, 8.5 mm of context), turned
  # so that the light falls along +u (the pipe's pose per eye: docs/perception.md),
  input_size: 64
  fovea_factors: [1, 2, 4, 8]
  fovea_align: light
  # and views at x1, x2 centred on the tip's pixel (the encoders' tip projected by the
  # calibrated camera), so that the tip-shadow gap is read at native scale wherever the tip is.
  fovea_tip_factors: [1, 2]
  # the shadow's scale: the calibrated pipe's distance and height (docs/perception.md).
  light_cond: true
  lr: 0.002
  schedule: time_cosine
  warmup_frac: 0.04
  min_lr_frac: 0.01
  label_sigma_bins: 2.0    # Gaussian soft targets (0.04 mm): ordinal structure, faster to learn
trainer:
  max_epochs: 1000         # the time budget ends the run
  precision: auto          # bf16-mixed where the CPU has AMX / AVX-512 bf16, else fp32
  log_every_n_steps: 25
  limit_val_batches: 40    # 2,560 validation samples per epoch; the full evaluation follows
  num_sanity_val_steps: 0
max_time_min: 55
eval_max_samples: 6000
