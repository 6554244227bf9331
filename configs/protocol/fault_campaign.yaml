# @package _global_
# The fault-injection campaign (retnav.nav.campaign): N trials per fault kind on the intact
# eye under +-0.25 mm drift with the goal tracked (each fault injected into
# intact_drift_300um), reported per fault; outputs under output_dir/<fault>/.
#   retnav-navigate protocol=fault_campaign                       # 20 trials per fault
#   retnav-navigate protocol=fault_campaign protocol.n_goals=5 'protocol.rows=[blur,solver_nan]'
defaults:
  - override /eye: intact
  - override /drift: random_250um
protocol:
  name: fault_campaign
  rows: []        # fault kinds; empty = every kind in retnav.nav.config.FAULT_KINDS but none
  n_goals: 20
  track_drift: true
output_dir: data/navigate/fault_campaign
