"""flightd: onboard flight-control daemon for multi-quadrotor target surrounding.

Imported on the main thread before any other starts; holds no state.
"""

__version__ = "0.1.0"
