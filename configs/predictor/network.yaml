# An exported network: predictor=network predictor.path=data/runs/train/artifact
defaults:
  - predictor_schema
  - _self_
kind: network
path: null
backend: auto
label_hover_mm: 0.0    # the training trajectories end 0.02-0.1 mm above the retina (README)
