# An exported network: predictor=network predictor.path=data/runs/train/artifact
defaults:
  - predictor_schema
  - _self_
kind: network
path: null
backend: auto
