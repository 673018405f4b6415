"""Arming rules of a simulated autopilot: the pre-arm checks and the auto-disarm timers.

Runs on the simulator's real-time thread: the pre-arm check when an arm command arrives (and
for SYS_STATUS), the auto-disarm once per physics tick. Pure: no MAVLink, no state of its own;
the autopilot (:mod:`sim.autopilot.base`) holds ``armed`` and acts on what these return.
"""

from __future__ import annotations

#: a tilt above this refuses arming [deg]
MAX_ARM_TILT_DEG = 30.0
#: param1 of an arm/disarm command with param2 = this forces it past the checks
FORCE_MAGIC = 21196


def prearm_failure(*, crashed: bool, position_ok: bool, landed: bool, tilt_deg: float) -> str | None:
    """Why arming would be refused now by the checks every flavour shares (None = armable)."""
    if crashed:
        return "crash detected, vehicle stays down"
    if not position_ok:
        return "no position estimate"
    if not landed:
        return "not landed"
    if tilt_deg > MAX_ARM_TILT_DEG:
        return f"tilted {tilt_deg:.0f} deg > {MAX_ARM_TILT_DEG:.0f} deg"
    return None


def auto_disarm_reason(
    *,
    t_s: float,
    landed: bool,
    took_off: bool,
    armed_at_s: float,
    landed_since_s: float,
    after_land_s: float,
    preflight_s: float,
) -> str | None:
    """Why an armed vehicle disarms itself now, or None.

    ``after_land_s``: after a touchdown that followed a take-off; ``preflight_s``: armed on the
    ground and never taken off. A delay <= 0 disables its rule. Times [s].
    """
    if not landed:
        return None
    if took_off:
        if after_land_s > 0 and t_s - landed_since_s >= after_land_s:
            return "after landing"
        return None
    if preflight_s > 0 and t_s - max(armed_at_s, landed_since_s) >= preflight_s:
        return "no takeoff"
    return None
