"""Ground contact and crash detection of a simulated autopilot: its land detector.

Runs on the simulator's real-time thread, once per physics tick after the vehicle's step
(:meth:`sim.autopilot.base.Autopilot.after_step`). Pure: reads the step's contact info and the
rigid-body truth, no MAVLink. Heights are ENU z [m], times simulation seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.dynamics import RigidBodyState, StepInfo
from sim.vehicle import tilt_rad

#: ground contact this long means landed [s]
LANDED_AFTER_S = 0.3
#: this long off the ground means airborne [s]
AIRBORNE_AFTER_S = 0.05
#: crash when the tilt exceeds this below NEAR_GROUND_M [deg]
CRASH_TILT_DEG = 90.0
NEAR_GROUND_M = 0.3
#: body z's world-z component at CRASH_TILT_DEG, with a margin: a cheap test that leaves only
#: attitudes near or past the limit to the exact one
_CRASH_COS_MARGIN = math.cos(math.radians(CRASH_TILT_DEG)) + 1e-6
#: a touchdown faster than this is a crash unless the autopilot says otherwise [m/s]
DEFAULT_CRASH_SPEED_M_S = 3.0


def crash_reason(info: StepInfo, state: RigidBodyState, crash_speed_m_s: float) -> str | None:
    """Why this step was a crash (a hard touchdown, or on its side near the ground), or None."""
    if info.touchdown and info.touchdown_speed_m_s > crash_speed_m_s:
        return f"touchdown at {info.touchdown_speed_m_s:.1f} m/s"
    if state.p_m[2] < NEAR_GROUND_M:
        _w, x, y, _z = state.q.tolist()
        if 1.0 - 2.0 * (x * x + y * y) < _CRASH_COS_MARGIN:
            tilt_deg = math.degrees(tilt_rad(state.q))
            if tilt_deg > CRASH_TILT_DEG:
                return f"tilt {tilt_deg:.0f} deg near ground"
    return None


@dataclass
class LandDetector:
    """Landed after :data:`LANDED_AFTER_S` of contact, airborne after :data:`AIRBORNE_AFTER_S` off."""

    landed: bool
    contact_s: float = 0.0
    air_s: float = 0.0

    @classmethod
    def starting(cls, on_ground: bool) -> LandDetector:
        return cls(landed=on_ground, contact_s=LANDED_AFTER_S if on_ground else 0.0)

    def update(self, on_ground: bool, dt_s: float) -> bool:
        """Advance by one step [s]; True when this step made the vehicle landed."""
        if on_ground:
            self.contact_s += dt_s
            self.air_s = 0.0
        else:
            self.air_s += dt_s
            self.contact_s = 0.0
        was_landed = self.landed
        if self.contact_s >= LANDED_AFTER_S:
            self.landed = True
        elif self.air_s > AIRBORNE_AFTER_S:
            self.landed = False
        return self.landed and not was_landed
