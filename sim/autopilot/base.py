"""What both simulated autopilots share: the MAVLink command/param/telemetry machinery, arming
with pre-arm checks, land and crash detection, auto-disarm, the vision estimate input, and
the guidance laws of the modes (hold, takeoff, land, return, level-and-hold, attitude).

Flavours (:mod:`sim.autopilot.px4`, :mod:`sim.autopilot.ardupilot`) name their modes, encode
them on the wire, and add their own rules (offboard entry and loss, thrust semantics).

Frames: the vehicle lives in ENU/FLU; every MAVLink field is NED/FRD and goes through
:mod:`flightd.geometry.frames`. Local NED positions share the world origin (the mocap frame)
for every vehicle. Times are simulation seconds (``t_s``), advanced by the world's tick.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from pymavlink.dialects.v20 import common as mav

from flightd.control.attitude import limit_yaw_error
from flightd.control.position import attitude_reference
from flightd.geometry import frames
from flightd.geometry import quaternion as quat
from sim.autopilot.params import THRUST_CURVE_PARAM, ParamSpec, decode_wire, encode_wire, params_for
from sim.vehicle import SimVehicle, tilt_rad, yaw_enu_rad

FORCE_MAGIC = 21196
EARTH_RADIUS_M = 6378137.0

SEV_CRITICAL = mav.MAV_SEVERITY_CRITICAL
SEV_WARNING = mav.MAV_SEVERITY_WARNING
SEV_NOTICE = mav.MAV_SEVERITY_NOTICE
SEV_INFO = mav.MAV_SEVERITY_INFO

#: ground contact this long means landed [s]
LANDED_AFTER_S = 0.3
#: a tilt above this refuses arming [deg]
MAX_ARM_TILT_DEG = 30.0
#: crash when the tilt exceeds this below NEAR_GROUND_M [deg]
CRASH_TILT_DEG = 90.0
NEAR_GROUND_M = 0.3
#: guidance (eq. 5) rate in position-controlled modes [Hz]
GUIDANCE_HZ = 100.0
#: tilt before yaw: the heading flown is kept within this of the current one [rad]
MAX_YAW_ERROR_RAD = 0.5

STREAM_IDS = {
    "HEARTBEAT": mav.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mav.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "LOCAL_POSITION_NED": mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE_QUATERNION": mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "ATTITUDE": mav.MAVLINK_MSG_ID_ATTITUDE,
    "GLOBAL_POSITION_INT": mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "HOME_POSITION": mav.MAVLINK_MSG_ID_HOME_POSITION,
}
_ID_TO_STREAM = {v: k for k, v in STREAM_IDS.items()}
#: the commands ``refuse.silent`` leaves unanswered: the ones that change what the vehicle does
_SILENCED = frozenset(
    {
        mav.MAV_CMD_COMPONENT_ARM_DISARM,
        mav.MAV_CMD_DO_SET_MODE,
        mav.MAV_CMD_NAV_TAKEOFF,
        mav.MAV_CMD_NAV_LAND,
        mav.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    }
)
_ONE_SHOT = {mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, *STREAM_IDS.values()}

_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
)
#: setpoints beyond these are garbage, not commands: refused and counted as invalid. A body
#: rate above a MEMS gyro's full scale (2000 deg/s), a speed no quadrotor reaches, a position
#: (or vision estimate) further from the origin than any mocap arena.
MAX_BODY_RATE_RAD_S = 35.0
MAX_TARGET_SPEED_M_S = 100.0
MAX_POSITION_M = 1e5
#: MAVLink messages the autopilot acts on, and the method that handles each; every other
#: well-formed message is counted as ``unhandled`` (a name-built dispatch would let a message
#: type reach any method whose name happens to match)
HANDLERS = {
    "SET_ATTITUDE_TARGET": "on_set_attitude_target",
    "SET_POSITION_TARGET_LOCAL_NED": "on_set_position_target_local_ned",
    "VISION_POSITION_ESTIMATE": "on_vision_position_estimate",
    "ODOMETRY": "on_odometry",
    "SET_MODE": "on_set_mode",
    "COMMAND_LONG": "on_command_long",
    "COMMAND_INT": "on_command_int",
    "PARAM_REQUEST_LIST": "on_param_request_list",
    "PARAM_REQUEST_READ": "on_param_request_read",
    "PARAM_SET": "on_param_set",
}
#: MAV_FRAME ids of NED-aligned local frames (LOCAL_NED 1, MOCAP_NED 14, VISION_NED 16,
#: ESTIM_NED 18, LOCAL_FRD 20); several are deprecated and missing from newer dialects
_ODOMETRY_NED_FRAMES = frozenset({1, 14, 16, 18, 20})
_POSITION_SENSORS = mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION


@dataclass(frozen=True)
class ModeSpec:
    """A flight mode: its name, what it flies (``kind``) and whether it needs a position estimate.

    kinds: 'manual' (level, hold climb rate 0), 'position' (hold a point), 'takeoff', 'land',
    'rtl', 'offboard' (PX4 attitude setpoints), 'guided' (ArduPilot GUIDED / GUIDED_NOGPS).
    """

    name: str
    kind: str
    needs_position: bool


@dataclass
class AttitudeSetpoint:
    """The last valid SET_ATTITUDE_TARGET, already in ENU/FLU.

    ``q_d`` None in body-rate mode; ``omega_flu_rad_s`` None in attitude mode; ``thrust`` is the
    raw 0..1 value (its meaning is the flavour's).
    """

    t_s: float
    q_d: np.ndarray | None
    omega_flu_rad_s: np.ndarray | None
    thrust: float


@dataclass
class PositionSetpoint:
    """The last valid SET_POSITION_TARGET_LOCAL_NED, in ENU: position and/or velocity, optional yaw."""

    t_s: float
    p_d_m: np.ndarray | None
    v_d_m_s: np.ndarray | None
    yaw_enu_rad: float | None


def _text(s: object) -> str:
    if isinstance(s, bytes | bytearray):
        s = s.decode("ascii", "replace")
    return str(s).split("\x00", 1)[0]


def _finite(*xs) -> bool:
    return all(isinstance(x, int | float) and math.isfinite(x) for x in xs)


class Autopilot:
    """Base of a simulated autopilot bound to one :class:`SimVehicle` and one MAVLink endpoint.

    Call order per physics tick: :meth:`control` (what to fly), the vehicle's physics step,
    :meth:`after_step` (land/crash detection, failsafes), :meth:`emit_telemetry`. Incoming
    MAVLink arrives through :meth:`handle` between ticks.
    """

    FLAVOUR = "base"
    MAV_AUTOPILOT = mav.MAV_AUTOPILOT_GENERIC
    BYTEWISE_PARAMS = False
    MODES: ClassVar[dict[str, ModeSpec]] = {}
    BOOT_MODE = ""
    HOLD_MODE = ""
    LAND_MODE = ""
    ALIASES: ClassVar[dict[str, str]] = {}
    ARM_PREFIX = "Arming denied"
    FLIGHT_SW_VERSION = 0
    PARAM_TABLE: ClassVar[dict[str, ParamSpec]] = {}

    def __init__(
        self,
        vehicle: SimVehicle,
        sysid: int,
        send,
        *,
        params: dict | None = None,
        telemetry_hz: dict | None = None,
        home_lla=(47.397742, 8.545594, 488.0),
    ):
        self.v = vehicle
        self.sysid = sysid
        self._send = send
        self.t_s = 0.0
        # the vehicle's own inner loop brings its gains, limits and thrust curve as parameters
        self.PARAM_TABLE = params_for(self.FLAVOUR, vehicle.inner_loop)
        self.params: dict[str, float | int] = {n: s.default for n, s in self.PARAM_TABLE.items()}
        curve_param = THRUST_CURVE_PARAM.get(vehicle.inner_loop)
        if curve_param in self.PARAM_TABLE:
            self.params[curve_param] = self.PARAM_TABLE[curve_param].check(vehicle.af.thrust_curve_fac)
        self._init_params(vehicle)
        for n, val in (params or {}).items():
            self.params[n] = self.PARAM_TABLE[n].check(val)
        self._param_names = list(self.PARAM_TABLE)
        self._configure_plant()
        self.home_lla = tuple(float(x) for x in home_lla)
        self.home_enu_m = vehicle.state.p_m.copy()
        self.mode = self.BOOT_MODE
        self.armed = False
        self.crashed = False
        self.landed = vehicle.on_ground
        self.took_off = False
        self._armed_at_s = 0.0
        self._contact_s = LANDED_AFTER_S if vehicle.on_ground else 0.0
        self._air_s = 0.0
        self._landed_since_s = 0.0
        self.sp: AttitudeSetpoint | None = None
        self.pos_sp: PositionSetpoint | None = None
        #: which kind of offboard setpoint came last: "attitude", "position" or None
        self.sp_kind: str | None = None
        self._sp_times: deque[float] = deque(maxlen=16)
        self._hold_p_m = vehicle.state.p_m.copy()
        self._hold_yaw_rad = yaw_enu_rad(vehicle.state.q)
        self._mode_t0_s = 0.0
        self._mode_z0_m = 0.0
        self._takeoff_alt_m = 2.5
        self._rate_q_d: np.ndarray | None = None
        self._guid_cache: tuple[np.ndarray | None, float] = (None, 0.0)
        self._guid_next_s = 0.0
        self._warned: set[str] = set()
        self._att_cache_t_s = -1.0
        self._att_cache: tuple[list[float], list[float]] = ([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        self.counters = {
            "setpoints": 0,
            "nan_setpoints": 0,
            "invalid_setpoints": 0,
            "vision": 0,
            "vision_rejected": 0,
            "commands": 0,
            "commands_denied": 0,
            "commands_unsupported": 0,
            "bad_fields": 0,
            "failsafes": 0,
            "not_for_us": 0,
            "unhandled": 0,
            #: COMMAND_LONG/INT arm requests (param1 = 1), each MAVSDK retransmission counted
            "arm_requests": 0,
            #: mode changes asked for by command (DO_SET_MODE and SET_MODE)
            "mode_requests": 0,
            #: commands dropped unanswered by ``refuse.silent``
            "commands_unanswered": 0,
        }
        #: test hooks (the simulator's ``refuse`` command): deny arming, deny entering the
        #: offboard mode (PX4 OFFBOARD / ArduPilot GUIDED*), or answer no arm/disarm/mode command
        self.refuse = {"arm": False, "offboard": False, "silent": False}
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=64)
        #: command id -> count of commands answered UNSUPPORTED (what clients ask for that we lack)
        self.unsupported_commands: dict[int, int] = {}
        self._interval_s: dict[str, float | None] = {}
        self._default_interval_s: dict[str, float | None] = {}
        for name in STREAM_IDS:
            hz = (telemetry_hz or {}).get(name, 0.0)
            iv = 1.0 / hz if hz and hz > 0 else None
            self._default_interval_s[name] = iv
            self._interval_s[name] = iv
        self._next_due_s = {name: 0.0 for name in STREAM_IDS}
        self._next_any_due_s = 0.0

    # ----- flavour hooks ----------------------------------------------------------------
    def _init_params(self, vehicle: SimVehicle) -> None:
        """Adjust parameter defaults to the airframe (e.g. the reported hover thrust)."""

    def custom_mode(self) -> int:
        raise NotImplementedError

    def decode_mode(self, base_mode: float, main: float, sub: float) -> str | None:
        """DO_SET_MODE / SET_MODE fields → a mode name, None if not one of ours."""
        raise NotImplementedError

    def entry_refusal(self, mode: str) -> str | None:
        """Flavour rules for entering ``mode`` (None = allowed)."""
        return None

    def attitude_thrust_n(self, sp: AttitudeSetpoint, q_d: np.ndarray) -> float:
        """The collective thrust [N] a SET_ATTITUDE_TARGET thrust means for this flavour."""
        return min(1.0, max(0.0, sp.thrust)) * self.v.af.max_thrust_n

    def flavour_guidance(self, kind: str) -> tuple[np.ndarray | None, float] | None:
        """Guidance of flavour-specific kinds ('offboard', 'guided'); None → base handles it."""
        return None

    def fast_command(self, dt_s: float) -> tuple[np.ndarray | None, float] | None:
        """An attitude-setpoint command flown this tick, or None to use :meth:`guidance`."""
        return None

    def flavour_failsafes(self) -> None:
        """Checked once per tick after the physics step."""

    def on_takeoff_command(self, param7: float) -> tuple[int, str | None]:
        raise NotImplementedError

    def auto_disarm_delay_s(self) -> tuple[float, float]:
        """(after landing, armed without takeoff) delays [s]; <= 0 disables."""
        return (-1.0, -1.0)

    # ----- small helpers ----------------------------------------------------------------
    @property
    def spec(self) -> ModeSpec:
        return self.MODES[self.mode]

    def time_boot_ms(self) -> int:
        return int(self.t_s * 1000.0) & 0xFFFFFFFF

    def send(self, msg) -> None:
        self._send(msg)

    def statustext(self, severity: int, text: str) -> None:
        self.statustexts.append((self.t_s, severity, text))
        self.send(mav.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50]))

    def warn_once(self, key: str, severity: int, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.statustext(severity, text)

    def ack(self, command: int, result: int, requester: tuple[int, int] = (0, 0)) -> None:
        if result == mav.MAV_RESULT_DENIED or result == mav.MAV_RESULT_TEMPORARILY_REJECTED:
            self.counters["commands_denied"] += 1
        elif result == mav.MAV_RESULT_UNSUPPORTED:
            self.counters["commands_unsupported"] += 1
        self.send(mav.MAVLink_command_ack_message(command, result, 0, 0, requester[0], requester[1]))

    def position_ok(self) -> bool:
        return self.v.estimator.valid

    def stream_recent(self, window_s: float = 1.0, min_count: int = 1, max_age_s: float = 0.5) -> bool:
        """A setpoint stream is live: ``min_count`` setpoints in ``window_s``, the last < ``max_age_s``.

        The default (one setpoint younger than 0.5 s, which a > 2 Hz stream always satisfies) is
        what PX4 checks in effect: MAVSDK sets one setpoint and calls ``offboard.start()`` at once
        (it re-sends at 20 Hz from then on), and PX4 accepts that.
        """
        if not self._sp_times or self.t_s - self._sp_times[-1] > max_age_s:
            return False
        return sum(1 for t in self._sp_times if self.t_s - t <= window_s) >= min_count

    def setpoint_age_s(self) -> float:
        return math.inf if not self._sp_times else self.t_s - self._sp_times[-1]

    def resolve_mode_name(self, name: str) -> str | None:
        n = str(name).strip().upper()
        n = self.ALIASES.get(n, n)
        return n if n in self.MODES else None

    # ----- arming -----------------------------------------------------------------------
    def prearm_failure(self) -> str | None:
        """Why arming would be refused now (None = armable)."""
        if self.crashed:
            return "crash detected, vehicle stays down"
        if not self.position_ok():
            return "no position estimate"
        if not self.landed:
            return "not landed"
        tilt = self.v.tilt_deg
        if tilt > MAX_ARM_TILT_DEG:
            return f"tilted {tilt:.0f} deg > {MAX_ARM_TILT_DEG:.0f} deg"
        return self.flavour_prearm_failure()

    def flavour_prearm_failure(self) -> str | None:
        return None

    def arm(self, force: bool = False) -> tuple[bool, str | None]:
        if self.armed:
            return True, None
        reason = self.prearm_failure()
        if self.crashed or (reason and not force):
            return False, reason
        self.armed = True
        self._armed_at_s = self.t_s
        self.took_off = not self.landed
        self.home_enu_m = self.v.state.p_m.copy()
        self._enter_mode_state()
        self.statustext(SEV_INFO, "Armed by external command")
        self.send_home_position()
        return True, None

    def disarm(self, reason: str, force: bool = False) -> tuple[bool, str | None]:
        if not self.armed:
            return True, None
        if not (self.landed or force):
            return False, "not landed"
        self.armed = False
        self.statustext(SEV_INFO, f"Disarmed {reason}"[:50])
        return True, None

    def crash(self, why: str) -> None:
        if self.crashed:
            return
        self.crashed = True
        self.armed = False
        self.counters["failsafes"] += 1
        self.statustext(SEV_CRITICAL, f"Crash detected: {why}"[:50])

    # ----- modes ------------------------------------------------------------------------
    def set_mode(self, mode: str, source: str = "command") -> tuple[bool, str | None]:
        """Switch to ``mode`` (a name of :attr:`MODES`); returns (accepted, refusal reason)."""
        if mode not in self.MODES:
            return False, f"unknown mode {mode!r}"
        if self.MODES[mode].needs_position and not self.position_ok():
            return False, f"{mode} needs a position estimate"
        refusal = self.entry_refusal(mode)
        if refusal:
            return False, refusal
        if mode != self.mode:
            self.mode = mode
            self._enter_mode_state()
            self.statustext(SEV_INFO, f"Mode {mode} ({source})"[:50])
        return True, None

    def _enter_mode_state(self) -> None:
        """Capture the hold point and timers of the (re-)entered mode."""
        s = self.v.state
        p = self.v.estimator.p_m if self.position_ok() else s.p_m
        self._hold_p_m = np.array(p, dtype=float)
        self._hold_yaw_rad = yaw_enu_rad(s.q)
        self._mode_t0_s = self.t_s
        self._mode_z0_m = float(p[2])
        self._rate_q_d = None
        self._guid_next_s = self.t_s
        self.on_mode_entered()

    def on_mode_entered(self) -> None:
        """Flavour hook after a mode (re-)entry."""

    # ----- guidance laws (ENU) ----------------------------------------------------------
    def _force_to_command(self, force_n: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, float]:
        q_d = attitude_reference(force_n, yaw_rad)
        return q_d, min(float(np.linalg.norm(force_n)), self.v.af.max_thrust_n)

    def level_q(self) -> np.ndarray:
        return quat.from_yaw(yaw_enu_rad(self.v.state.q))

    def climb_rate_thrust_n(self, climb_m_s: float, q_d: np.ndarray) -> float:
        """Thrust [N] that drives the vertical speed to ``climb_m_s`` (eq. 5's z channel on the
        AHRS/baro vertical speed), divided by cos(tilt of q_d) so the lift is what is needed."""
        s = self.v.state
        f = self.v.pos_ctrl.force(s.p_m, s.v_m_s, s.p_m, np.array([s.v_m_s[0], s.v_m_s[1], climb_m_s]))
        c = max(0.5, math.cos(tilt_rad(q_d)))
        return min(max(f[2] / c, 0.0), self.v.af.max_thrust_n)

    def hold_command(self, p_d: np.ndarray, v_d: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        est = self.v.estimator
        f = self.v.pos_ctrl.force(est.p_m, est.v_m_s, p_d, np.zeros(3) if v_d is None else v_d)
        return self._force_to_command(f, self._hold_yaw_rad)

    def no_position_descent(self) -> tuple[np.ndarray, float]:
        """Without a position estimate a position mode cannot hold: level and sink at 0.5 m/s."""
        self.warn_once("nopos-descent", SEV_CRITICAL, "No position estimate: descending level")
        q_d = self.level_q()
        return q_d, self.climb_rate_thrust_n(-0.5, q_d)

    def guidance(self) -> tuple[np.ndarray | None, float]:
        """Desired attitude and thrust [N] of the current mode; (None, 0) = motors idle."""
        kind = self.spec.kind
        out = self.flavour_guidance(kind)
        if out is not None:
            return out
        if kind in ("manual",):
            if self.landed:
                return None, 0.0
            q_d = self.level_q()
            return q_d, self.climb_rate_thrust_n(0.0, q_d)
        if self.spec.needs_position and not self.position_ok():
            if self.landed:
                return None, 0.0
            return self.no_position_descent()
        if kind == "position":
            if self.landed:
                return None, 0.0
            return self.hold_command(self._hold_p_m)
        if kind == "takeoff":
            return self.takeoff_command()
        if kind == "land":
            return self.land_command()
        if kind == "rtl":
            return self.rtl_command()
        if kind == "offboard" and self.sp_kind == "position" and self.pos_sp is not None:
            return self.offboard_position_command()
        return None, 0.0

    def takeoff_speed_m_s(self) -> float:
        return 1.5

    def land_speed_m_s(self) -> float:
        return 0.7

    def takeoff_command(self) -> tuple[np.ndarray, float]:
        target_z = self.home_enu_m[2] + self._takeoff_alt_m
        speed = self.takeoff_speed_m_s()
        z_ref = min(target_z, self._mode_z0_m + speed * (self.t_s - self._mode_t0_s))
        v_z = speed if z_ref < target_z else 0.0
        p_d = np.array([self._hold_p_m[0], self._hold_p_m[1], z_ref])
        if self.v.estimator.p_m[2] >= target_z - 0.1:
            self.on_takeoff_complete()
        return self.hold_command(p_d, np.array([0.0, 0.0, v_z]))

    def on_takeoff_complete(self) -> None:
        """Flavour hook: PX4 switches to HOLD, ArduPilot holds in GUIDED."""

    def land_command(self) -> tuple[np.ndarray | None, float]:
        if self.landed:
            return None, 0.0
        if not self.position_ok():
            return self.no_position_descent()
        est = self.v.estimator
        x_m, y_m = self.land_point_xy_m()
        p_d = np.array([x_m, y_m, est.p_m[2]])
        return self.hold_command(p_d, np.array([0.0, 0.0, -self.land_speed_m_s()]))

    def land_point_xy_m(self) -> tuple[float, float]:
        """Where LAND puts the vehicle down, ENU x, y [m]: the point at which it stops when it
        brakes from its velocity at mode entry, at the horizontal acceleration bound of the
        position controller (k_t a_xy), found once per entry of the mode.

        Both real autopilots land a multicopter that has a position estimate at its braking
        stop point, not back at the point where LAND began: PX4's Land mode pre-projects the
        stop point from the velocity, MPC_ACC_HOR and MPC_JERK_AUTO, ArduCopter's LAND starts
        its loiter target at the stopping point (docs/fault-tests.md).
        """
        entry = getattr(self, "_land_point_entry", None)
        if entry is None or entry[0] != self._mode_t0_s:
            est = self.v.estimator
            vx, vy = float(est.v_m_s[0]), float(est.v_m_s[1])
            g = self.v.pos_ctrl.gains
            a_m_s2 = float(max(g.k_t[0], g.k_t[1])) * float(g.a_xy)
            k = math.hypot(vx, vy) / (2.0 * a_m_s2) if a_m_s2 > 0 else 0.0
            # the point where LAND began (the mode's hold point) plus the braking distance v²/2a
            entry = (self._mode_t0_s, float(self._hold_p_m[0]) + k * vx, float(self._hold_p_m[1]) + k * vy)
            self._land_point_entry = entry
        return entry[1], entry[2]

    def rtl_command(self) -> tuple[np.ndarray | None, float]:
        est = self.v.estimator
        if self.landed and not self.armed:
            return None, 0.0
        if math.hypot(est.p_m[0] - self.home_enu_m[0], est.p_m[1] - self.home_enu_m[1]) < 0.3:
            self.set_mode(self.LAND_MODE, "return: over home")
            return self.land_command()
        p_d = np.array(
            [self.home_enu_m[0], self.home_enu_m[1], max(self._mode_z0_m, self.home_enu_m[2] + 2.0)]
        )
        return self.hold_command(p_d)

    def rates_q_d(self, sp: AttitudeSetpoint, dt_s: float) -> np.ndarray:
        """Body-rate setpoints: integrate a reference attitude at the commanded rates and let
        eq. 16 track it; re-anchored on the vehicle when it falls more than 0.5 rad behind."""
        q = self.v.state.q
        if self._rate_q_d is None or quat.angle_between(self._rate_q_d, q) > 0.5:
            self._rate_q_d = q.copy()
        self._rate_q_d = quat.normalize(
            quat.multiply(self._rate_q_d, quat.exp(0.5 * dt_s * sp.omega_flu_rad_s))
        )
        return self._rate_q_d

    def attitude_command(self, dt_s: float) -> tuple[np.ndarray, float]:
        sp = self.sp
        q_d = sp.q_d if sp.q_d is not None else self.rates_q_d(sp, dt_s)
        return q_d, self.attitude_thrust_n(sp, q_d)

    # ----- per tick -----------------------------------------------------------------------
    def control(self, t_s: float, dt_s: float) -> tuple[np.ndarray | None, float]:
        """What the inner loop flies during the next physics step (ENU/FLU q_d, thrust [N])."""
        self.t_s = t_s
        self.v.estimator.update(t_s, self.v.state)
        if not self.armed or self.crashed:
            return None, 0.0
        # attitude targets are flown at physics rate; position guidance is decimated
        cmd = self.fast_command(dt_s)
        if cmd is None:
            if t_s >= self._guid_next_s:
                self._guid_next_s = t_s + 1.0 / GUIDANCE_HZ
                self._guid_cache = self.guidance()
            cmd = self._guid_cache
        q_d, thrust_n = cmd
        if q_d is None or self.v.plant is not None:
            # an autopilot's own inner loop puts tilt before yaw itself
            return cmd
        # tilt before yaw, as PX4 and ArduPilot do
        return limit_yaw_error(q_d, self.v.state.q, MAX_YAW_ERROR_RAD), thrust_n

    def after_step(self, t_s: float, dt_s: float) -> None:
        """Landing and crash detection, auto-disarm and failsafes after a physics step."""
        self.t_s = t_s
        info = self.v.last_info
        s = self.v.state
        if info.touchdown and info.touchdown_speed_m_s > float(self.params.get("SIM_CRASH_SPD", 3.0)):
            self.crash(f"touchdown at {info.touchdown_speed_m_s:.1f} m/s")
        elif s.p_m[2] < NEAR_GROUND_M and math.degrees(tilt_rad(s.q)) > CRASH_TILT_DEG:
            self.crash(f"tilt {math.degrees(tilt_rad(s.q)):.0f} deg near ground")
        if info.on_ground:
            self._contact_s += dt_s
            self._air_s = 0.0
        else:
            self._air_s += dt_s
            self._contact_s = 0.0
        was_landed = self.landed
        if self._contact_s >= LANDED_AFTER_S:
            self.landed = True
        elif self._air_s > 0.05:
            self.landed = False
        if self.landed and not was_landed:
            self._landed_since_s = t_s
            self.on_landed()
        if not self.landed and self.armed:
            self.took_off = True
        if self.armed:
            after_land, preflight = self.auto_disarm_delay_s()
            if self.landed:
                if self.took_off and after_land > 0 and t_s - self._landed_since_s >= after_land:
                    self.disarm("after landing")
                    self.took_off = False
                elif (
                    not self.took_off
                    and preflight > 0
                    and t_s - max(self._armed_at_s, self._landed_since_s) >= preflight
                ):
                    self.disarm("no takeoff")
        self.flavour_failsafes()

    def on_landed(self) -> None:
        """Flavour hook on touchdown."""

    def landed_state(self) -> int:
        if self.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        kind = self.spec.kind
        if kind == "takeoff":
            return mav.MAV_LANDED_STATE_TAKEOFF
        if kind == "land":
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    # ----- telemetry --------------------------------------------------------------------
    def emit_telemetry(self, t_s: float) -> None:
        if t_s + 1e-9 < self._next_any_due_s:
            return  # the common case at 500 Hz: nothing due this tick
        for name, iv in self._interval_s.items():
            if iv is None:
                continue
            due = self._next_due_s[name]
            if t_s + 1e-9 >= due:
                # keep the long-run rate exact; after a stall restart instead of bursting
                self._next_due_s[name] = due + iv if t_s - due < iv else t_s + iv
                self.send_stream(name)
        self._update_next_any_due()

    def _update_next_any_due(self) -> None:
        dues = [self._next_due_s[n] for n, iv in self._interval_s.items() if iv is not None]
        self._next_any_due_s = min(dues) if dues else math.inf

    def send_stream(self, name: str) -> None:
        builder = getattr(self, "msg_" + name.lower())
        msg = builder()
        if msg is not None:
            self.send(msg)

    def msg_heartbeat(self):
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.crashed:
            status = mav.MAV_STATE_EMERGENCY
        elif self.armed:
            status = mav.MAV_STATE_ACTIVE
        else:
            status = mav.MAV_STATE_STANDBY
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_QUADROTOR, self.MAV_AUTOPILOT, base, self.custom_mode(), status, 3
        )

    def msg_sys_status(self):
        present = _SENSORS | mav.MAV_SYS_STATUS_PREARM_CHECK | _POSITION_SENSORS
        pos_bit = (
            mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            if self.v.estimator.source == "vision"
            else mav.MAV_SYS_STATUS_SENSOR_GPS
        )
        enabled = _SENSORS | mav.MAV_SYS_STATUS_PREARM_CHECK | pos_bit
        health = _SENSORS
        if self.position_ok():
            health |= pos_bit
        if self.prearm_failure() is None:
            health |= mav.MAV_SYS_STATUS_PREARM_CHECK
        if self.crashed:
            health &= ~mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        return mav.MAVLink_sys_status_message(present, enabled, health, 150, 16200, -1, 100, 0, 0, 0, 0, 0, 0)

    def msg_extended_sys_state(self):
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state())

    def msg_local_position_ned(self):
        est = self.v.estimator
        if not est.valid:
            return None
        p = frames.enu_to_ned(est.p_m)
        vel = frames.enu_to_ned(est.v_m_s)
        return mav.MAVLink_local_position_ned_message(self.time_boot_ms(), *map(float, p), *map(float, vel))

    def _attitude_ned(self) -> tuple[list[float], list[float]]:
        """(q NED/FRD, body rates FRD) of this tick, computed once for every message that needs them."""
        if self._att_cache_t_s != self.t_s:
            self._att_cache_t_s = self.t_s
            self._att_cache = (
                frames.attitude_enu_flu_to_ned_frd(self.v.state.q).tolist(),
                frames.flu_to_frd(self.v.state.omega_rad_s).tolist(),
            )
        return self._att_cache

    def _q_ned_frd(self) -> np.ndarray:
        return np.array(self._attitude_ned()[0])

    def msg_attitude_quaternion(self):
        q, w = self._attitude_ned()
        return mav.MAVLink_attitude_quaternion_message(self.time_boot_ms(), *q, *w)

    def msg_attitude(self):
        q, w = self._attitude_ned()
        roll, pitch, yaw = quat.to_euler_zyx(q)
        return mav.MAVLink_attitude_message(self.time_boot_ms(), roll, pitch, yaw, *w)

    def _lla(self, p_enu_m: np.ndarray) -> tuple[int, int, int]:
        lat0, lon0, alt0 = self.home_lla
        lat = lat0 + math.degrees(p_enu_m[1] / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(p_enu_m[0] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return round(lat * 1e7), round(lon * 1e7), round((alt0 + p_enu_m[2]) * 1000.0)

    def msg_global_position_int(self):
        est = self.v.estimator
        if not est.valid:
            return None
        lat, lon, alt = self._lla(est.p_m)
        vel = frames.enu_to_ned(est.v_m_s)
        _, _, yaw = quat.to_euler_zyx(self._q_ned_frd())
        hdg = round(math.degrees(yaw) % 360.0 * 100.0) % 36000
        rel = round((est.p_m[2] - self.home_enu_m[2]) * 1000.0)
        vcm = [int(max(-32767, min(32767, round(x * 100.0)))) for x in vel]
        return mav.MAVLink_global_position_int_message(self.time_boot_ms(), lat, lon, alt, rel, *vcm, hdg)

    def msg_home_position(self):
        lat, lon, alt = self._lla(self.home_enu_m)
        h = frames.enu_to_ned(self.home_enu_m)
        return mav.MAVLink_home_position_message(
            lat, lon, alt, *map(float, h), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.t_s * 1e6)
        )

    def send_home_position(self) -> None:
        self.send(self.msg_home_position())

    def msg_autopilot_version(self):
        caps = (
            mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mav.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
            | (
                mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                if self.BYTEWISE_PARAMS
                else mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            )
        )
        zeros8 = [0] * 8
        return mav.MAVLink_autopilot_version_message(
            caps, self.FLIGHT_SW_VERSION, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, 0x53494D0000 + self.sysid
        )

    def message_by_id(self, msg_id: int):
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.msg_autopilot_version()
        name = _ID_TO_STREAM.get(msg_id)
        return getattr(self, "msg_" + name.lower())() if name else None

    # ----- MAVLink input ----------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        ok = ts in (0, self.sysid) and tc in (0, 1)
        if not ok:
            self.counters["not_for_us"] += 1
        return ok

    def handle(self, msg, addr=None) -> None:
        """Dispatch one parsed MAVLink message (pymavlink object) from any client (:data:`HANDLERS`)."""
        name = HANDLERS.get(msg.get_type())
        if name is None:
            self.counters["unhandled"] += 1
            return
        getattr(self, name)(msg)

    def on_set_attitude_target(self, m) -> None:
        if not self._for_us(m):
            return
        mask = int(m.type_mask)
        ignore_att = bool(mask & mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
        rate_bits = (
            mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
        )
        ignore_thrust = bool(mask & mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE)
        q_raw = [float(x) for x in m.q]
        rates = [m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate]
        used = ([] if ignore_att else q_raw) + ([] if ignore_thrust else [m.thrust])
        if ignore_att:
            used += [r for i, r in enumerate(rates) if not mask & (1 << i)]
        if not all(math.isfinite(x) for x in used):
            self.counters["nan_setpoints"] += 1
            self.warn_once("nan-sp", SEV_WARNING, "Ignoring non-finite attitude setpoint(s)")
            return
        if ignore_thrust:
            thrust = self.sp.thrust if self.sp is not None else None
        else:
            thrust = float(m.thrust)
        if (
            thrust is None
            or not (-1e-6 <= thrust <= 1.0 + 1e-6)
            or (ignore_att and (mask & rate_bits) == rate_bits)
            or (
                ignore_att
                and any(abs(r) > MAX_BODY_RATE_RAD_S for i, r in enumerate(rates) if not mask & (1 << i))
            )
        ):
            self.counters["invalid_setpoints"] += 1
            self.warn_once("bad-sp", SEV_WARNING, "Ignoring invalid attitude setpoint(s)")
            return
        q_d = None
        omega = None
        if not ignore_att:
            n = math.sqrt(sum(x * x for x in q_raw))
            if not 0.9 < n < 1.1:
                self.counters["invalid_setpoints"] += 1
                self.warn_once("bad-q", SEV_WARNING, "Ignoring non-unit setpoint quaternion(s)")
                return
            q_d = frames.attitude_ned_frd_to_enu_flu(np.array(q_raw) / n)
        else:
            r = [0.0 if mask & (1 << i) else float(rates[i]) for i in range(3)]
            omega = frames.frd_to_flu(np.array(r))
        self.counters["setpoints"] += 1
        self._sp_times.append(self.t_s)
        self.sp = AttitudeSetpoint(self.t_s, q_d, omega, min(1.0, max(0.0, thrust)))
        self.sp_kind = "attitude"
        self.on_setpoint()

    def on_set_position_target_local_ned(self, m) -> None:
        """Position and/or velocity targets (LOCAL_NED, all three axes of a group or none);
        accelerations are ignored; yaw used unless masked."""
        if not self._for_us(m):
            return
        mask = int(m.type_mask)
        pos_bits, vel_bits = mask & 0x7, (mask >> 3) & 0x7
        use_pos, use_vel, use_yaw = pos_bits == 0, vel_bits == 0, not mask & 1024
        if (
            m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED
            or pos_bits not in (0, 7)
            or vel_bits not in (0, 7)
            or not (use_pos or use_vel)
        ):
            self.counters["invalid_setpoints"] += 1
            self.warn_once("bad-pos-sp", SEV_WARNING, "Ignoring unsupported position setpoint(s)")
            return
        used = ([m.x, m.y, m.z] if use_pos else []) + ([m.vx, m.vy, m.vz] if use_vel else [])
        used += [m.yaw] if use_yaw else []
        if not all(math.isfinite(x) for x in used):
            self.counters["nan_setpoints"] += 1
            self.warn_once("nan-sp", SEV_WARNING, "Ignoring non-finite setpoint(s)")
            return
        if (use_pos and max(abs(m.x), abs(m.y), abs(m.z)) > MAX_POSITION_M) or (
            use_vel and math.sqrt(m.vx * m.vx + m.vy * m.vy + m.vz * m.vz) > MAX_TARGET_SPEED_M_S
        ):
            self.counters["invalid_setpoints"] += 1
            self.warn_once("range-pos-sp", SEV_WARNING, "Ignoring out-of-range position setpoint(s)")
            return
        p_d = frames.ned_to_enu(np.array([m.x, m.y, m.z])) if use_pos else None
        v_d = frames.ned_to_enu(np.array([m.vx, m.vy, m.vz])) if use_vel else None
        yaw = frames.yaw_ned_to_enu(float(m.yaw)) if use_yaw else None
        self.counters["setpoints"] += 1
        self._sp_times.append(self.t_s)
        self.pos_sp = PositionSetpoint(self.t_s, p_d, v_d, yaw)
        self.sp_kind = "position"
        self.on_setpoint()

    def offboard_position_command(self) -> tuple[np.ndarray | None, float]:
        """Eq. 5 on the estimate towards the last position/velocity target."""
        if not self.position_ok():
            return (None, 0.0) if self.landed else self.no_position_descent()
        sp = self.pos_sp
        est = self.v.estimator
        p_d = sp.p_d_m if sp.p_d_m is not None else est.p_m
        v_d = sp.v_d_m_s if sp.v_d_m_s is not None else np.zeros(3)
        f = self.v.pos_ctrl.force(est.p_m, est.v_m_s, p_d, v_d)
        return self._force_to_command(f, self._hold_yaw_rad if sp.yaw_enu_rad is None else sp.yaw_enu_rad)

    def on_setpoint(self) -> None:
        """Flavour hook on every valid attitude setpoint."""

    def _vision(self, x: float, y: float, z: float) -> None:
        if not _finite(x, y, z) or max(abs(x), abs(y), abs(z)) > MAX_POSITION_M:
            self.counters["vision_rejected"] += 1
            self.warn_once("bad-vision", SEV_WARNING, "Ignoring invalid vision position")
            return
        self.counters["vision"] += 1
        if self.v.estimator.source == "vision":
            self.v.estimator.on_vision(self.t_s, frames.ned_to_enu(np.array([x, y, z])))

    def on_vision_position_estimate(self, m) -> None:
        self._vision(m.x, m.y, m.z)

    def on_odometry(self, m) -> None:
        if m.frame_id not in _ODOMETRY_NED_FRAMES:
            self.counters["vision_rejected"] += 1
            self.warn_once("odom-frame", SEV_WARNING, f"ODOMETRY frame {m.frame_id} unsupported, want NED")
            return
        self._vision(m.x, m.y, m.z)

    def on_set_mode(self, m) -> None:
        if m.target_system not in (0, self.sysid):
            self.counters["not_for_us"] += 1
            return
        self.counters["mode_requests"] += 1
        if self.refuse["silent"]:
            self.counters["commands_unanswered"] += 1
            return
        self._do_set_mode(
            mav.MAV_CMD_DO_SET_MODE, *self.split_custom_mode(m.base_mode, m.custom_mode), (0, 0), ack=False
        )

    def split_custom_mode(self, base_mode: int, custom_mode: int) -> tuple[float, float, float]:
        return float(base_mode), float(custom_mode), 0.0

    def on_command_long(self, m) -> None:
        if not self._for_us(m):
            return
        self._command(
            m.command,
            [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7],
            (m.get_srcSystem(), m.get_srcComponent()),
        )

    def on_command_int(self, m) -> None:
        if not self._for_us(m):
            return
        self._command(
            m.command,
            [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z],
            (m.get_srcSystem(), m.get_srcComponent()),
        )

    def _command(self, cmd: int, p: list, who: tuple[int, int]) -> None:
        self.counters["commands"] += 1
        c = mav
        if cmd == c.MAV_CMD_COMPONENT_ARM_DISARM and _finite(p[0]) and p[0] == 1.0:
            self.counters["arm_requests"] += 1
        if cmd == c.MAV_CMD_DO_SET_MODE:
            self.counters["mode_requests"] += 1
        if self.refuse["silent"] and cmd in _SILENCED:
            self.counters["commands_unanswered"] += 1
            return None
        if cmd == c.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _finite(p[1]) and round(p[1]) == FORCE_MAGIC
            if not _finite(p[0]) or p[0] not in (0.0, 1.0):
                self.counters["bad_fields"] += 1
                self.statustext(SEV_WARNING, f"Arm/disarm: invalid param1 {p[0]}"[:50])
                return self.ack(cmd, c.MAV_RESULT_DENIED, who)
            if p[0] == 1.0:
                ok, why = (False, "refused (test hook)") if self.refuse["arm"] else self.arm(force)
                if not ok:
                    self.statustext(SEV_CRITICAL, f"{self.ARM_PREFIX}: {why}"[:50])
            else:
                ok, why = self.disarm("by external command", force)
                if not ok:
                    self.statustext(SEV_CRITICAL, f"Disarming denied: {why}"[:50])
            return self.ack(cmd, c.MAV_RESULT_ACCEPTED if ok else c.MAV_RESULT_DENIED, who)
        if cmd == c.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(cmd, p[0], p[1], p[2], who)
        if cmd == c.MAV_CMD_NAV_TAKEOFF:
            result, why = self.on_takeoff_command(p[6])
            if why:
                self.statustext(SEV_CRITICAL, f"Takeoff denied: {why}"[:50])
            return self.ack(cmd, result, who)
        if cmd == c.MAV_CMD_NAV_LAND:
            ok, why = self.set_mode(self.LAND_MODE, "land command")
            if not ok:
                self.statustext(SEV_CRITICAL, f"Land denied: {why}"[:50])
            return self.ack(cmd, c.MAV_RESULT_ACCEPTED if ok else c.MAV_RESULT_DENIED, who)
        if cmd == c.MAV_CMD_NAV_RETURN_TO_LAUNCH and "RTL" in self.MODES:
            ok, why = self.set_mode("RTL", "return command")
            if not ok:
                self.statustext(SEV_CRITICAL, f"Return denied: {why}"[:50])
            return self.ack(cmd, c.MAV_RESULT_ACCEPTED if ok else c.MAV_RESULT_DENIED, who)
        if cmd == c.MAV_CMD_DO_FLIGHTTERMINATION:
            if _finite(p[0]) and p[0] >= 0.5:
                self.armed = False
                self.statustext(SEV_CRITICAL, "Flight termination: motors off")
            return self.ack(cmd, c.MAV_RESULT_ACCEPTED, who)
        if cmd == c.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self.ack(cmd, self._set_interval(p[0], p[1]), who)
        if cmd == c.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not _finite(p[0]) or int(p[0]) not in _ID_TO_STREAM:
                return self.ack(cmd, c.MAV_RESULT_UNSUPPORTED, who)
            iv = self._interval_s[_ID_TO_STREAM[int(p[0])]]
            self.ack(cmd, c.MAV_RESULT_ACCEPTED, who)
            return self.send(
                mav.MAVLink_message_interval_message(int(p[0]), -1 if iv is None else int(iv * 1e6))
            )
        if cmd == c.MAV_CMD_REQUEST_MESSAGE:
            msg = self.message_by_id(int(p[0])) if _finite(p[0]) and 0 <= p[0] < 2**24 else None
            if msg is None:
                return self.ack(cmd, c.MAV_RESULT_UNSUPPORTED, who)
            self.ack(cmd, c.MAV_RESULT_ACCEPTED, who)
            return self.send(msg)
        if cmd == c.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.ack(cmd, c.MAV_RESULT_ACCEPTED, who)
            return self.send(self.msg_autopilot_version())
        if cmd == c.MAV_CMD_GET_HOME_POSITION:
            self.ack(cmd, c.MAV_RESULT_ACCEPTED, who)
            return self.send_home_position()
        self.unsupported_commands[cmd] = self.unsupported_commands.get(cmd, 0) + 1
        return self.ack(cmd, c.MAV_RESULT_UNSUPPORTED, who)

    def _do_set_mode(self, cmd: int, base: float, main: float, sub: float, who, ack: bool = True) -> None:
        if not _finite(base, main) or (sub is not None and not _finite(sub)):
            self.counters["bad_fields"] += 1
            if ack:
                self.ack(cmd, mav.MAV_RESULT_DENIED, who)
            return
        name = None
        if int(base) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            name = self.decode_mode(base, main, sub)
        if name is None:
            self.counters["bad_fields"] += 1
            self.statustext(SEV_WARNING, f"Unsupported mode {base:g}/{main:g}/{sub:g}"[:50])
            if ack:
                self.ack(cmd, mav.MAV_RESULT_UNSUPPORTED, who)
            return
        if self.refuse["offboard"] and name in (self.resolve_mode_name("OFFBOARD"), "GUIDED_NOGPS"):
            ok, why = False, "refused (test hook)"
        else:
            ok, why = self.set_mode(name, "command")
        if not ok:
            self.statustext(SEV_CRITICAL, f"Mode {name} denied: {why}"[:50])
        if ack:
            self.ack(cmd, mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED, who)

    def _set_interval(self, msg_id: float, interval_us: float) -> int:
        if not _finite(msg_id, interval_us) or int(msg_id) not in _ID_TO_STREAM:
            return mav.MAV_RESULT_UNSUPPORTED
        name = _ID_TO_STREAM[int(msg_id)]
        if interval_us == 0:
            self._interval_s[name] = self._default_interval_s[name]
        elif interval_us < 0:
            if name == "HEARTBEAT":
                return mav.MAV_RESULT_DENIED
            self._interval_s[name] = None
        elif interval_us < 1000:
            # faster than 1 kHz is more than the physics produces
            return mav.MAV_RESULT_DENIED
        else:
            self._interval_s[name] = interval_us * 1e-6
        self._next_due_s[name] = self.t_s
        self._update_next_any_due()
        return mav.MAV_RESULT_ACCEPTED

    # ----- parameters ------------------------------------------------------------------
    def _param_value_msg(self, name: str):
        spec = self.PARAM_TABLE[name]
        wire = encode_wire(spec, self.params[name], self.BYTEWISE_PARAMS)
        return mav.MAVLink_param_value_message(
            name.encode(), wire, spec.param_type, len(self._param_names), self._param_names.index(name)
        )

    def on_param_request_list(self, m) -> None:
        if not self._for_us(m):
            return
        for name in self._param_names:
            self.send(self._param_value_msg(name))

    def on_param_request_read(self, m) -> None:
        if not self._for_us(m):
            return
        name = _text(m.param_id)
        if m.param_index >= 0:
            if m.param_index < len(self._param_names):
                name = self._param_names[m.param_index]
            else:
                return
        if name in self.PARAM_TABLE:
            self.send(self._param_value_msg(name))

    def on_param_set(self, m) -> None:
        if not self._for_us(m):
            return
        name = _text(m.param_id)
        spec = self.PARAM_TABLE.get(name)
        if spec is None:
            self.counters["bad_fields"] += 1
            self.statustext(SEV_WARNING, f"Unknown parameter {name!r}"[:50])
            return
        try:
            value = spec.check(decode_wire(m.param_type, m.param_value, self.BYTEWISE_PARAMS))
        except ValueError as e:
            self.counters["bad_fields"] += 1
            self.statustext(SEV_WARNING, f"Param rejected: {e}"[:50])
        else:
            self.params[name] = value
            self._configure_plant()
            self.on_param_changed(name)
        # echo the stored value either way, so the client sees what is in force
        self.send(self._param_value_msg(name))

    def _configure_plant(self) -> None:
        """Hand the parameters to the vehicle's own inner loop, if it has one."""
        plant = self.v.plant
        if plant is not None:
            plant.configure(self.params, self.params.get(THRUST_CURVE_PARAM[plant.name]))

    def on_param_changed(self, name: str) -> None:
        """Flavour hook after a PARAM_SET was stored."""

    # ----- external control (pilot takeover, world) ------------------------------------
    def status(self) -> dict:
        """A JSON-able snapshot for the status key and the console line."""
        s = self.v.state
        return {
            "sysid": self.sysid,
            "flavour": self.FLAVOUR,
            "mode": self.mode,
            "armed": self.armed,
            "landed": self.landed,
            "crashed": self.crashed,
            "estimate_ok": self.position_ok(),
            "p_enu_m": [round(float(x), 4) for x in s.p_m],
            "tilt_deg": round(self.v.tilt_deg, 2),
            "counters": dict(self.counters),
            "refuse": dict(self.refuse),
            "unsupported_commands": {str(k): v for k, v in self.unsupported_commands.items()},
        }
