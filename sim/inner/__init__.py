"""The autopilots' own inner loops (attitude → body rates → normalised torques), pure modules.

:mod:`sim.inner.px4` models PX4's ``mc_att_control`` + ``mc_rate_control``;
:mod:`sim.inner.ardupilot` models ArduCopter's ``AC_AttitudeControl`` angle and rate loops.
Both run on the simulator's loop thread at the physics rate, take and give plain floats (ENU
world, FLU body, rad, rad/s) and read their gains from a parameter mapping named as the
autopilot names them. The mixer and motors they drive are :mod:`sim.actuators`.
"""
