# retnav-prepare: the training cache from a folder of recordings.
defaults:
  - prepare_schema
  - override hydra/job_logging: retnav
  - override hydra/hydra_logging: none
  - _self_
input_dir: data/recordings/open_sky
output_dir: data/cache/open_sky
prepare:
  image_size: 128
  bin_lo_mm: [-8.54, -8.87, -7.0]
  bin_width_mm: 0.02
  n_bins: [854, 887, 360]
  progress: true
hydra:
  output_subdir: null
  run:
    dir: .
