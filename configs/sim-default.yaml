# Example SIM.yaml for flightd-sim (every key shown with its default unless noted).
# Frames: ENU world (x east, y north, z up), metres, seconds, Hz. Run: flightd-sim --config this.yaml

physics_hz: 500          # fixed physics / inner-loop rate, 500..5000
max_lag_s: 0.25          # behind wall time by more than this: log and skip ahead
steps_per_wake: 2        # ticks run back to back per wake-up (MAVLink input is still handled on arrival)
seed: 0                  # mocap noise / dropouts

vehicles:                # vehicle i gets sysid i+1, sends to 127.0.0.1:14540+i, binds 14580+i
  - flavour: px4         # px4 | ardupilot
    start_enu_m: [0.0, 0.0, 0.0]
    yaw_enu_deg: 90.0    # ENU heading: 90 = facing north (NED yaw 0)
    estimate: truth      # truth | vision (then VISION_POSITION_ESTIMATE / ODOMETRY feed the estimate)
    # mavlink_port: 14540        # where MAVSDK listens: udpin://127.0.0.1:14540
    # mavlink_local_port: 14580  # our own port: a second client may send here
    params:
      COM_OF_LOSS_T: 1.0         # offboard loss timeout [s]
      COM_OBL_RC_ACT: 4          # offboard loss action: 4 land (0 position, 1 altitude, 3 return, 5 hold)
  - flavour: ardupilot
    start_enu_m: [3.0, 0.0, 0.0]
    params:
      GUID_OPTIONS: 8            # bit 3: SET_ATTITUDE_TARGET thrust is thrust, not climb rate
      GUID_TIMEOUT: 1.0          # default 3 s; 1 s passes the daemon's offboard-loss check (docs/fault-tests.md)
    # airframe: {mass_kg: 1.0, max_thrust_n: 20.0, inertia_kg_m2: [0.01, 0.01, 0.02], max_torque_nm: [0.5, 0.5, 0.3]}
    # telemetry_hz: {LOCAL_POSITION_NED: 30, ATTITUDE_QUATERNION: 50, ATTITUDE: 50}

mocap:
  enabled: true
  rate_hz: 120
  position_noise_std_m: 0.0
  attitude_noise_std_rad: 0.0
  latency_s: 0.0
  drop_fraction: 0.0
  freezes: []            # e.g. [{t_s: 20.0, duration_s: 1.5, body: uav1}]
  key: "mocap/{body}/pose"   # bodies: uav<sysid>, target
  frame_id: world
  include_target: true

zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  connect: []
  multicast: false

status:
  key: sim/status        # JSON snapshot (modes, counters, loop stats)
  rate_hz: 2.0
  cmd_key: "sim/{sysid}/cmd"   # {"set_mode": "POSCTL"} or {"push": {"displacement_m": [1, 0, 0]}}
  print_period_s: 5.0    # STATUS line on stdout (0 = never)

target:
  kind: static           # static | waypoints | random_walk (see sim/target.py)
  position_m: [0.0, 0.0, 0.0]

disturbances: []         # e.g. [{kind: push, t_s: 30, vehicle_id: 1, displacement_m: [0.5, 0, 0]},
                         #       {kind: gust, t_start_s: 40, duration_s: 2, force_n: [1.0, 0, 0]}]

truth_csv:
  path: null             # e.g. runs/truth.csv
  rate_hz: 100
