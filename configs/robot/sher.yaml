# SHER-like tool-tip robot: limits, 1 kHz integration inside a 15 Hz control period.
defaults:
  - robot_schema
  - _self_
v_max_mm_s: 3.0
w_max_rad_s: 0.3
a_max_mm_s2: 10.0
alpha_max_rad_s2: 1.0
sim_rate_hz: 1000.0
control_rate_hz: 15.0
encoder_noise_mm: 0.001
encoder_noise_rad: 0.0002
needle_radius_mm: 0.05
bevel_length_mm: 0.25
