# retnav-collect: the paper's straight-line trajectories to MCAP, then (stage=prepare|all)
# the training cache.
#   retnav-collect eye=open_sky eye.seed=0 collect.num_eyes=12 collect.trajectories_per_eye=150 \
#       output_dir=data/recordings stage=all
# Parallel over local processes: collect.workers (0 = all cores), or Hydra multirun, one job
# per eye:  retnav-collect -m hydra/launcher=joblib eye.seed=0,1,2,3 collect.num_eyes=1
# and on a cluster the same command with hydra/launcher=submitit_slurm (hydra-submitit-launcher).
defaults:
  - collect_schema
  - eye: open_sky
  - camera: microscope
  - robot: sher
  - drift: none
  - sclera: default
  - override hydra/job_logging: retnav
  - _self_
output_dir: data/recordings
cache_dir: null
stage: collect
collect:
  num_eyes: null            # null = the paper's count: 12 open-sky, 14 intact
  trajectories_per_eye: 150
  fps: 15.0
  speed_mm_s: [0.6, 2.0]
  start_clearance_mm: [0.6, 5.0]
  hover_mm: [0.02, 0.1]
  max_lateral_mm: 5.0
  descent_fraction: 0.0     # share of paths that bend into a near-vertical final descent
  descent_mm: [0.3, 2.0]    # height of the bend above the goal
  descent_lateral_mm: 0.2   # the bend's distance from the goal's vertical
  view_margin_px: 48.0
  image_format: jpeg
  jpeg_quality: 95
  lab_minutes_per_trajectory: 0.4
  workers: 0
  progress: true
prepare:
  image_size: 128
  bin_lo_mm: [-8.54, -8.87, -7.0]
  bin_width_mm: 0.02
  n_bins: [854, 887, 360]
  progress: true
hydra:
  run:
    dir: ${output_dir}/.hydra/${now:%Y%m%d_%H%M%S}
  sweep:
    dir: ${output_dir}/.hydra/multirun_${now:%Y%m%d_%H%M%S}
    subdir: ${hydra.job.num}
