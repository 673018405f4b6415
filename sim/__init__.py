"""The software vehicle simulator: simulated PX4 / ArduPilot quadrotors behind real MAVLink,
simulated motion capture and a ground target on Zenoh (``flightd-sim``, see docs/simulator.md).

Pure core (no I/O): :mod:`sim.dynamics`, :mod:`sim.airframe`, :mod:`sim.batch`, :mod:`sim.lockstep`,
:mod:`sim.target`, :mod:`sim.disturbances`. Real-time simulator: :mod:`sim.config`,
:mod:`sim.vehicle`, :mod:`sim.autopilot`, :mod:`sim.mavlink_endpoint`, :mod:`sim.mocap`,
:mod:`sim.world`, :mod:`sim.realtime`, :mod:`sim.cli`. Missions (``flightd sim``): :mod:`sim.scenario`.
The onboard package :mod:`flightd` never imports this one. Importing this package imports nothing.
"""
