# n = 4 around a moving target.
# Four PX4 drones parked unevenly around the ground vehicle (3.2 m out, at 10, 60, 200 and 280
# degrees) take a square formation around it (d_iT = 1.5 m, neighbours 2.12 m apart: the 50
# degree gap must open to 90 while they close in) and follow it along a path at 0.3 m/s.
# Pass: after settling, target-distance RMS <= 0.4 m, spacing within 10 deg of 90 deg, heading
# error <= 15 deg, min separation > c = 1 m, no setpoint outside the control bounds, no collision.
#
#   flightd sim configs/four-drones.yaml
name: four-drones
duration_s: 70
vehicles:
  - {autopilot: px4, start_m: [3.15, 0.56, 0.0], yaw_deg: 190}
  - {autopilot: px4, start_m: [1.6, 2.77, 0.0], yaw_deg: 240}
  - {autopilot: px4, start_m: [-3.01, -1.09, 0.0], yaw_deg: 20}
  - {autopilot: px4, start_m: [0.56, -3.15, 0.0], yaw_deg: 100}
fleet:
  formation: {target_distance_m: 1.5, circling_rate_rad_s: 0.2, direction: ccw, altitude_m: 1.5}
  planner: {safety_distance_m: 1.0}
target:
  kind: waypoints
  start_time_s: 35
  speed_m_s: 0.3
  waypoints_m: [[0, 0, 0], [2.0, 0, 0], [2.0, 1.5, 0], [0, 1.5, 0]]
criteria:
  target_distance_rms_max_m: 0.4
  spacing_tol_deg: 10
  heading_error_max_deg: 15
  settle_distance_tol_m: 0.45
  settle_spacing_tol_deg: 10
