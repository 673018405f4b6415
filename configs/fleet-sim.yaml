# Settings shared by every vehicle of the simulated two-drone fleet.
# Each vehicle file says `include: fleet-sim.yaml` and overrides what differs (id, ports, slot).
# Reference of every key: docs/config-reference.md. Units are in the key names; world frame ENU (z up).

formation:
  slots: 2                     # vehicles on the circle (1 + number of peers)
  target_distance_m: 1.5       # d_iT: circle radius around the target (Fig. 13: 3 m between two drones)
  circling_rate_rad_s: 0.3     # angular speed around the target
  direction: ccw               # ccw (seen from above, ENU) or cw
  altitude_m: 1.5              # z_d, ENU z of the formation

planner:                       # distributed PSO (eqs. 21-25), see docs/planner.md
  rate_hz: 20
  safety_distance_m: 1.0       # c: never closer than this to a peer
  max_speed_m_s: 0.5           # box of the PSO step; must not exceed the controller's cruise speed
  particles: 40
  iterations: 30
  tie_break: 0.1               # lambda |h - eta| (deviation from the paper, see docs/paper.md)
  seed: 0

control:                       # bounded translational control, eq. (5); conditions checked on load
  rate_hz: 100                 # attitude + thrust setpoints per second
  realtime_priority: 20        # SCHED_FIFO: control + safety threads 20, Zenoh's 21, the rest 10
                               # (needs CAP_SYS_NICE or LimitRTPRIO; else a warning, normal priority)
  trigger: timer               # or mocap: ticks phase-locked to own mocap (mocap rate = k x rate_hz)
  # mocap_window_ms: 1.5       # trigger mocap: a sample up to this late is still the tick's own
  # mocap_hold_ms: 1.0         # trigger mocap: a tick fires no earlier than this past the expected arrival
  # mocap_jitter_budget_ms: 0.3 # trigger mocap: the hold follows the arrivals, adding about this to the jitter (0: fixed hold)
  k_t: [1.0, 1.0, 1.0]
  k_a: [2.0, 2.0, 2.0]
  k_b: [1.0, 1.0, 1.0]
  a_xy: 3.0                    # a_xy > 2 k_b b_xy (Lyapunov)
  a_z: 4.0                     # k_tz a_z < g (thrust never reverses)
  b_xy: 1.0                    # cruise speed k_b b_xy / k_a = 0.5 m/s
  b_z: 1.0
  takeoff_rate_m_s: 0.5        # the z reference ramps up from the ground at this rate
  landing_rate_m_s: 0.4

mission:
  autostart: false             # true: take off as soon as ready (a fleet launched together)
  setpoint_warmup_s: 1.2       # setpoints streamed before switching to offboard (PX4 needs > 1 s)

safety:
  geofence_min_m: [-6.0, -6.0, -0.5]
  geofence_max_m: [6.0, 6.0, 4.0]
  mocap_timeout_s: 0.3         # own mocap older than this: failsafe
  target_timeout_s: 0.5        # target older than this: hold, keep facing its last position
  peer_timeout_s: 1.0          # a peer's state older than this: dropped from the planner
  peer_forget_s: 10.0          # how long a lost peer's last position is still avoided
  max_tilt_deg: 35
  failsafe: land               # land or hold (handed to the autopilot after stopping offboard)
  loop_budget_s: 0.1           # control loop gap beyond this: failsafe

state:
  publish_rate_hz: 25          # VehicleState on flightd/<id>/state

log:
  dir: runs/flightd            # one MCAP flight log per flight
  level: INFO
