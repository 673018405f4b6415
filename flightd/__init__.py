"""flightd: onboard flight-control daemon for multi-quadrotor target surrounding."""

__version__ = "0.1.0"
