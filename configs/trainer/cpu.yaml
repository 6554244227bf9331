# Single-process CPU training (retnav.model.config.TrainerConfig).
defaults:
  - trainer_schema
  - _self_

max_epochs: 30
max_steps: -1
accelerator: cpu
devices: 1
num_nodes: 1
strategy: auto
precision: 32-true
gradient_clip_val: null
accumulate_grad_batches: 1
log_every_n_steps: 50
check_val_every_n_epoch: 1
deterministic: false
enable_progress_bar: true
