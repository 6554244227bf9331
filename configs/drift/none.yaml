defaults:
  - drift_schema
  - _self_
kind: none
