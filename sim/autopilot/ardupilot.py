"""The ArduPilot (Copter) flavour: autopilot type 3, custom mode = the Copter mode number. Runs
on the simulator's real-time thread, as the :class:`sim.autopilot.base.Autopilot` it extends.

Rules modelled after ArduCopter 4.x:

- GUIDED needs a position estimate, GUIDED_NOGPS does not; MAVSDK's ``offboard.start`` asks
  for GUIDED (4) and ``offboard.stop`` for BRAKE (17). No setpoint stream is needed to enter.
- SET_ATTITUDE_TARGET in GUIDED / GUIDED_NOGPS: the thrust field is a climb rate (0.5 holds
  altitude, 1.0 climbs at PILOT_SPEED_UP, 0.0 descends at PILOT_SPEED_DN) unless GUID_OPTIONS
  bit 3 (8) is set, then it is the raw 0..1 thrust as in PX4.
- GUID_TIMEOUT: no attitude target for that long → level attitude, climb rate 0 (the vehicle
  stays in GUIDED and resumes with the next target).
- Takeoff (22) is accepted only armed in GUIDED: climbs to param7 metres (or PILOT_TKOFF_ALT
  cm) and holds there. LAND disarms 1 s after touchdown; DISARM_DELAY disarms a vehicle left
  landed and armed in any other mode.
"""

from __future__ import annotations

from typing import ClassVar

from pymavlink.dialects.v20 import common as mav

from sim.autopilot.base import Autopilot, ModeSpec
from sim.autopilot.guidance import GUIDANCE_HZ
from sim.autopilot.params import ARDUPILOT_PARAMS
from sim.autopilot.setpoints import finite

_NUMBERS = {
    "STABILIZE": 0,
    "ALT_HOLD": 2,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "LAND": 9,
    "BRAKE": 17,
    "GUIDED_NOGPS": 20,
}
_BY_NUMBER = {v: k for k, v in _NUMBERS.items()}
GUID_OPTION_THRUST = 8


class ArduPilotAutopilot(Autopilot):
    FLAVOUR = "ardupilot"
    MAV_AUTOPILOT = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    BYTEWISE_PARAMS = False
    PARAM_TABLE = ARDUPILOT_PARAMS
    MODES: ClassVar[dict[str, ModeSpec]] = {
        "STABILIZE": ModeSpec("STABILIZE", "manual", False),
        "ALT_HOLD": ModeSpec("ALT_HOLD", "manual", False),
        "GUIDED": ModeSpec("GUIDED", "guided", True),
        "GUIDED_NOGPS": ModeSpec("GUIDED_NOGPS", "guided", False),
        "LOITER": ModeSpec("LOITER", "position", True),
        "BRAKE": ModeSpec("BRAKE", "position", True),
        "RTL": ModeSpec("RTL", "rtl", True),
        "LAND": ModeSpec("LAND", "land", False),
    }
    BOOT_MODE = "STABILIZE"
    HOLD_MODE = "LOITER"
    LAND_MODE = "LAND"
    ALIASES: ClassVar[dict[str, str]] = {
        "POSITION": "LOITER",
        "POSCTL": "LOITER",
        "HOLD": "LOITER",
        "OFFBOARD": "GUIDED",
        "STABILIZED": "STABILIZE",
        "MANUAL": "STABILIZE",
        "RETURN": "RTL",
        "ALTCTL": "ALT_HOLD",
    }
    ARM_PREFIX = "Arm"
    FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255
    HOVER_THRUST_PARAM = "MOT_THST_HOVER"
    VISION_DELAY_PARAM = "VISO_DELAY_MS"

    def __init__(self, *a, **kw):
        self._guided_sub = "pos"
        self._climb_cache_s = -1.0
        self._climb_thrust_n = 0.0
        super().__init__(*a, **kw)

    def custom_mode(self) -> int:
        return _NUMBERS[self.mode]

    def decode_mode(self, base_mode, main, sub):
        if not finite(main):
            return None
        return _BY_NUMBER.get(int(main))

    def on_mode_entered(self) -> None:
        self._guided_sub = "angle" if self.mode == "GUIDED_NOGPS" else "pos"

    def on_setpoint(self) -> None:
        if self.MODES[self.mode].kind == "guided" and self._guided_sub != "takeoff":
            if self.sp_kind == "position":
                # position targets need a position estimate: GUIDED only, as ArduPilot
                if self.mode == "GUIDED":
                    self._guided_sub = "target"
            else:
                self._guided_sub = "angle"

    def _target_fresh(self) -> bool:
        sp = self.sp
        return (
            sp is not None
            and sp.t_s >= self._mode_t0_s
            and self.t_s - sp.t_s <= float(self.params["GUID_TIMEOUT"])
        )

    def attitude_thrust_n(self, sp, q_d):
        if int(self.params["GUID_OPTIONS"]) & GUID_OPTION_THRUST:
            return super().attitude_thrust_n(sp, q_d)
        t = sp.thrust
        if t >= 0.5:
            climb = (t - 0.5) * 2.0 * float(self.params["PILOT_SPEED_UP"]) / 100.0
        else:
            climb = (t - 0.5) * 2.0 * float(self.params["PILOT_SPEED_DN"]) / 100.0
        # the climb-rate loop (eq. 5's z channel) runs at guidance rate, not physics rate
        if self.t_s >= self._climb_cache_s:
            self._climb_cache_s = self.t_s + 1.0 / GUIDANCE_HZ
            self._climb_thrust_n = self.climb_rate_thrust_n(climb, q_d)
        return self._climb_thrust_n

    def fast_command(self, dt_s):
        if self.MODES[self.mode].kind == "guided" and self._guided_sub == "angle" and self._target_fresh():
            return self.attitude_command(dt_s)
        return None

    def flavour_guidance(self, kind):
        if kind != "guided":
            return None
        if self._guided_sub == "takeoff":
            if not self.position_ok():
                return self.no_position_descent()
            return self.takeoff_command()
        if self._guided_sub == "target" and self.pos_sp is not None:
            return self.offboard_position_command()
        if self.landed:
            return None, 0.0
        if self._guided_sub == "pos":
            if not self.position_ok():
                return self.no_position_descent()
            return self.hold_command(self._hold_p_m)
        # angle control without a fresh target: GUID_TIMEOUT levels and holds altitude
        q_d = self.level_q()
        return q_d, self.climb_rate_thrust_n(0.0, q_d)

    def on_takeoff_command(self, param7):
        if not self.armed or self.mode != "GUIDED":
            return mav.MAV_RESULT_DENIED, "needs GUIDED and armed"
        alt = (
            float(param7) if finite(param7) and param7 > 0 else float(self.params["PILOT_TKOFF_ALT"]) / 100.0
        )
        if alt <= 0:
            alt = 2.5
        self._takeoff_alt_m = min(alt, 500.0)
        self._enter_mode_state()
        self._guided_sub = "takeoff"
        return mav.MAV_RESULT_ACCEPTED, None

    def on_takeoff_complete(self) -> None:
        self._guided_sub = "pos"
        self._hold_p_m[2] = self.home_enu_m[2] + self._takeoff_alt_m

    def takeoff_speed_m_s(self):
        return float(self.params["PILOT_SPEED_UP"]) / 100.0

    def land_speed_m_s(self):
        return float(self.params["LAND_SPEED"]) / 100.0

    def auto_disarm_delay_s(self):
        d = float(self.params["DISARM_DELAY"])
        if self.mode == "LAND":
            return 1.0, d
        return d, d
