"""The PX4 flavour: autopilot type 12, custom modes ``main << 16 | sub << 24``. Runs on the
simulator's real-time thread, as the :class:`sim.autopilot.base.Autopilot` it extends.

Rules modelled after PX4 (v1.14/1.15 behaviour):

- OFFBOARD can only be entered (or armed in) while setpoints stream: the last one younger than
  0.5 s (PX4 wants > 2 Hz; MAVSDK sets one and starts at once, which PX4 accepts).
- Attitude-offboard thrust is the raw 0..1 body thrust (thrust 1 = the airframe's max thrust);
  MPC_THR_HOVER is reported, not applied.
- Offboard loss: no valid setpoint for COM_OF_LOSS_T seconds while armed in OFFBOARD runs
  COM_OBL_RC_ACT (0 position, 1 altitude, 2 manual → position here (no RC), 3 return, 4 land,
  5 hold, 6 terminate, 7 disarm).
- Takeoff (22) climbs to MIS_TAKEOFF_ALT (or param7 AMSL) and switches to HOLD; land (21)
  descends at MPC_LAND_SPEED; COM_DISARM_LAND after touchdown disarms; COM_DISARM_PRFLT
  disarms a vehicle armed on the ground that never took off.
"""

from __future__ import annotations

import math
from typing import ClassVar

from pymavlink.dialects.v20 import common as mav

from sim.autopilot.base import SEV_CRITICAL, Autopilot, ModeSpec
from sim.autopilot.params import PX4_PARAMS
from sim.autopilot.setpoints import finite

# (main, sub) of PX4's custom modes
_WIRE = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "TAKEOFF": (4, 2),
    "HOLD": (4, 3),
    "RTL": (4, 5),
    "LAND": (4, 6),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
_BY_WIRE = {v: k for k, v in _WIRE.items()}
_OBL_ACTIONS = {0: "POSCTL", 1: "ALTCTL", 2: "POSCTL", 3: "RTL", 4: "LAND", 5: "HOLD"}


class Px4Autopilot(Autopilot):
    FLAVOUR = "px4"
    MAV_AUTOPILOT = mav.MAV_AUTOPILOT_PX4
    BYTEWISE_PARAMS = True
    PARAM_TABLE = PX4_PARAMS
    MODES: ClassVar[dict[str, ModeSpec]] = {
        "MANUAL": ModeSpec("MANUAL", "manual", False),
        "STABILIZED": ModeSpec("STABILIZED", "manual", False),
        "ALTCTL": ModeSpec("ALTCTL", "position", True),
        "POSCTL": ModeSpec("POSCTL", "position", True),
        "HOLD": ModeSpec("HOLD", "position", True),
        "TAKEOFF": ModeSpec("TAKEOFF", "takeoff", True),
        "LAND": ModeSpec("LAND", "land", False),
        "RTL": ModeSpec("RTL", "rtl", True),
        "OFFBOARD": ModeSpec("OFFBOARD", "offboard", False),
    }
    BOOT_MODE = "HOLD"
    HOLD_MODE = "HOLD"
    LAND_MODE = "LAND"
    ALIASES: ClassVar[dict[str, str]] = {
        "POSITION": "POSCTL",
        "ALTITUDE": "ALTCTL",
        "LOITER": "HOLD",
        "RETURN": "RTL",
        "STABILIZE": "STABILIZED",
        "GUIDED": "OFFBOARD",
    }
    ARM_PREFIX = "Arming denied"
    FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
    HOVER_THRUST_PARAM = "MPC_THR_HOVER"
    VISION_DELAY_PARAM = "EKF2_EV_DELAY"

    def custom_mode(self) -> int:
        main, sub = _WIRE[self.mode]
        return (main << 16) | (sub << 24)

    def decode_mode(self, base_mode, main, sub):
        if not finite(main, sub if sub is not None else 0.0):
            return None
        return _BY_WIRE.get((int(main), int(sub or 0)))

    def split_custom_mode(self, base_mode, custom_mode):
        return (
            float(base_mode),
            float((int(custom_mode) >> 16) & 0xFF),
            float((int(custom_mode) >> 24) & 0xFF),
        )

    def entry_refusal(self, mode):
        if mode == "OFFBOARD" and not self.stream_recent():
            return "no setpoint stream (>2 Hz)"
        return None

    def flavour_prearm_failure(self):
        if self.mode == "OFFBOARD" and not self.stream_recent():
            return "offboard: no setpoint stream"
        return None

    def fast_command(self, dt_s):
        if self.mode == "OFFBOARD" and self.sp_kind == "attitude" and self.sp is not None:
            return self.attitude_command(dt_s)
        return None

    def flavour_failsafes(self) -> None:
        if self.mode != "OFFBOARD" or not self.armed:
            return
        if self.setpoint_age_s() <= float(self.params["COM_OF_LOSS_T"]):
            return
        act = int(self.params["COM_OBL_RC_ACT"])
        self.counters["failsafes"] += 1
        if act == 6:
            self.armed = False
            self.statustext(SEV_CRITICAL, "Offboard lost: flight termination")
            return
        if act == 7:
            self.armed = False
            self.statustext(SEV_CRITICAL, "Offboard lost: disarming")
            return
        target = _OBL_ACTIONS.get(act, "HOLD")
        self.statustext(SEV_CRITICAL, f"Offboard lost: failsafe {target}")
        ok, _ = self.set_mode(target, "failsafe")
        if not ok:
            self.set_mode("LAND", "failsafe")

    def on_takeoff_command(self, param7):
        if not self.armed:
            return mav.MAV_RESULT_DENIED, "disarmed"
        alt = float(self.params["MIS_TAKEOFF_ALT"])
        if finite(param7) and not math.isnan(param7):
            rel = float(param7) - self.home_lla[2]
            if 0.5 <= rel <= 500.0:
                alt = rel
        self._takeoff_alt_m = max(alt, 0.5)
        # re-entering TAKEOFF restarts the climb from where the vehicle is
        if self.mode == "TAKEOFF":
            self._enter_mode_state()
            return mav.MAV_RESULT_ACCEPTED, None
        ok, why = self.set_mode("TAKEOFF", "takeoff command")
        return (mav.MAV_RESULT_ACCEPTED, None) if ok else (mav.MAV_RESULT_DENIED, why)

    def on_takeoff_complete(self) -> None:
        self.set_mode("HOLD", "takeoff complete")

    def takeoff_speed_m_s(self):
        return float(self.params["MPC_TKO_SPEED"])

    def land_speed_m_s(self):
        return float(self.params["MPC_LAND_SPEED"])

    def auto_disarm_delay_s(self):
        return float(self.params["COM_DISARM_LAND"]), float(self.params["COM_DISARM_PRFLT"])
