# Vehicle 1 of the simulated fleet (simulator vehicle index 0, MAVLink system id 1), PX4.
# Pairs with configs/sim-default.yaml:  flightd-sim --config configs/sim-default.yaml
# Check with:  flightd check configs/vehicle-sim-1.yaml configs/vehicle-sim-2.yaml
# Fly with:    flightd run --config configs/vehicle-sim-1.yaml
include: fleet-sim.yaml

vehicle:
  id: 1                               # MAVLink system id; mocap body uav1
  autopilot: px4                       # px4 or ardupilot (see docs/daemon.md for thrust semantics)
  mavlink_url: udpin://127.0.0.1:14540   # the simulator sends vehicle 0's MAVLink here
  hover_thrust_norm: 0.49              # simulator airframe: m g / max thrust = 9.81 / 20
  mass_kg: 1.0
  max_thrust_n: 20.0

zenoh:
  mode: peer
  listen: [tcp/127.0.0.1:7451]         # our own endpoint (always explicit: the default is every interface)
  connect: [tcp/127.0.0.1:7447]        # the simulator's mocap endpoint
  multicast: false

mocap:
  self_key: mocap/uav1/pose
  target_key: mocap/target/pose
  forward_rate_hz: 40                  # pose forwarded to the autopilot (VISION_POSITION_ESTIMATE)

peers: [2]

formation:
  slot: 0
