"""flightd's I/O building blocks.

- :mod:`flightd.io.cdr`: ROS 2 PoseStamped CDR codec (mocap over Zenoh).
- :mod:`flightd.io.wire`: flightd's JSON messages (VehicleState, Command) and key expressions.
- :mod:`flightd.io.bus`: thin Zenoh wrapper (publishers, latest-value subscriptions, liveliness).
- :mod:`flightd.io.notify`: systemd notify protocol.
- :mod:`flightd.io.flightlog`: MCAP flight log.

Nothing is imported here, so importing one module never pulls in Zenoh or MCAP.
"""
