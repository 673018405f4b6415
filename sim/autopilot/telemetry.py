"""Telemetry of a simulated autopilot: the stream schedule (SET/GET_MESSAGE_INTERVAL) and the
builders of the messages it streams or sends on request.

Runs on the simulator's real-time thread: :meth:`TelemetrySchedule.due` once per physics tick
(``World.step``), interval commands from ``World.poll_io`` between ticks. The builders are
functions of what they report: ENU/FLU values in, NED/FRD fields out, converted with
:mod:`flightd.geometry.frames`. Local NED positions share the world origin (the mocap frame).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mav

from flightd.geometry import frames
from flightd.geometry import quaternion as quat

EARTH_RADIUS_M = 6378137.0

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
ID_TO_STREAM = {v: k for k, v in STREAM_IDS.items()}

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
_POSITION_SENSORS = mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
#: faster than 1 kHz is more than the physics produces [us]
MIN_INTERVAL_US = 1000


class TelemetrySchedule:
    """When each stream of :data:`STREAM_IDS` is due; ``rates_hz`` gives the boot defaults
    (a stream missing or <= 0 is off until a client asks for it)."""

    def __init__(self, rates_hz: dict | None):
        self.interval_s: dict[str, float | None] = {}
        self._default_s: dict[str, float | None] = {}
        for name in STREAM_IDS:
            hz = (rates_hz or {}).get(name, 0.0)
            iv = 1.0 / hz if hz and hz > 0 else None
            self._default_s[name] = iv
            self.interval_s[name] = iv
        self._next_due_s = {name: 0.0 for name in STREAM_IDS}
        self._next_any_due_s = 0.0

    def due(self, t_s: float) -> list[str]:
        """The streams due at ``t_s`` [s], their next time booked."""
        if t_s + 1e-9 < self._next_any_due_s:
            return []  # the common case at physics rate: nothing due this tick
        names = []
        for name, iv in self.interval_s.items():
            if iv is None:
                continue
            due = self._next_due_s[name]
            if t_s + 1e-9 >= due:
                # keep the long-run rate exact; after a stall restart instead of bursting
                self._next_due_s[name] = due + iv if t_s - due < iv else t_s + iv
                names.append(name)
        self._update_next_any_due()
        return names

    def _update_next_any_due(self) -> None:
        dues = [self._next_due_s[n] for n, iv in self.interval_s.items() if iv is not None]
        self._next_any_due_s = min(dues) if dues else math.inf

    def set_interval(self, msg_id: int, interval_us: float, t_s: float) -> int:
        """SET_MESSAGE_INTERVAL (0 = default, < 0 = off); returns the MAV_RESULT."""
        name = ID_TO_STREAM.get(msg_id)
        if name is None:
            return mav.MAV_RESULT_UNSUPPORTED
        if interval_us == 0:
            self.interval_s[name] = self._default_s[name]
        elif interval_us < 0:
            if name == "HEARTBEAT":
                return mav.MAV_RESULT_DENIED
            self.interval_s[name] = None
        elif interval_us < MIN_INTERVAL_US:
            return mav.MAV_RESULT_DENIED
        else:
            self.interval_s[name] = interval_us * 1e-6
        self._next_due_s[name] = t_s
        self._update_next_any_due()
        return mav.MAV_RESULT_ACCEPTED

    def interval_us(self, msg_id: int) -> int | None:
        """MESSAGE_INTERVAL's value for a stream (-1 = off), None if not one of ours."""
        name = ID_TO_STREAM.get(msg_id)
        if name is None:
            return None
        iv = self.interval_s[name]
        return -1 if iv is None else round(iv * 1e6)


def time_boot_ms(t_s: float) -> int:
    return int(t_s * 1000.0) & 0xFFFFFFFF


def heartbeat(mav_autopilot: int, custom_mode: int, *, armed: bool, crashed: bool):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    if crashed:
        status = mav.MAV_STATE_EMERGENCY
    elif armed:
        status = mav.MAV_STATE_ACTIVE
    else:
        status = mav.MAV_STATE_STANDBY
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav_autopilot, base, custom_mode, status, 3)


def sys_status(*, vision: bool, position_ok: bool, prearm_ok: bool, crashed: bool):
    """SYS_STATUS: every sensor present and healthy, the position source (vision or GPS) healthy
    while the estimate is, the pre-arm bit while armable, the motors unhealthy after a crash."""
    present = _SENSORS | mav.MAV_SYS_STATUS_PREARM_CHECK | _POSITION_SENSORS
    pos_bit = mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION if vision else mav.MAV_SYS_STATUS_SENSOR_GPS
    enabled = _SENSORS | mav.MAV_SYS_STATUS_PREARM_CHECK | pos_bit
    health = _SENSORS
    if position_ok:
        health |= pos_bit
    if prearm_ok:
        health |= mav.MAV_SYS_STATUS_PREARM_CHECK
    if crashed:
        health &= ~mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    return mav.MAVLink_sys_status_message(present, enabled, health, 150, 16200, -1, 100, 0, 0, 0, 0, 0, 0)


def extended_sys_state(landed_state: int):
    return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, landed_state)


def local_position_ned(t_s: float, p_enu_m: np.ndarray, v_enu_m_s: np.ndarray):
    p = frames.enu_to_ned_xyz(p_enu_m)
    vel = frames.enu_to_ned_xyz(v_enu_m_s)
    return mav.MAVLink_local_position_ned_message(time_boot_ms(t_s), *p, *vel)


def attitude_quaternion(t_s: float, q_ned_frd: list[float], omega_frd_rad_s: list[float]):
    return mav.MAVLink_attitude_quaternion_message(time_boot_ms(t_s), *q_ned_frd, *omega_frd_rad_s)


def attitude(t_s: float, q_ned_frd: list[float], omega_frd_rad_s: list[float]):
    roll, pitch, yaw = quat.to_euler_zyx(q_ned_frd)
    return mav.MAVLink_attitude_message(time_boot_ms(t_s), roll, pitch, yaw, *omega_frd_rad_s)


def lla(home_lla: tuple[float, float, float], p_enu_m: np.ndarray) -> tuple[int, int, int]:
    """(lat, lon [1e-7 deg], alt AMSL [mm]) of an ENU point, the origin at ``home_lla`` (deg, deg, m)."""
    lat0, lon0, alt0 = home_lla
    lat = lat0 + math.degrees(p_enu_m[1] / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(p_enu_m[0] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return round(lat * 1e7), round(lon * 1e7), round((alt0 + p_enu_m[2]) * 1000.0)


def global_position_int(
    t_s: float,
    home_lla: tuple[float, float, float],
    home_enu_m: np.ndarray,
    p_enu_m: np.ndarray,
    v_enu_m_s: np.ndarray,
    q_ned_frd: list[float],
):
    lat, lon, alt = lla(home_lla, p_enu_m)
    vel = frames.enu_to_ned_xyz(v_enu_m_s)
    _, _, yaw = quat.to_euler_zyx(q_ned_frd)
    hdg = round(math.degrees(yaw) % 360.0 * 100.0) % 36000
    rel = round((p_enu_m[2] - home_enu_m[2]) * 1000.0)
    vcm = [int(max(-32767, min(32767, round(x * 100.0)))) for x in vel]
    return mav.MAVLink_global_position_int_message(time_boot_ms(t_s), lat, lon, alt, rel, *vcm, hdg)


def home_position(t_s: float, home_lla: tuple[float, float, float], home_enu_m: np.ndarray):
    lat, lon, alt = lla(home_lla, home_enu_m)
    h = frames.enu_to_ned(home_enu_m)
    return mav.MAVLink_home_position_message(
        lat, lon, alt, *map(float, h), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(t_s * 1e6)
    )


def autopilot_version(*, bytewise_params: bool, flight_sw_version: int, sysid: int):
    caps = (
        mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | mav.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
        | (
            mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if bytewise_params
            else mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
    )
    zeros8 = [0] * 8
    return mav.MAVLink_autopilot_version_message(
        caps, flight_sw_version, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, 0x53494D0000 + sysid
    )
