# Vehicle 2 of the simulated fleet (simulator vehicle index 1, MAVLink system id 2).
# Check with:  flightd check configs/vehicle-sim-1.yaml configs/vehicle-sim-2.yaml
# Fly with:    flightd run --config configs/vehicle-sim-2.yaml
include: fleet-sim.yaml

vehicle:
  id: 2                               # MAVLink system id; mocap body uav2
  autopilot: px4                       # px4 or ardupilot (see docs/daemon.md for thrust semantics)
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
