# GPU training with mixed precision. Several GPUs / nodes with no code change:
#   trainer.devices=4 trainer.strategy=ddp [trainer.num_nodes=2]
defaults:
  - trainer_schema
  - _self_

max_epochs: 30
max_steps: -1
accelerator: gpu
devices: 1
num_nodes: 1
strategy: auto
precision: 16-mixed        # bf16-mixed on Ampere or newer
gradient_clip_val: null
accumulate_grad_batches: 1
log_every_n_steps: 50
check_val_every_n_epoch: 1
deterministic: false
benchmark: true            # cuDNN autotuning: fixed input size
enable_progress_bar: true
