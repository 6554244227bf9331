# retnav-quantize: add an int8 copy of an artifact's ONNX graph (model.int8.onnx), calibrated
# on its training cache, for `predictor.backend=onnx_int8` / `retnav-evaluate backend=onnx_int8`.
#   retnav-quantize artifact=data/runs/cpu_small/artifact
defaults:
  - quantize_schema
  - override hydra/job_logging: retnav
  - override hydra/hydra_logging: none
  - _self_
artifact: data/runs/train/artifact
cache_dir: null           # null = the training cache recorded in the artifact
n_calibration: 512
n_check: 500
seed: 0
hydra:
  output_subdir: null
  run:
    dir: .
