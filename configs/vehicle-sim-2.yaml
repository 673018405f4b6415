# Vehicle 2 of the simulated fleet (simulator vehicle index 1, MAVLink system id 2), ArduPilot.
# Pairs with configs/sim-default.yaml (vehicle 2 there: ArduPilot with GUID_OPTIONS 8).
# Check with:  flightd check configs/vehicle-sim-1.yaml configs/vehicle-sim-2.yaml
# Fly with:    flightd run --config configs/vehicle-sim-2.yaml
include: fleet-sim.yaml

vehicle:
  id: 2                               # MAVLink system id; mocap body uav2
  autopilot: ardupilot                 # configs/sim-default.yaml simulates vehicle 2 as ArduPilot
  ardupilot:
    guided_mode: guided                # guided or guided_nogps (GUIDED_NOGPS: mocap-only vehicles)
    guid_options_thrust: true          # the vehicle has GUID_OPTIONS bit 3 (8): thrust is thrust;
                                       # false: thrust is a climb rate (0.5 = hold altitude)
    climb_rate_max_m_s: 2.5            # PILOT_SPEED_UP, used only with guid_options_thrust: false
  mavlink_url: udpin://127.0.0.1:14541   # the simulator sends vehicle 1's MAVLink here
  hover_thrust_norm: 0.49              # simulator airframe: m g / max thrust = 9.81 / 20
  mass_kg: 1.0
  max_thrust_n: 20.0

zenoh:
  mode: peer
  listen: [tcp/127.0.0.1:7452]         # our own endpoint (always explicit: the default is every interface)
  connect: [tcp/127.0.0.1:7447]        # the simulator's mocap endpoint
  multicast: false

mocap:
  self_key: mocap/uav2/pose
  target_key: mocap/target/pose
  forward_rate_hz: 40                  # pose forwarded to the autopilot (VISION_POSITION_ESTIMATE)

peers: [1]

formation:
  slot: 1
