# Custom drift: one minimum-jerk move per waypoint [t_start_s, x_mm, y_mm].
defaults:
  - drift_schema
  - _self_
kind: custom
move_duration_s: [1.0, 1.0]
waypoints:
  - [2.0, 0.2, -0.1]
