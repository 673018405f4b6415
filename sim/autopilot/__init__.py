"""Simulated autopilots that MAVSDK takes for PX4 or ArduPilot. :func:`make_autopilot` picks one;
the world builds them on its constructing thread, they run on its real-time thread."""

from __future__ import annotations

from sim.autopilot.ardupilot import ArduPilotAutopilot
from sim.autopilot.base import Autopilot
from sim.autopilot.px4 import Px4Autopilot

__all__ = ["ArduPilotAutopilot", "Autopilot", "Px4Autopilot", "make_autopilot"]


def make_autopilot(flavour: str, *args, **kwargs) -> Autopilot:
    """An autopilot of ``flavour`` ('px4' or 'ardupilot'); args as :class:`Autopilot`."""
    if flavour == "px4":
        return Px4Autopilot(*args, **kwargs)
    if flavour == "ardupilot":
        return ArduPilotAutopilot(*args, **kwargs)
    raise ValueError(f"unknown autopilot flavour {flavour!r} (expected 'px4' or 'ardupilot')")
