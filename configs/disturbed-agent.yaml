# Paper 6.3 — disturbed agent.
# Two drones surround a static target; drone 1 is displaced three times as if pulled by hand
# (a: dragged 1 m aside, b and c: pulled 1.2 m and 1.5 m towards its neighbour), each drag
# taking 1 s (a real vehicle moves; moved at once it would be a mocap jump, and fail safe). The planner's
# collision weight a_ij keeps them apart; the separation dips but never below c = 1 m, and the
# pair recovers the 3 m formation after each push. Pass: as static-target, evaluated after the
# last recovery; min separation over the whole flight > c; no collision.
#
#   flightd sim configs/disturbed-agent.yaml
name: disturbed-agent
duration_s: 75
vehicles:
  - {autopilot: px4, start_m: [-2.5, -0.5, 0.0], yaw_deg: 0}
  - {autopilot: px4, start_m: [2.5, 0.5, 0.0], yaw_deg: 180}
fleet:
  formation: {target_distance_m: 1.5, circling_rate_rad_s: 0.3, direction: ccw, altitude_m: 1.5}
  planner: {safety_distance_m: 1.0}
target: {kind: static, position_m: [0.0, 0.0, 0.0]}
disturbances:              # simulator time; the formation is up by ~20 s
  # a: dragged 1 m against its direction of circling (radially out, roughly)
  - {kind: push, t_s: 30, vehicle_id: 1, displacement_m: [0.0, -1.0, 0.0], duration_s: 1.0}
  # b: pulled 1.2 m towards its neighbour
  - {kind: push, t_s: 45, vehicle_id: 1, towards_vehicle_id: 2, distance_m: 1.2, duration_s: 1.0}
  # c: pushed 1.5 m towards its neighbour (separation 3 m -> 1.5 m)
  - {kind: push, t_s: 60, vehicle_id: 1, towards_vehicle_id: 2, distance_m: 1.5, duration_s: 1.0}
criteria:
  target_distance_rms_max_m: 0.15
  spacing_tol_deg: 10
  heading_error_max_deg: 15
  settle_distance_tol_m: 0.25
  settle_spacing_tol_deg: 10
