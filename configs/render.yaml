# retnav-render: one frame and its side view.
#   retnav-render eye=intact eye.seed=3 tip.clearance_mm=0.5 output=frame.png
defaults:
  - render_schema
  - eye: open_sky
  - camera: microscope
  - robot: sher
  - drift: none
  - sclera: default
  - override hydra/job_logging: retnav
  - override hydra/hydra_logging: none
  - _self_
tip:
  clearance_mm: 0.5
  x_mm: 0.0
  y_mm: 0.0
output: frame.png
side_view: true
noise: true
hydra:
  output_subdir: null
  run:
    dir: .
