"""Unit quaternions, one convention everywhere: ``q = [w, x, y, z]`` (scalar first, as MAVLink).

A quaternion ``q`` describes the rotation of a body frame B relative to a world frame W
(active convention): a vector given in B is expressed in W as ``v_W = q ⊗ v_B ⊗ q*``.
Inside flightd, W is ENU and B is FLU; :mod:`flightd.geometry.frames` converts to the
autopilot's NED/FRD at the MAVLink boundary.

All functions take and return ``numpy.ndarray`` of float64: quaternions shape (4,), vectors
shape (3,). They are pure and allocation-light, and run on the caller's thread. The ``*_wxyz``
forms take arrays or tuples and return plain float tuples: the control tick uses them because,
woken from a sleep with cold caches, every NumPy call costs it several microseconds (the array
forms wrap them).
"""

from __future__ import annotations

import math

import numpy as np

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_EPS = 1e-12


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` (apply ``b`` first, then ``a``)."""
    return np.array(multiply_wxyz(a, b))


def multiply_wxyz(a, b) -> tuple[float, float, float, float]:
    """:func:`multiply` on and to plain floats (the control tick's form; arrays accepted)."""
    # tolist(): unpacking numpy scalars one by one costs more than the arithmetic
    aw, ax, ay, az = a.tolist() if isinstance(a, np.ndarray) else a
    bw, bx, by, bz = b.tolist() if isinstance(b, np.ndarray) else b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    """``q*``: the inverse rotation of a unit quaternion."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion in the direction of ``q``; raises ValueError on a zero or non-finite q."""
    n = math.sqrt(float(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]))
    if not math.isfinite(n) or n < _EPS:
        raise ValueError(f"cannot normalise quaternion {q!r}")
    return np.asarray(q, dtype=float) / n


def normalize_wxyz(q) -> tuple[float, float, float, float]:
    """:func:`normalize` of one quaternion (array or 4-tuple) as plain floats, the same arithmetic."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < _EPS:
        raise ValueError(f"cannot normalise quaternion {(w, x, y, z)!r}")
    return w / n, x / n, y / n, z / n


def positive(q: np.ndarray) -> np.ndarray:
    """The same rotation with a non-negative scalar part (the short way round)."""
    return -q if q[0] < 0.0 else q


def as_floats(v) -> tuple[float, ...]:
    """A vector or quaternion (array or sequence of numbers) as a tuple of floats, the input of
    the ``*_wxyz`` / ``*_xyz`` forms; TypeError / ValueError for anything else (a string or
    bytes is not a vector)."""
    # map(float, ...) rather than a generator: the tick converts several vectors each time
    if type(v) is tuple:
        return tuple(map(float, v))
    if isinstance(v, np.ndarray):
        return tuple(map(float, v.tolist()))
    if isinstance(v, str | bytes | bytearray):
        raise TypeError(f"not a vector: {type(v).__name__}")
    return tuple(map(float, v))


def _cross(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> tuple[float, float, float]:
    # plain arithmetic: np.cross's per-call overhead dwarfs a 3-vector product
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q ⊗ v ⊗ q*`` for a 3-vector ``v`` (body → world for a body attitude ``q``)."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    v0, v1, v2 = v.tolist() if isinstance(v, np.ndarray) else v
    # t = 2 u × v ; v' = v + w t + u × t
    t0 = 2.0 * (y * v2 - z * v1)
    t1 = 2.0 * (z * v0 - x * v2)
    t2 = 2.0 * (x * v1 - y * v0)
    return np.array(
        [
            v0 + w * t0 + (y * t2 - z * t1),
            v1 + w * t1 + (z * t0 - x * t2),
            v2 + w * t2 + (x * t1 - y * t0),
        ]
    )


def body_z_wxyz(q) -> tuple[float, float, float]:
    """``rotate(q, e_z)`` on plain floats: the body z axis in the world (the third column of
    :func:`to_rotation_matrix`); ``q`` an array or 4-tuple."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    return 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)


def rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q* ⊗ v ⊗ q`` (world → body)."""
    return rotate(conjugate(q), v)


def to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """3×3 matrix R with ``R @ v == rotate(q, v)``."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def log(q: np.ndarray) -> np.ndarray:
    """Vector part of the logarithm of a unit quaternion: ``(θ/2) u`` for ``q = exp((θ/2) u)``.

    The rotation angle is θ = 2 |log q|. Returns shape (3,).
    """
    qw, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    w = min(1.0, max(-1.0, qw))
    v = np.array([x, y, z])
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        # atan2(s, w)/s -> 1/w near the identity; for q ≈ -1 (also the identity rotation) the
        # axis is undefined, so callers take :func:`positive` first and this returns ~0.
        return v / w if w > 0.5 else np.zeros(3)
    half_angle = math.atan2(s, w)
    return v * (half_angle / s)


def exp(v: np.ndarray) -> np.ndarray:
    """Unit quaternion ``exp(v) = [cos|v|, sin|v| v/|v|]`` for a 3-vector ``v`` (half-angle axis)."""
    a = math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))
    if a < 1e-12:
        return np.array([1.0, v[0], v[1], v[2]])
    s = math.sin(a) / a
    return np.array([math.cos(a), v[0] * s, v[1] * s, v[2] * s])


def exp_wxyz(v) -> tuple[float, float, float, float]:
    """:func:`exp` of one 3-vector (array or 3-tuple) as plain floats, the same arithmetic."""
    v0, v1, v2 = v.tolist() if isinstance(v, np.ndarray) else v
    a = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if a < 1e-12:
        return 1.0, v0, v1, v2
    s = math.sin(a) / a
    return math.cos(a), v0 * s, v1 * s, v2 * s


def from_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` about unit ``axis`` (right hand)."""
    axis = np.asarray(axis, dtype=float)
    n = float(np.linalg.norm(axis))
    if n < _EPS:
        return IDENTITY.copy()
    h = 0.5 * angle_rad
    return np.concatenate(([math.cos(h)], axis / n * math.sin(h)))


def from_yaw(yaw_rad: float) -> np.ndarray:
    """Rotation about +z by ``yaw_rad``: ``q_z = [cos(ψ/2), 0, 0, sin(ψ/2)]``."""
    return np.array(from_yaw_wxyz(yaw_rad))


def from_yaw_wxyz(yaw_rad: float) -> tuple[float, float, float, float]:
    """:func:`from_yaw` as plain floats."""
    h = 0.5 * yaw_rad
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Intrinsic Z-Y-X (yaw, then pitch, then roll): ``q = q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll)``.

    This is the aerospace convention used by MAVLink and both autopilots; applied in a given
    frame pair (ENU/FLU or NED/FRD) it gives that pair's Euler angles.
    """
    return np.array(from_euler_zyx_wxyz(roll_rad, pitch_rad, yaw_rad))


def from_euler_zyx_wxyz(
    roll_rad: float, pitch_rad: float, yaw_rad: float
) -> tuple[float, float, float, float]:
    """:func:`from_euler_zyx` as plain floats (the control tick's form)."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def to_euler_zyx(q: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`from_euler_zyx`: ``(roll_rad, pitch_rad, yaw_rad)``.

    Pitch is in [-π/2, π/2]; at gimbal lock the roll is folded into the yaw.
    """
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q
    sinp = 2.0 * (w * y - z * x)
    sinp = max(-1.0, min(1.0, sinp))
    pitch = math.asin(sinp)
    if abs(sinp) > 1.0 - 1e-10:
        roll = 0.0
        yaw = 2.0 * math.atan2(z, w) if sinp > 0 else -2.0 * math.atan2(z, w)
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        return roll, pitch, yaw
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest rotation taking unit vector ``a`` onto unit vector ``b`` (``rotate(q, a) == b``).

    ``q = [sqrt((1+c)/2), axis sqrt((1-c)/2)]`` with ``c = a·b`` and ``axis = a×b/|a×b|``: the
    paper's eq. (15) with its printing errors fixed
    (docs/paper.md#printing-errors-and-how-they-are-applied). For ``a == b`` the identity; for
    ``a == -b`` a half turn about an axis perpendicular to ``a``.
    """
    return np.array(shortest_arc_wxyz(a, b))


def shortest_arc_wxyz(a, b) -> tuple[float, float, float, float]:
    """:func:`shortest_arc` on and to plain floats (the control tick's form; arrays accepted)."""
    a0, a1, a2 = a.tolist() if isinstance(a, np.ndarray) else a
    b0, b1, b2 = b.tolist() if isinstance(b, np.ndarray) else b
    c = max(-1.0, min(1.0, a0 * b0 + a1 * b1 + a2 * b2))
    x, y, z = _cross(a0, a1, a2, b0, b1, b2)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        if c > 0.0:
            return (1.0, 0.0, 0.0, 0.0)
        # a == -b: about any axis perpendicular to a; a × e_x unless a is along x, then a × e_y
        px, py, pz = _cross(a0, a1, a2, 1.0, 0.0, 0.0)
        if math.sqrt(py * py + pz * pz) < 1e-6:
            px, py, pz = _cross(a0, a1, a2, 0.0, 1.0, 0.0)
        n = math.sqrt(px * px + py * py + pz * pz)
        return (0.0, px / n, py / n, pz / n)
    # the same quaternion as [sqrt((1+c)/2), axis sqrt((1-c)/2)], computed as the normalised
    # [1 + c, a × b]: sqrt(1 - c) loses half the digits for nearly parallel vectors. For nearly
    # opposite ones 1 + c cancels; |a + b|² / 2 is the same number (unit vectors) without that.
    if c < 0.0:
        u0, u1, u2 = a0 + b0, a1 + b1, a2 + b2
        w = 0.5 * (u0 * u0 + u1 * u1 + u2 * u2)
    else:
        w = 1.0 + c
    n = math.sqrt(w * w + s * s)
    return (w / n, x / n, y / n, z / n)


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle (rad, in [0, π]) of ``a* ⊗ b``."""
    # atan2 form: acos loses half the digits near the identity
    e = multiply(conjugate(a), b)
    return 2.0 * math.atan2(math.sqrt(float(e[1] ** 2 + e[2] ** 2 + e[3] ** 2)), abs(float(e[0])))


def is_finite_unit(q, tol: float = 1e-3) -> bool:
    """True when ``q`` has 4 finite components and unit norm within ``tol``."""
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        return False
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        return False
    return abs(float(np.dot(arr, arr)) - 1.0) < 2 * tol
