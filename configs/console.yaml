# retnav-console: the simulated world and the navigation loop behind a local web page.
#   retnav-console                                   # intact eye, oracle, http://127.0.0.1:8765
#   retnav-console eye.seed=3 predictor=network predictor.path=data/runs/cpu_small_intact/artifact
#   retnav-console protocol=open_sky_cc port=9000    # the open-sky eye and its controller
# Click a goal on the image; stop / retract / resume / head drift from the page (README).
defaults:
  - console_schema
  # before the groups: a protocol (a @package _global_ row) may set geometry.* etc.
  - _self_
  - eye: intact
  - camera: microscope
  - robot: sher
  - drift: none
  - sclera: default
  - predictor: oracle
  - protocol: console_intact
  - controller: default
  - faults: none
  - override hydra/job_logging: retnav
  - override hydra/hydra_logging: none
output_dir: data/console
noise: true
progress: false
report: false
host: 127.0.0.1
port: 8765
geometry:
  n_samples: 200
  pattern: disc
  radius_px: 30.0
  n_boot: 30
  alpha: 0.99
  prior_center_eye_mm: [0.0, 0.0, 11.5]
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
