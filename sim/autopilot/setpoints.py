"""Offboard input of a simulated autopilot: SET_ATTITUDE_TARGET, SET_POSITION_TARGET_LOCAL_NED and
the vision pose (VISION_POSITION_ESTIMATE, ODOMETRY) checked and turned into ENU/FLU values.

Runs on the simulator's real-time thread (``World.poll_io`` dispatches incoming MAVLink between
physics ticks). Pure parsing: each function returns the setpoint or a :class:`Rejected` naming
the counter and the warning; the autopilot stores or counts it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mav

from flightd.geometry import frames

#: setpoints beyond these are garbage, not commands: refused and counted as invalid. A body
#: rate above a MEMS gyro's full scale (2000 deg/s), a speed no quadrotor reaches, a position
#: (or vision estimate) further from the origin than any mocap arena.
MAX_BODY_RATE_RAD_S = 35.0
MAX_TARGET_SPEED_M_S = 100.0
MAX_POSITION_M = 1e5
#: MAV_FRAME ids of NED-aligned local frames (LOCAL_NED 1, MOCAP_NED 14, VISION_NED 16,
#: ESTIM_NED 18, LOCAL_FRD 20); several are deprecated and missing from newer dialects
ODOMETRY_NED_FRAMES = frozenset({1, 14, 16, 18, 20})
_RATE_BITS = (
    mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)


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


@dataclass(frozen=True)
class Rejected:
    """Why an input was refused: the autopilot counter to raise, the warn-once key, the text."""

    counter: str
    key: str
    text: str


def finite(*xs) -> bool:
    """Every value is a finite int or float."""
    return all(isinstance(x, int | float) and math.isfinite(x) for x in xs)


def parse_attitude_target(m, t_s: float, last_thrust: float | None) -> AttitudeSetpoint | Rejected:
    """A SET_ATTITUDE_TARGET: attitude or body rates, and thrust (``last_thrust`` if masked)."""
    mask = int(m.type_mask)
    ignore_att = bool(mask & mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
    ignore_thrust = bool(mask & mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE)
    q_raw = [float(x) for x in m.q]
    rates = [m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate]
    used = ([] if ignore_att else q_raw) + ([] if ignore_thrust else [m.thrust])
    if ignore_att:
        used += [r for i, r in enumerate(rates) if not mask & (1 << i)]
    if not all(math.isfinite(x) for x in used):
        return Rejected("nan_setpoints", "nan-sp", "Ignoring non-finite attitude setpoint(s)")
    thrust = last_thrust if ignore_thrust else float(m.thrust)
    if (
        thrust is None
        or not (-1e-6 <= thrust <= 1.0 + 1e-6)
        or (ignore_att and (mask & _RATE_BITS) == _RATE_BITS)
        or (
            ignore_att
            and any(abs(r) > MAX_BODY_RATE_RAD_S for i, r in enumerate(rates) if not mask & (1 << i))
        )
    ):
        return Rejected("invalid_setpoints", "bad-sp", "Ignoring invalid attitude setpoint(s)")
    q_d = None
    omega = None
    if not ignore_att:
        n = math.sqrt(sum(x * x for x in q_raw))
        if not 0.9 < n < 1.1:
            return Rejected("invalid_setpoints", "bad-q", "Ignoring non-unit setpoint quaternion(s)")
        q_d = frames.attitude_ned_frd_to_enu_flu(np.array(q_raw) / n)
    else:
        r = [0.0 if mask & (1 << i) else float(rates[i]) for i in range(3)]
        omega = frames.frd_to_flu(np.array(r))
    return AttitudeSetpoint(t_s, q_d, omega, min(1.0, max(0.0, thrust)))


def parse_position_target(m, t_s: float) -> PositionSetpoint | Rejected:
    """Position and/or velocity targets (LOCAL_NED, all three axes of a group or none);
    accelerations are ignored; yaw used unless masked."""
    mask = int(m.type_mask)
    pos_bits, vel_bits = mask & 0x7, (mask >> 3) & 0x7
    use_pos, use_vel, use_yaw = pos_bits == 0, vel_bits == 0, not mask & 1024
    if (
        m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED
        or pos_bits not in (0, 7)
        or vel_bits not in (0, 7)
        or not (use_pos or use_vel)
    ):
        return Rejected("invalid_setpoints", "bad-pos-sp", "Ignoring unsupported position setpoint(s)")
    used = ([m.x, m.y, m.z] if use_pos else []) + ([m.vx, m.vy, m.vz] if use_vel else [])
    used += [m.yaw] if use_yaw else []
    if not all(math.isfinite(x) for x in used):
        return Rejected("nan_setpoints", "nan-sp", "Ignoring non-finite setpoint(s)")
    if (use_pos and max(abs(m.x), abs(m.y), abs(m.z)) > MAX_POSITION_M) or (
        use_vel and math.sqrt(m.vx * m.vx + m.vy * m.vy + m.vz * m.vz) > MAX_TARGET_SPEED_M_S
    ):
        return Rejected("invalid_setpoints", "range-pos-sp", "Ignoring out-of-range position setpoint(s)")
    p_d = frames.ned_to_enu(np.array([m.x, m.y, m.z])) if use_pos else None
    v_d = frames.ned_to_enu(np.array([m.vx, m.vy, m.vz])) if use_vel else None
    yaw = frames.yaw_ned_to_enu(float(m.yaw)) if use_yaw else None
    return PositionSetpoint(t_s, p_d, v_d, yaw)


def parse_vision(x: float, y: float, z: float) -> np.ndarray | Rejected:
    """A vision position (NED [m]) as ENU, shape (3,)."""
    if not finite(x, y, z) or max(abs(x), abs(y), abs(z)) > MAX_POSITION_M:
        return Rejected("vision_rejected", "bad-vision", "Ignoring invalid vision position")
    return frames.ned_to_enu(np.array([x, y, z]))


def parse_odometry(m) -> np.ndarray | Rejected:
    """An ODOMETRY position in a NED-aligned frame as ENU, shape (3,)."""
    if m.frame_id not in ODOMETRY_NED_FRAMES:
        return Rejected("vision_rejected", "odom-frame", f"ODOMETRY frame {m.frame_id} unsupported, want NED")
    return parse_vision(m.x, m.y, m.z)
