# A hover thrust mis-set by 15 %: the vehicles' true thrust is 15 % below what the daemon was
# told (thrust_scale 0.85: the true hover thrust is vehicle.hover_thrust_norm / 0.85), flown by
# PX4's own inner loop, motors and drag on the 1 kg airframe. Eq. (5) alone cannot hold that
# (its vertical correction is bounded and has no integral); the daemon's hover-thrust estimate
# (control.hover_thrust_estimator) must learn it. Pass: the static-target criteria, and after
# settling the altitude stays within 5 cm of z_d.
#
#   flightd sim configs/hover-mismatch.yaml
name: hover-mismatch
duration_s: 40          # seconds in formation (after both vehicles reached `track`) before landing
vehicles:
  - {autopilot: px4, start_m: [-2.5, -0.5, 0.0], yaw_deg: 0}
  - {autopilot: px4, start_m: [2.5, 0.5, 0.0], yaw_deg: 180}
fleet:
  formation: {target_distance_m: 1.5, circling_rate_rad_s: 0.3, direction: ccw, altitude_m: 1.5}
  planner: {safety_distance_m: 1.0}
target: {kind: static, position_m: [0.0, 0.0, 0.0]}
sim:
  vehicle_defaults:
    inner_loop: own
    airframe: {preset: default-1kg, thrust_scale: 0.85}
criteria:
  target_distance_rms_max_m: 0.15
  spacing_tol_deg: 10
  heading_error_max_deg: 15
  settle_distance_tol_m: 0.25
  settle_spacing_tol_deg: 10
  altitude_error_max_m: 0.05
