# Data-parallel training over 2 CPU processes with the gloo backend (used by the DDP smoke
# test; the same settings with accelerator=gpu and more devices scale to GPUs and nodes).
defaults:
  - trainer_schema
  - _self_

max_epochs: 30
max_steps: -1
accelerator: cpu
devices: 2
num_nodes: 1
strategy: ddp
process_group_backend: gloo
precision: 32-true
gradient_clip_val: null
accumulate_grad_batches: 1
log_every_n_steps: 50
check_val_every_n_epoch: 1
deterministic: false
enable_progress_bar: true
