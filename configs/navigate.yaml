# retnav-navigate: the paper's workflow closed-loop, one protocol (a row of Table I) at a time.
#   retnav-navigate protocol=intact_mpc_300um predictor=oracle protocol.n_goals=20 eye.seed=0 \
#       output_dir=data/navigate/intact_mpc_300um
#   retnav-navigate protocol=all predictor=network predictor.path=data/runs/train/artifact
defaults:
  - navigate_schema
  # before the groups: a protocol (a @package _global_ row) may set geometry.* etc.
  - _self_
  - eye: intact
  - camera: microscope
  - robot: sher
  - drift: none
  - sclera: default
  - predictor: oracle
  - protocol: intact_mpc_300um
  - controller: default
  - faults: none
  - override hydra/job_logging: retnav
  - override hydra/hydra_logging: none
output_dir: data/navigate/${protocol.name}
noise: true
progress: true
report: true
geometry:
  n_samples: 200            # the paper: over 200 goal-mask samples
  pattern: disc
  radius_px: 30.0
  n_boot: 30
  alpha: 0.99               # confidence of the chance constraint
  prior_center_eye_mm: [0.0, 0.0, 11.5]   # anatomical prior (eye frame)
  prior_radius_mm: 11.5
  lam: null
  refit_distance_mm: 1.2   # beyond the paper: fit again this near the goal (mm; null: once)
  refit_then_mm: []        # beyond the paper: further looks after it, nearer still (mm, decreasing)
  shared_error_scale: 0.0  # beyond the paper: the frame's shared depth error in the constraint (x validation robust Z; 0: off)
belief:
  process_noise_mm: 0.01   # beyond the paper: Kalman-filtered goal (mm per period; null: per frame)
hydra:
  output_subdir: null
  run:
    dir: .
