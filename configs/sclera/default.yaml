# The sclera at the incision, the trocar and the eye turning under their load
# (retnav/sim/config.py ScleraConfig, docs/safety.md). 0 for the eye's stiffness = rigid eye.
defaults:
  - sclera_schema
  - _self_
stiffness_mN_per_mm: 100.0
damping_mN_s_per_mm: 2.0
noise_mN: 0.5
safe_limit_mN: 115.0
trocar_friction_mN: 10.0
trocar_friction_coeff: 0.2
friction_velocity_mm_s: 0.2
eye_rot_stiffness_mN_mm_per_rad: 1.0e5
eye_time_constant_s: 0.1
