# retnav-navigate: the paper's workflow closed-loop, one protocol (a row of Table I) at a time.
#   retnav-navigate protocol=intact_mpc_300um predictor=oracle protocol.n_goals=20 eye.seed=0 \
#       output_dir=data/navigate/intact_mpc_300um
#   retnav-navigate protocol=all predictor=network predictor.path=data/runs/train/artifact
defaults:
  - navigate_schema
  - eye: intact
  - camera: microscope
  - robot: sher
  - drift: none
  - sclera: default
  - predictor: oracle
  - protocol: intact_mpc_300um
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_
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
controller:
  horizon_s: 5.0            # the paper's 5 s horizon
  n_knots: 50
  v_max_mm_s: 3.0
  w_track: 10.0                # running pull to the goal: arrive early in the 5 s horizon
  hover_offset_mm: 0.05
  max_rcm_violation_mm: 0.02   # plan RCM residual that triggers a safe stop
  max_iter_warm: 1
  funnel_slope: 30.0           # goal raised by slope x XY error (capped): align, then stop
  funnel_height_mm: 0.6       # ... rising at most this much (stop zone + braking distance)
  funnel_tolerance_px: 0.5     # ... flat within this XY error, so the tip then descends
  max_plan_failures: 8         # failed plans in a row (each holds still) before a safe stop
hydra:
  output_subdir: null
  run:
    dir: .
