# Sclera as a spring-damper at the incision; 100 mN/mm (see retnav/sim/config.py).
defaults:
  - sclera_schema
  - _self_
stiffness_mN_per_mm: 100.0
damping_mN_s_per_mm: 2.0
noise_mN: 0.5
safe_limit_mN: 115.0
