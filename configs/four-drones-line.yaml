# n = 4 from a line start: converging neighbours.
# Four PX4 drones start on a line 2 m apart (y = -2 m, x = -3, -1, 1, 3), all south of the
# ground vehicle, so that closing in on the 1.5 m circle they fly converging rays towards the
# target and must sort themselves into a square formation (neighbours 2.12 m apart) while
# passing each other. The closest approach comes in the first seconds of tracking, while they
# converge: this is the scenario that checks that the vehicles, not only their references, keep
# clear of each other. Then they circle (0.2 rad/s) and follow the target at 0.3 m/s.
# Pass: after settling, target-distance RMS <= 0.4 m, spacing within 10 deg of 90 deg, heading
# error <= 15 deg, min separation > c = 1 m, no setpoint outside the control bounds, no collision.
#
#   flightd sim configs/four-drones-line.yaml
name: four-drones-line
duration_s: 70
vehicles:
  - {autopilot: px4, start_m: [-3.0, -2.0, 0.0], yaw_deg: 0}
  - {autopilot: px4, start_m: [-1.0, -2.0, 0.0], yaw_deg: 0}
  - {autopilot: px4, start_m: [1.0, -2.0, 0.0], yaw_deg: 0}
  - {autopilot: px4, start_m: [3.0, -2.0, 0.0], yaw_deg: 0}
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
