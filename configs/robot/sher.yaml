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
# The tool's mount (beyond the paper, docs/safety.md): rigid below 90 mN across the shaft,
# then a 5 mN/mm centring spring over 3 mm of travel, so that a jump of the eye faster than
# the robot (2 mm in 30 ms) loads the sclera with at most ~100 mN. null = rigid (the paper's).
mount_preload_mN: 90.0
mount_stiffness_mN_per_mm: 5.0
mount_travel_mm: 3.0
