"""Bounded translational control (eq. 5) and the attitude reference it implies (eqs. 13–15).

Pure math, no I/O, on the caller's thread: the daemon's control thread once per tick (through
:mod:`flightd.vehicle.control_step`), the simulator's loop thread for its paper inner loop. World
frame ENU, z up; gravity ``[0, 0, -g]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightd.control.bounded import sigma_cyl_xyz
from flightd.errors import GainConditionError
from flightd.geometry import quaternion as quat

STANDARD_GRAVITY_M_S2 = 9.80665
_Z_T = (0.0, 0.0, 1.0)


def _vec3(v) -> np.ndarray:
    arr = np.asarray(v, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,):
        raise ValueError(f"expected a scalar or 3 values, got {v!r}")
    return arr


@dataclass(frozen=True)
class PositionGains:
    """Gains and bounds of eq. (5).

    ``k_t``, ``k_a``, ``k_b``: diagonals of K_t [1/s], K_a [1/s], K_b [1/s] (x, y, z).
    ``a_xy``, ``a_z``: bounds of σ_a [m/s² / k_t]: the commanded acceleration (gravity aside) is at
    most ``k_t a_xy`` horizontally and ``k_t a_z`` vertically.
    ``b_xy``, ``b_z``: bounds of σ_b [m/s].
    """

    k_t: np.ndarray = field(default_factory=lambda: np.array([1.0, 1.0, 1.0]))
    k_a: np.ndarray = field(default_factory=lambda: np.array([2.0, 2.0, 2.0]))
    k_b: np.ndarray = field(default_factory=lambda: np.array([1.0, 1.0, 1.0]))
    a_xy: float = 3.0
    a_z: float = 4.0
    b_xy: float = 1.0
    b_z: float = 1.0

    def __post_init__(self):
        for name in ("k_t", "k_a", "k_b"):
            object.__setattr__(self, name, _vec3(getattr(self, name)))

    @property
    def cruise_speed_xy_m_s(self) -> float:
        """Speed relative to the reference at which the far-field loop settles: k_b b_xy / k_a."""
        return float(min(self.k_b[0], self.k_b[1]) * self.b_xy / max(self.k_a[0], self.k_a[1]))


def position_gain_violations(
    gains: PositionGains,
    *,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
    mass_kg: float | None = None,
    max_thrust_n: float | None = None,
    max_tilt_deg: float | None = None,
) -> list[str]:
    """Every violated condition of eq. (5), one sentence each (empty when all hold).

    The paper's Lyapunov conditions (a > 2 k_b b), all gains positive, and what a real vehicle
    needs: thrust never reverses (k_tz a_z < g), worst-case tilt below ``max_tilt_deg`` and
    worst-case thrust below ``max_thrust_n``.
    """
    g = gains
    out: list[str] = []
    for name in ("k_t", "k_a", "k_b"):
        v = getattr(g, name)
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            out.append(f"{name} must be positive and finite in x, y, z (got {v.tolist()})")
    for name in ("a_xy", "a_z", "b_xy", "b_z"):
        v = getattr(g, name)
        if not math.isfinite(v) or v <= 0:
            out.append(f"{name} must be positive and finite (got {v})")
    if out:
        return out
    for i, axis in ((0, "x"), (1, "y")):
        if not g.a_xy > 2 * g.k_b[i] * g.b_xy:
            out.append(
                f"Lyapunov condition a_xy > 2 k_b{axis} b_xy violated: "
                f"{g.a_xy:g} <= 2*{g.k_b[i]:g}*{g.b_xy:g} = {2 * g.k_b[i] * g.b_xy:g}"
            )
    if not g.a_z > 2 * g.k_b[2] * g.b_z:
        out.append(
            f"Lyapunov condition a_z > 2 k_bz b_z violated: "
            f"{g.a_z:g} <= 2*{g.k_b[2]:g}*{g.b_z:g} = {2 * g.k_b[2] * g.b_z:g}"
        )
    down = g.k_t[2] * g.a_z
    if not down < gravity_m_s2:
        out.append(
            f"thrust could reverse: k_tz a_z = {g.k_t[2]:g}*{g.a_z:g} = {down:g} m/s^2 must be "
            f"below g = {gravity_m_s2:g} m/s^2"
        )
        return out
    horiz = max(g.k_t[0], g.k_t[1]) * g.a_xy
    if max_tilt_deg is not None:
        tilt = math.degrees(math.atan2(horiz, gravity_m_s2 - down))
        if not tilt < max_tilt_deg:
            out.append(
                f"worst-case tilt atan(k_tx a_xy / (g - k_tz a_z)) = {tilt:.1f} deg "
                f"exceeds max tilt {max_tilt_deg:g} deg"
            )
    if max_thrust_n is not None and mass_kg is not None:
        thrust = mass_kg * math.hypot(horiz, gravity_m_s2 + g.k_t[2] * g.a_z)
        if not thrust < max_thrust_n:
            out.append(
                f"worst-case thrust m sqrt((k_tx a_xy)^2 + (g + k_tz a_z)^2) = {thrust:.2f} N "
                f"exceeds the airframe's max thrust {max_thrust_n:g} N"
            )
    return out


def position_gain_warnings(gains: PositionGains) -> list[str]:
    """Conditions that are allowed but worth saying (the horizontal bound is not a circle)."""
    if gains.k_t[0] != gains.k_t[1]:
        return [
            f"k_tx ({gains.k_t[0]:g}) != k_ty ({gains.k_t[1]:g}): the horizontal force bound is an "
            "ellipse, not the paper's circle"
        ]
    return []


class PositionController:
    """Eq. (5): ``F_u = -m K_t σ_a(K_a ė + K_b σ_b(K_t K_a e + ė)) - m g``.

    ``e = p - p_d``, ``ė = v - v_d``; all ENU, metres and m/s. Output ``F_u`` in newtons, ENU.
    Construct with gains already validated; the constructor validates again and raises
    :class:`GainConditionError` on any violation.
    """

    def __init__(
        self,
        gains: PositionGains,
        mass_kg: float,
        *,
        gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
        max_thrust_n: float | None = None,
        max_tilt_deg: float | None = None,
    ):
        bad = position_gain_violations(
            gains,
            gravity_m_s2=gravity_m_s2,
            mass_kg=mass_kg,
            max_thrust_n=max_thrust_n,
            max_tilt_deg=max_tilt_deg,
        )
        if not (math.isfinite(mass_kg) and mass_kg > 0):
            bad.append(f"mass_kg must be positive (got {mass_kg})")
        if bad:
            raise GainConditionError("position controller gains", bad)
        self.gains = gains
        self.mass_kg = float(mass_kg)
        self.gravity_m_s2 = float(gravity_m_s2)
        self._ktka = gains.k_t * gains.k_a
        # K_t K_a, K_a, K_b, K_t as float triples for force_xyz
        self._gains_t = tuple(
            tuple(np.asarray(k, dtype=float).tolist()) for k in (self._ktka, gains.k_a, gains.k_b, gains.k_t)
        )

    def force(self, p_m, v_m_s, p_d_m, v_d_m_s) -> np.ndarray:
        """Bounded control force F_u [N], ENU, shape (3,).

        The output lies in the cylinder ``|F_xy| <= m k_t a_xy`` (k_tx = k_ty) and
        ``|F_z - m g| <= m k_tz a_z`` for any finite input, however large (an overflow inside
        saturates in its direction). A non-finite input may give NaN, never a number that looks
        valid; the daemon refuses non-finite mocap and setpoints.
        """
        return np.array(self.force_xyz(p_m, v_m_s, p_d_m, v_d_m_s))

    def force_xyz(self, p_m, v_m_s, p_d_m, v_d_m_s) -> tuple[float, float, float]:
        """:meth:`force` on plain floats: 3-tuples (or arrays) in, ``(F_x, F_y, F_z)`` out.
        The control tick's form (no NumPy call)."""
        px, py, pz = p_m.tolist() if isinstance(p_m, np.ndarray) else p_m
        vx, vy, vz = v_m_s.tolist() if isinstance(v_m_s, np.ndarray) else v_m_s
        dx, dy, dz = p_d_m.tolist() if isinstance(p_d_m, np.ndarray) else p_d_m
        ux, uy, uz = v_d_m_s.tolist() if isinstance(v_d_m_s, np.ndarray) else v_d_m_s
        (c0, c1, c2), (a0, a1, a2), (b0, b1, b2), (t0, t1, t2) = self._gains_t
        g = self.gains
        ex, ey, ez = px - dx, py - dy, pz - dz
        fx, fy, fz = vx - ux, vy - uy, vz - uz
        wx, wy, wz = c0 * ex + fx, c1 * ey + fy, c2 * ez + fz
        if wx != wx or wy != wy or wz != wz:
            # huge finite input: the two terms overflowed with opposite signs (inf - inf)
            wx, wy, wz = (
                _overflow_safe_sum(c, p, d, v, u)
                for c, p, d, v, u in ((c0, px, dx, vx, ux), (c1, py, dy, vy, uy), (c2, pz, dz, vz, uz))
            )
        ix, iy, iz = sigma_cyl_xyz(wx, wy, wz, g.b_xy, g.b_z)
        ox, oy, oz = sigma_cyl_xyz(a0 * fx + b0 * ix, a1 * fy + b1 * iy, a2 * fz + b2 * iz, g.a_xy, g.a_z)
        m = self.mass_kg
        return (-m * t0 * ox, -m * t1 * oy, m * self.gravity_m_s2 - m * t2 * oz)

    def force_bounds_n(self) -> tuple[float, float]:
        """(max horizontal |F_xy|, max |F_z - m g|) in newtons."""
        g = self.gains
        return (
            self.mass_kg * float(max(g.k_t[0], g.k_t[1])) * g.a_xy,
            self.mass_kg * float(g.k_t[2]) * g.a_z,
        )


def _overflow_safe_sum(c: float, p: float, d: float, v: float, u: float) -> float:
    """``c (p - d) + (v - u)`` without NaN for finite inputs: on a quarter scale the differences
    cannot overflow, so the sum is finite or ±inf and keeps the sign of the exact value
    (barring rounding when the two terms nearly cancel). NaN only for non-finite input."""
    return 4.0 * (c * (0.25 * p - 0.25 * d) + (0.25 * v - 0.25 * u))


def thrust_attitude_reference(force_n: np.ndarray) -> np.ndarray:
    """q_t (eq. 15, errata fixed): the shortest rotation taking body z (n_z) onto n_u = F_u/|F_u|.

    Identity when F_u is vertical or zero.
    """
    return np.array(thrust_attitude_reference_wxyz(force_n))


def thrust_attitude_reference_wxyz(force_n) -> tuple[float, float, float, float]:
    """:func:`thrust_attitude_reference` on plain floats (3-tuple or array in)."""
    fx, fy, fz = force_n.tolist() if isinstance(force_n, np.ndarray) else force_n
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if not n > 1e-9:
        return (1.0, 0.0, 0.0, 0.0)
    return quat.shortest_arc_wxyz(_Z_T, (fx / n, fy / n, fz / n))


def attitude_reference(force_n: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Desired attitude ``q_d = q_t ⊗ q_z(ψ_d)`` (ENU/FLU), ``[w, x, y, z]``."""
    return np.array(attitude_reference_wxyz(force_n, yaw_rad))


def attitude_reference_wxyz(force_n, yaw_rad: float) -> tuple[float, float, float, float]:
    """:func:`attitude_reference` on plain floats (the control tick's form)."""
    return quat.multiply_wxyz(thrust_attitude_reference_wxyz(force_n), quat.from_yaw_wxyz(yaw_rad))


def thrust_norm(
    force_n: np.ndarray,
    mass_kg: float,
    hover_thrust_norm: float,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> float:
    """Collective thrust |F_u| as a 0..1 autopilot thrust: ``|a| T_hover / g`` (PX4 convention).

    ``hover_thrust_norm`` is the normalised thrust that holds the vehicle in hover. ``force_n``:
    array or 3-tuple, N.
    """
    fx, fy, fz = force_n.tolist() if isinstance(force_n, np.ndarray) else force_n
    a = math.sqrt(fx * fx + fy * fy + fz * fz) / mass_kg
    t = a * hover_thrust_norm / gravity_m_s2
    return min(1.0, max(0.0, t))


def target_yaw_rad(own_xy_m, target_xy_m, fallback_rad: float = 0.0) -> float:
    """Heading that points body x at the target (eqs. 26–27 via atan2), ENU yaw in rad.

    Returns ``fallback_rad`` when the target is within 1 cm horizontally (bearing undefined).
    """
    dx = float(target_xy_m[0]) - float(own_xy_m[0])
    dy = float(target_xy_m[1]) - float(own_xy_m[1])
    if math.hypot(dx, dy) < 1e-2:
        return fallback_rad
    return math.atan2(dy, dx)
