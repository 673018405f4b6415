"""The one place that knows frames.

Inside flightd and the simulator everything is **ENU** (world: x east, y north, z up) and
**FLU** (body: x forward, y left, z up). PX4 and ArduPilot speak **NED** (x north, y east,
z down) and **FRD** (x forward, y right, z down). Convert only at the MAVLink boundary, with
these functions, and nowhere else. Pure functions, on the caller's thread (the daemon's
control thread and MAVSDK's callback threads, the simulator's loop thread).

Both changes of frame are half turns, so each conversion is its own inverse:

- ENU ↔ NED: swap x and y, negate z. As a rotation: π about (1, 1, 0)/√2.
- FLU ↔ FRD: negate y and z. As a rotation: π about body x.

Attitudes are quaternions ``[w, x, y, z]`` (see :mod:`flightd.geometry.quaternion`) that
rotate body vectors into the world: ``q_ned_frd = Q_NED_ENU ⊗ q_enu_flu ⊗ Q_FLU_FRD``.
"""

from __future__ import annotations

import math

import numpy as np

from flightd.geometry import quaternion as quat

_S = 1.0 / math.sqrt(2.0)
#: rotates ENU-expressed vectors into NED (half turn about the NE diagonal)
Q_NED_ENU = np.array([0.0, _S, _S, 0.0])
#: rotates FRD-expressed vectors into FLU (half turn about body x)
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])
_Q_NED_ENU_T = tuple(Q_NED_ENU.tolist())
_Q_FLU_FRD_T = tuple(Q_FLU_FRD.tolist())


def enu_to_ned(v_enu) -> np.ndarray:
    """Position, velocity or acceleration: ENU → NED. Shape (3,) or (..., 3)."""
    v = np.asarray(v_enu, dtype=float)
    return np.stack((v[..., 1], v[..., 0], -v[..., 2]), axis=-1)


def enu_to_ned_xyz(v_enu) -> tuple[float, float, float]:
    """:func:`enu_to_ned` of one vector (array or 3-tuple) as plain floats."""
    x, y, z = v_enu.tolist() if isinstance(v_enu, np.ndarray) else v_enu
    return float(y), float(x), -float(z)


def ned_to_enu(v_ned) -> np.ndarray:
    """Position, velocity or acceleration: NED → ENU (the same swap)."""
    return enu_to_ned(v_ned)


def ned_to_enu_xyz(v_ned) -> tuple[float, float, float]:
    """:func:`ned_to_enu` of one vector (array or 3-tuple) as plain floats (the same swap)."""
    return enu_to_ned_xyz(v_ned)


def flu_to_frd(v_flu) -> np.ndarray:
    """Body vector (rates, torques, forces): FLU → FRD. Shape (3,) or (..., 3)."""
    v = np.asarray(v_flu, dtype=float)
    return np.stack((v[..., 0], -v[..., 1], -v[..., 2]), axis=-1)


def flu_to_frd_xyz(v_flu) -> tuple[float, float, float]:
    """:func:`flu_to_frd` of one vector (array or 3-tuple) as plain floats."""
    x, y, z = v_flu.tolist() if isinstance(v_flu, np.ndarray) else v_flu
    return float(x), -float(y), -float(z)


def frd_to_flu(v_frd) -> np.ndarray:
    """Body vector: FRD → FLU (the same flip)."""
    return flu_to_frd(v_frd)


def attitude_enu_flu_to_ned_frd(q_enu_flu: np.ndarray) -> np.ndarray:
    """Attitude quaternion FLU→ENU into FRD→NED (the one MAVLink carries), scalar ≥ 0."""
    return np.array(attitude_enu_flu_to_ned_frd_wxyz(q_enu_flu))


def attitude_enu_flu_to_ned_frd_wxyz(q_enu_flu) -> tuple[float, float, float, float]:
    """:func:`attitude_enu_flu_to_ned_frd` on plain floats (array or tuple in)."""
    q = quat.multiply_wxyz(quat.multiply_wxyz(_Q_NED_ENU_T, q_enu_flu), _Q_FLU_FRD_T)
    return (-q[0], -q[1], -q[2], -q[3]) if q[0] < 0.0 else q


def attitude_ned_frd_to_enu_flu_wxyz(q_ned_frd) -> tuple[float, float, float, float]:
    """:func:`attitude_ned_frd_to_enu_flu` on plain floats (array or tuple in): both changes of
    frame are half turns, each its own inverse, so this is the same product as the other way."""
    return attitude_enu_flu_to_ned_frd_wxyz(q_ned_frd)


def attitude_ned_frd_to_enu_flu(q_ned_frd: np.ndarray) -> np.ndarray:
    """Attitude quaternion FRD→NED into FLU→ENU, scalar ≥ 0."""
    q = quat.multiply(quat.multiply(quat.conjugate(Q_NED_ENU), q_ned_frd), quat.conjugate(Q_FLU_FRD))
    return quat.positive(q)


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading: ENU yaw (from east, counter-clockwise) → NED yaw (from north, clockwise)."""
    return wrap_pi(0.5 * math.pi - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading: NED yaw → ENU yaw (the same reflection)."""
    return yaw_enu_to_ned(yaw_ned_rad)


def wrap_pi(angle_rad: float) -> float:
    """Angle wrapped into [-π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def attitude_to_euler_ned_deg(q_enu_flu) -> tuple[float, float, float]:
    """ENU/FLU attitude ``[w, x, y, z]`` (array or tuple) → the autopilot's ``(roll_deg,
    pitch_deg, yaw_deg)`` (NED/FRD, Z-Y-X). Plain floats throughout: the control tick calls it."""
    r, p, y = quat.to_euler_zyx(attitude_enu_flu_to_ned_frd_wxyz(q_enu_flu))
    return math.degrees(r), math.degrees(p), math.degrees(y)


def euler_ned_deg_to_attitude(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """The autopilot's NED/FRD Euler angles (deg) → ENU/FLU attitude quaternion."""
    q_ned = quat.from_euler_zyx(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    return attitude_ned_frd_to_enu_flu(q_ned)
