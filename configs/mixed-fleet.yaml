# One PX4 and one ArduPilot vehicle in one formation.
# The PX4 vehicle takes attitude + normalised thrust in OFFBOARD; the ArduPilot vehicle is flown
# in GUIDED with SET_ATTITUDE_TARGET and GUID_OPTIONS bit 3 set, so its thrust field is thrust too
# (docs/daemon.md explains the climb-rate semantics used when the bit is clear). Its GUID_TIMEOUT
# is 1 s instead of ArduPilot's 3 s, or the daemon's pre-flight offboard-loss check refuses to
# arm (docs/fault-tests.md#checked-before-flight). Static target, the same thresholds as
# static-target.
#
#   flightd sim configs/mixed-fleet.yaml
name: mixed-fleet
duration_s: 60
vehicles:
  - {autopilot: px4, start_m: [-2.5, -0.5, 0.0], yaw_deg: 0}
  - {autopilot: ardupilot, start_m: [2.5, 0.5, 0.0], yaw_deg: 180, params: {GUID_OPTIONS: 8, GUID_TIMEOUT: 1.0}}
fleet:
  formation: {target_distance_m: 1.5, circling_rate_rad_s: 0.3, direction: ccw, altitude_m: 1.5}
target: {kind: static, position_m: [0.0, 0.0, 0.0]}
criteria:
  target_distance_rms_max_m: 0.15
  spacing_tol_deg: 10
  heading_error_max_deg: 15
  settle_distance_tol_m: 0.25
  settle_spacing_tol_deg: 10
