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
    # the rest of PX4's onboard set (sim.config.TELEMETRY_PRESETS["px4-onboard"]); off by default
    "HIGHRES_IMU": mav.MAVLINK_MSG_ID_HIGHRES_IMU,
    "ODOMETRY": mav.MAVLINK_MSG_ID_ODOMETRY,
    "ALTITUDE": mav.MAVLINK_MSG_ID_ALTITUDE,
    "ATTITUDE_TARGET": mav.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    "POSITION_TARGET_LOCAL_NED": mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    "SERVO_OUTPUT_RAW": mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    "VFR_HUD": mav.MAVLINK_MSG_ID_VFR_HUD,
    "WIND_COV": mav.MAVLINK_MSG_ID_WIND_COV,
    "ESTIMATOR_STATUS": mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
    "SYSTEM_TIME": mav.MAVLINK_MSG_ID_SYSTEM_TIME,
    "UTM_GLOBAL_POSITION": mav.MAVLINK_MSG_ID_UTM_GLOBAL_POSITION,
    "BATTERY_STATUS": mav.MAVLINK_MSG_ID_BATTERY_STATUS,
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
        #: the streams that are on (name -> interval [s]): what ``due`` walks
        self._on: dict[str, float] = {}
        self._next_any_due_s = 0.0
        self._intervals_changed()

    def due(self, t_s: float) -> list[str]:
        """The streams due at ``t_s`` [s], their next time booked."""
        if t_s + 1e-9 < self._next_any_due_s:
            return []  # the common case at physics rate: nothing due this tick
        names = []
        for name, iv in self._on.items():
            due = self._next_due_s[name]
            if t_s + 1e-9 >= due:
                # keep the long-run rate exact; after a stall restart instead of bursting
                self._next_due_s[name] = due + iv if t_s - due < iv else t_s + iv
                names.append(name)
        self._update_next_any_due()
        return names

    def _intervals_changed(self) -> None:
        self._on = {n: iv for n, iv in self.interval_s.items() if iv is not None}
        self._update_next_any_due()

    def _update_next_any_due(self) -> None:
        dues = [self._next_due_s[n] for n in self._on]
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
        self._intervals_changed()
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


#: what SYS_STATUS and BATTERY_STATUS report: 4 cells of 4.05 V (16.2 V), current unknown
BATTERY_CELLS_MV = (4050, 4050, 4050, 4050)


def _cm_s(x: float) -> int:
    """A speed [m/s] as MAVLink's int16 cm/s, clamped."""
    return int(max(-32767, min(32767, round(x * 100.0))))


def alt_amsl_m(home_lla: tuple[float, float, float], p_enu_m) -> float:
    """Altitude above mean sea level [m] of an ENU point, the origin at ``home_lla``'s altitude."""
    return home_lla[2] + float(p_enu_m[2])


def _rel_alt_mm(p_enu_m, home_enu_m) -> int:
    """Height above home [mm]."""
    return round((float(p_enu_m[2]) - float(home_enu_m[2])) * 1000.0)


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
    return mav.MAVLink_sys_status_message(
        present, enabled, health, 150, sum(BATTERY_CELLS_MV), -1, 100, 0, 0, 0, 0, 0, 0
    )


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
    lat0, lon0 = home_lla[0], home_lla[1]
    lat = lat0 + math.degrees(p_enu_m[1] / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(p_enu_m[0] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return round(lat * 1e7), round(lon * 1e7), round(alt_amsl_m(home_lla, p_enu_m) * 1000.0)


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
    vcm = [_cm_s(x) for x in vel]
    return mav.MAVLink_global_position_int_message(
        time_boot_ms(t_s), lat, lon, alt, _rel_alt_mm(p_enu_m, home_enu_m), *vcm, hdg
    )


def home_position(t_s: float, home_lla: tuple[float, float, float], home_enu_m: np.ndarray):
    lat, lon, alt = lla(home_lla, home_enu_m)
    h = frames.enu_to_ned(home_enu_m)
    return mav.MAVLink_home_position_message(
        lat, lon, alt, *map(float, h), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(t_s * 1e6)
    )


# ----- the rest of PX4's onboard set -------------------------------------------------------

#: Earth's magnetic field at the default home (Zurich) [gauss, ENU]: 0.21 north, 0.43 down
MAG_ENU_GAUSS = (0.0, 0.21, -0.43)
UINT16_MAX = 0xFFFF
INT16_MAX = 0x7FFF
#: HIGHRES_IMU.fields_updated: accel, gyro, mag, abs/diff pressure, pressure alt, temperature
HIGHRES_IMU_FIELDS = 0x1FFF
#: POSITION_TARGET_LOCAL_NED.type_mask: acceleration and yaw rate not set (bits 6-8, 11)
_PT_IGNORE_ACCEL_YAW_RATE = 0x1C0 | 0x800
_PT_IGNORE_VELOCITY = 0x38
_PT_IGNORE_POSITION = 0x07
_ESTIMATOR_OK = (
    mav.ESTIMATOR_ATTITUDE
    | mav.ESTIMATOR_VELOCITY_HORIZ
    | mav.ESTIMATOR_VELOCITY_VERT
    | mav.ESTIMATOR_POS_HORIZ_REL
    | mav.ESTIMATOR_POS_HORIZ_ABS
    | mav.ESTIMATOR_POS_VERT_ABS
    | mav.ESTIMATOR_PRED_POS_HORIZ_REL
    | mav.ESTIMATOR_PRED_POS_HORIZ_ABS
)
_UTM_FLAGS = (
    mav.UTM_DATA_AVAIL_FLAGS_TIME_VALID
    | mav.UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
    | mav.UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE
    | mav.UTM_DATA_AVAIL_FLAGS_RELATIVE_ALTITUDE_AVAILABLE
    | mav.UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE
    | mav.UTM_DATA_AVAIL_FLAGS_VERTICAL_VELO_AVAILABLE
)


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA static pressure [hPa] at ``alt_amsl_m`` [m] (troposphere)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def highres_imu(t_s: float, f_flu_m_s2, omega_frd_rad_s, q_enu_flu: np.ndarray, alt_amsl_m: float):
    """HIGHRES_IMU: the specific force ``f_flu_m_s2`` [m/s^2, body FLU] (what an accelerometer
    measures: -9.81 on z FRD at rest), the gyro ``omega_frd_rad_s`` [rad/s, FRD], Earth's field
    rotated into the body [gauss, FRD], the static pressure at ``alt_amsl_m`` [hPa]."""
    acc = frames.flu_to_frd_xyz(f_flu_m_s2)
    mag = frames.flu_to_frd_xyz(quat.rotate_inverse(q_enu_flu, np.asarray(MAG_ENU_GAUSS)))
    return mav.MAVLink_highres_imu_message(
        int(t_s * 1e6),
        *acc,
        *omega_frd_rad_s,
        *mag,
        pressure_hpa(alt_amsl_m),
        0.0,
        alt_amsl_m,
        25.0,
        HIGHRES_IMU_FIELDS,
        0,
    )


def odometry(
    t_s: float,
    p_enu_m: np.ndarray,
    v_enu_m_s: np.ndarray,
    q_enu_flu: np.ndarray,
    q_ned_frd: list[float],
    omega_frd_rad_s: list[float],
):
    """ODOMETRY as PX4 sends it: pose in local NED (frame LOCAL_NED), velocity and rates in the
    body (child frame BODY_FRD), covariances unknown (NaN in the first element)."""
    p = frames.enu_to_ned_xyz(p_enu_m)
    v_body = frames.flu_to_frd_xyz(quat.rotate_inverse(q_enu_flu, np.asarray(v_enu_m_s, dtype=float)))
    cov = [math.nan] + [0.0] * 20
    return mav.MAVLink_odometry_message(
        int(t_s * 1e6),
        mav.MAV_FRAME_LOCAL_NED,
        mav.MAV_FRAME_BODY_FRD,
        *p,
        q_ned_frd,
        *v_body,
        *omega_frd_rad_s,
        cov,
        cov,
        0,
        mav.MAV_ESTIMATOR_TYPE_VIO,
        100,
    )


def altitude(t_s: float, home_lla: tuple[float, float, float], home_enu_m: np.ndarray, p_enu_m: np.ndarray):
    """ALTITUDE [m]: AMSL (also the monotonic one), above the local origin, above home; no
    terrain or rangefinder (NaN)."""
    amsl = alt_amsl_m(home_lla, p_enu_m)
    z = float(p_enu_m[2])
    return mav.MAVLink_altitude_message(
        int(t_s * 1e6), amsl, amsl, z, z - float(home_enu_m[2]), math.nan, math.nan
    )


def attitude_target(t_s: float, q_ned_frd, rates_frd_rad_s, thrust: float):
    """ATTITUDE_TARGET: the attitude [NED/FRD] and body rates [rad/s, FRD] flown, thrust 0..1."""
    return mav.MAVLink_attitude_target_message(
        time_boot_ms(t_s), 0, list(q_ned_frd), *rates_frd_rad_s, min(max(thrust, 0.0), 1.0)
    )


def position_target_local_ned(t_s: float, p_enu_m, v_enu_m_s, yaw_enu_rad: float):
    """POSITION_TARGET_LOCAL_NED: the position [m] and velocity [m/s] targets in local NED (None:
    not set, NaN and its type_mask bits), the yaw target [rad, NED]."""
    mask = _PT_IGNORE_ACCEL_YAW_RATE
    if p_enu_m is None:
        p = (math.nan,) * 3
        mask |= _PT_IGNORE_POSITION
    else:
        p = frames.enu_to_ned_xyz(p_enu_m)
    if v_enu_m_s is None:
        vel = (math.nan,) * 3
        mask |= _PT_IGNORE_VELOCITY
    else:
        vel = frames.enu_to_ned_xyz(v_enu_m_s)
    return mav.MAVLink_position_target_local_ned_message(
        time_boot_ms(t_s),
        mav.MAV_FRAME_LOCAL_NED,
        mask,
        *p,
        *vel,
        0.0,
        0.0,
        0.0,
        frames.yaw_enu_to_ned(yaw_enu_rad),
        0.0,
    )


def servo_output_raw(t_s: float, motors: tuple[float, float, float, float] | None):
    """SERVO_OUTPUT_RAW: the four motors' PWM [us], 1000 + 1000 x the command 0..1 in PX4's
    quad-X order (front right, rear left, front left, rear right); 900 (PX4's disarmed value)
    for each when ``motors`` is None."""
    if motors is None:
        pwm = [900] * 4
    else:
        pwm = [1000 + round(1000.0 * min(max(u, 0.0), 1.0)) for u in motors]
    return mav.MAVLink_servo_output_raw_message(int(t_s * 1e6) & 0xFFFFFFFF, 0, *pwm, *([0] * 12))


def motor_commands(thrust_norm: float, torque_frd_norm) -> tuple[float, float, float, float]:
    """Per-motor commands 0..1 of a quad-X mix (PX4's motor order): collective ``thrust_norm``
    and roll/pitch/yaw torques [FRD, each as a fraction of the airframe's maximum]."""
    r, p, y = (0.25 * float(x) for x in torque_frd_norm)
    c = thrust_norm
    # roll right lifts the left motors, pitch up the front ones, yaw right the CCW ones (1, 2)
    return (c - r + p + y, c + r - p + y, c + r + p - y, c - r - p - y)


def vfr_hud(p_enu_m, v_enu_m_s, yaw_ned_rad: float, throttle: float, alt_amsl_m: float):
    """VFR_HUD: no wind, so airspeed = ground speed [m/s]; heading [deg 0..359], throttle [%],
    AMSL altitude [m], climb rate [m/s, up]."""
    gs = math.hypot(float(v_enu_m_s[0]), float(v_enu_m_s[1]))
    hdg = round(math.degrees(yaw_ned_rad)) % 360
    thr = round(100.0 * min(max(throttle, 0.0), 1.0))
    return mav.MAVLink_vfr_hud_message(gs, gs, hdg, thr, alt_amsl_m, float(v_enu_m_s[2]))


def wind_cov(t_s: float, alt_amsl_m: float):
    """WIND_COV: the estimator's wind (the simulator has none: zero, with zero variance)."""
    return mav.MAVLink_wind_cov_message(int(t_s * 1e6), 0.0, 0.0, 0.0, 0.0, 0.0, alt_amsl_m, 0.0, 0.0)


def estimator_status(t_s: float, *, position_ok: bool):
    """ESTIMATOR_STATUS: attitude always, velocity and position while the estimate is valid;
    innovation test ratios well inside their gates, accuracy 5 cm."""
    flags = _ESTIMATOR_OK if position_ok else mav.ESTIMATOR_ATTITUDE
    return mav.MAVLink_estimator_status_message(
        int(t_s * 1e6), flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.05, 0.05
    )


def system_time(t_s: float, unix_s: float):
    """SYSTEM_TIME: the wall clock ``unix_s`` [s since 1970] and the time since boot."""
    return mav.MAVLink_system_time_message(int(unix_s * 1e6), time_boot_ms(t_s))


def utm_global_position(
    unix_s: float,
    sysid: int,
    home_lla: tuple[float, float, float],
    home_enu_m: np.ndarray,
    p_enu_m: np.ndarray,
    v_enu_m_s: np.ndarray,
    *,
    airborne: bool,
):
    """UTM_GLOBAL_POSITION: position [1e-7 deg, mm AMSL, mm above home] and velocity [cm/s,
    NED]; the next waypoint is where it is; 5 cm / 10 cm/s accuracies; 1 s to the next update."""
    lat, lon, alt = lla(home_lla, p_enu_m)
    rel = _rel_alt_mm(p_enu_m, home_enu_m)
    vel = [_cm_s(x) for x in frames.enu_to_ned_xyz(v_enu_m_s)]
    uas_id = [sysid & 0xFF] + [0] * 17
    state = mav.UTM_FLIGHT_STATE_AIRBORNE if airborne else mav.UTM_FLIGHT_STATE_GROUND
    return mav.MAVLink_utm_global_position_message(
        int(unix_s * 1e6), uas_id, lat, lon, alt, rel, *vel, 50, 50, 10, lat, lon, alt, 100, state, _UTM_FLAGS
    )


def battery_status():
    """BATTERY_STATUS: a full 4-cell pack at constant voltage (as SYS_STATUS), current unknown."""
    cells = list(BATTERY_CELLS_MV) + [UINT16_MAX] * 6
    return mav.MAVLink_battery_status_message(
        0,
        mav.MAV_BATTERY_FUNCTION_ALL,
        mav.MAV_BATTERY_TYPE_LIPO,
        INT16_MAX,
        cells,
        -1,
        -1,
        -1,
        100,
        0,
        mav.MAV_BATTERY_CHARGE_STATE_OK,
        [0, 0, 0, 0],
        0,
        0,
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
