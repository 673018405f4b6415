# Paper 6.2 — moving target.
# The ground vehicle waits, then drives an L (2 m east, 2 m north) at 0.3 m/s and stops. While it moves the
# formation error grows, ω_i (eq. 23) collapses and the drones stop circling to follow it; once
# the formation is regained after it stops they circle again. Pass: after settling, target-distance
# RMS <= 0.4 m, spacing within 10 deg, heading error <= 15 deg, min separation > c, no setpoint
# outside the control bounds, no collision.
#
#   flightd sim configs/moving-target.yaml
name: moving-target
duration_s: 70
vehicles:
  - {autopilot: px4, start_m: [-2.5, -0.5, 0.0], yaw_deg: 0}
  - {autopilot: px4, start_m: [2.5, 0.5, 0.0], yaw_deg: 180}
fleet:
  formation: {target_distance_m: 1.5, circling_rate_rad_s: 0.3, direction: ccw, altitude_m: 1.5}
target:
  kind: waypoints
  start_time_s: 25        # simulator time: the formation is up by then
  speed_m_s: 0.3
  waypoints_m: [[0, 0, 0], [2.0, 0, 0], [2.0, 2.0, 0]]
criteria:
  target_distance_rms_max_m: 0.4
  spacing_tol_deg: 10
  heading_error_max_deg: 15
  settle_distance_tol_m: 0.45
  settle_spacing_tol_deg: 10
