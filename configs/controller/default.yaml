# The navigation controller (schema: retnav.control.MPCConfig; the paper's DDP-based MPC).
# retnav-navigate takes the control period and the limits from robot.* (control_rate_hz,
# v_max_mm_s, w_max_rad_s, a_max_mm_s2, alpha_max_rad_s2) and the stop rule from protocol.*;
# setting those here is refused. See docs/navigation.md.
defaults:
  - controller_schema
  - _self_
horizon_s: 5.0               # the paper's 5 s horizon
n_knots: 50
hover_offset_mm: 0.05
max_rcm_violation_mm: 0.02   # plan RCM residual that triggers a safe stop
max_iter_warm: 1
max_plan_failures: 20        # failed plans in a row (each follows the eye) before a safe stop
weights:
  w_track: 10.0              # running pull to the goal: arrive early in the 5 s horizon
funnel_slope: 30.0           # goal raised by slope x XY error (capped): align, then stop
funnel_height_mm: 0.6        # ... rising at most this much (stop zone + braking distance)
funnel_tolerance_mm: 0.011   # ... flat within this XY error (0.5 px at 0.022 mm/px)
