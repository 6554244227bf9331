# No fault injected (schema: retnav.nav.config.FaultConfig). The fault campaign
# (protocol=fault_campaign) sets faults.kind per row; one fault by hand:
#   retnav-navigate protocol=intact_mpc_300um faults.kind=prediction_outlier faults.fraction=0.3
defaults:
  - faults_schema
  - _self_
kind: none
fraction: 0.2             # per-frame faults: share of the periods hit after the onset
onset_s: [1.0, 3.0]       # drawn per trial, s after the start
duration_s: 0.6           # episode faults: how long they last, s
outlier_mm: [0.2, 2.0]    # gross prediction errors
jump_mm: [0.5, 2.0]       # sudden stage jumps
seed: 0
