# retnav-train: the goal-conditioned ResNet-18 on a training cache.
#   retnav-train data=open_sky trainer.max_epochs=30 model.input_size=224
#   retnav-train +experiment=cpu_small                        # the CPU recipe (README)
#   retnav-train trainer=gpu trainer.devices=4 trainer.strategy=ddp
defaults:
  - train_schema
  - model: resnet18
  - trainer: cpu
  - data: open_sky
  - override hydra/job_logging: retnav
  - override hydra/hydra_logging: none
  - _self_
output_dir: data/runs/train
seed: 0
resume: null              # null | auto (newest checkpoint in output_dir) | path/to.ckpt
monitor: val/mae_mm
checkpoint_every_n_steps: 200
max_time_min: null
export: true
export_formats: [torchscript, onnx]
evaluate: true
eval_max_samples: 3000
hydra:
  run:
    dir: ${output_dir}
  output_subdir: .hydra
