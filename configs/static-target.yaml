# Paper 6.1 — stationary target.
# Two PX4 drones take off from either side of a static ground vehicle, reach opposite sides of
# it at d_iT = 1.5 m (3 m apart, as in the paper's Fig. 13) and circle it counter-clockwise at
# 0.3 rad/s, facing it. Pass: after settling, target-distance RMS <= 0.15 m, spacing within
# 10 deg of symmetric, heading error <= 15 deg, min separation > c = 1 m, no setpoint outside the
# control bounds, no collision.
#
#   flightd sim configs/static-target.yaml
name: static-target
duration_s: 60          # seconds in formation (after both vehicles reached `track`) before landing
vehicles:
  - {autopilot: px4, start_m: [-2.5, -0.5, 0.0], yaw_deg: 0}
  - {autopilot: px4, start_m: [2.5, 0.5, 0.0], yaw_deg: 180}
fleet:
  formation: {target_distance_m: 1.5, circling_rate_rad_s: 0.3, direction: ccw, altitude_m: 1.5}
  planner: {safety_distance_m: 1.0}
target: {kind: static, position_m: [0.0, 0.0, 0.0]}
criteria:
  target_distance_rms_max_m: 0.15
  spacing_tol_deg: 10
  heading_error_max_deg: 15
  settle_distance_tol_m: 0.25
  settle_spacing_tol_deg: 10
