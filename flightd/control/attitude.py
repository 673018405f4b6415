"""Bounded quaternion attitude control (eq. 16). The simulator's autopilot inner loop.

``τ = Ω × JΩ - J K_r σ_c(K_c Ω + K_d σ_d(Ω + K_r K_c ϑ_e))`` with ``ϑ_e = 2 ln(q_e)`` and
``q_e = q_d* ⊗ q = q_z* ⊗ q_t* ⊗ q`` (the proof's form; eq. 16 as printed drops a conjugate).
The paper's ``2 q* ⊗ q'`` is the body rate Ω, so its ``2 K_c q*⊗q'`` is ``K_c Ω`` here; the
factor 2 of ``2 K_r K_c ln(q_e)`` is kept inside ϑ_e. Unsaturated this is the second-order loop
``s² + k_r(k_c + k_d) s + k_r² k_c k_d`` per axis.

Body frame FLU; Ω in rad/s; τ in N m; J in kg m² (diagonal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightd.control.bounded import sigma_cyl_xyz
from flightd.control.position import _vec3
from flightd.errors import GainConditionError
from flightd.geometry import quaternion as quat


@dataclass(frozen=True)
class AttitudeGains:
    """Gains and bounds of eq. (16): K_r, K_c, K_d diagonals [1/s]; σ_c bounds (c_xy, c_z) in
    rad/s² / k_r; σ_d bounds (d_xy, d_z) in rad/s."""

    k_r: np.ndarray = field(default_factory=lambda: np.array([10.0, 10.0, 10.0]))
    k_c: np.ndarray = field(default_factory=lambda: np.array([2.0, 2.0, 2.0]))
    k_d: np.ndarray = field(default_factory=lambda: np.array([1.0, 1.0, 1.0]))
    c_xy: float = 3.0
    c_z: float = 3.0
    d_xy: float = 1.0
    d_z: float = 1.0

    def __post_init__(self):
        for name in ("k_r", "k_c", "k_d"):
            object.__setattr__(self, name, _vec3(getattr(self, name)))


def attitude_gain_violations(gains: AttitudeGains) -> list[str]:
    """Every violated condition of eq. (16): positivity and c > 2 k_d d per axis."""
    g = gains
    out: list[str] = []
    for name in ("k_r", "k_c", "k_d"):
        v = getattr(g, name)
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            out.append(f"{name} must be positive and finite in x, y, z (got {v.tolist()})")
    for name in ("c_xy", "c_z", "d_xy", "d_z"):
        v = getattr(g, name)
        if not math.isfinite(v) or v <= 0:
            out.append(f"{name} must be positive and finite (got {v})")
    if out:
        return out
    for i, axis in ((0, "x"), (1, "y")):
        if not g.c_xy > 2 * g.k_d[i] * g.d_xy:
            out.append(
                f"Lyapunov condition c_xy > 2 k_d{axis} d_xy violated: "
                f"{g.c_xy:g} <= 2*{g.k_d[i]:g}*{g.d_xy:g} = {2 * g.k_d[i] * g.d_xy:g}"
            )
    if not g.c_z > 2 * g.k_d[2] * g.d_z:
        out.append(
            f"Lyapunov condition c_z > 2 k_dz d_z violated: "
            f"{g.c_z:g} <= 2*{g.k_d[2]:g}*{g.d_z:g} = {2 * g.k_d[2] * g.d_z:g}"
        )
    return out


class AttitudeController:
    """Eq. (16). ``inertia_kg_m2``: diagonal of J, shape (3,)."""

    def __init__(self, gains: AttitudeGains, inertia_kg_m2):
        bad = attitude_gain_violations(gains)
        j = _vec3(inertia_kg_m2)
        if not np.all(np.isfinite(j)) or np.any(j <= 0):
            bad.append(f"inertia must be positive (got {j.tolist()})")
        if bad:
            raise GainConditionError("attitude controller gains", bad)
        self.gains = gains
        self.inertia_kg_m2 = j
        # plain-float copies: torque_floats runs at the physics rate
        self._krkc = tuple((gains.k_r * gains.k_c).tolist())
        self._kc = tuple(gains.k_c.tolist())
        self._kd = tuple(gains.k_d.tolist())
        self._jkr = tuple((j * gains.k_r).tolist())
        self._j = tuple(j.tolist())

    @staticmethod
    def attitude_error(q: np.ndarray, q_d: np.ndarray) -> np.ndarray:
        """ϑ_e = 2 ln(q_d* ⊗ q) [rad], body frame, taken the short way round."""
        q_e = quat.positive(quat.multiply(quat.conjugate(q_d), q))
        return 2.0 * quat.log(q_e)

    def torque(self, q: np.ndarray, omega_rad_s: np.ndarray, q_d: np.ndarray) -> np.ndarray:
        """Control torque τ [N m], body FLU, shape (3,)."""
        return np.array(
            self.torque_floats(
                np.asarray(q, dtype=float).tolist(),
                np.asarray(omega_rad_s, dtype=float).tolist(),
                np.asarray(q_d, dtype=float).tolist(),
            )
        )

    def torque_floats(self, q, w, q_d) -> tuple[float, float, float]:
        """:meth:`torque` on plain floats: q, q_d 4 values [w, x, y, z], Ω 3 values → τ (3 floats).

        The same arithmetic as :meth:`attitude_error` and eq. 16 written out, because the
        simulators call it 500-1000 times a second per vehicle.
        """
        a0, a1, a2, a3 = q_d
        q0, q1, q2, q3 = q
        # q_e = q_d* ⊗ q, short way round
        e0 = a0 * q0 + a1 * q1 + a2 * q2 + a3 * q3
        e1 = a0 * q1 - a1 * q0 - a2 * q3 + a3 * q2
        e2 = a0 * q2 + a1 * q3 - a2 * q0 - a3 * q1
        e3 = a0 * q3 - a1 * q2 + a2 * q1 - a3 * q0
        if e0 < 0.0:
            e0, e1, e2, e3 = -e0, -e1, -e2, -e3
        ww = min(1.0, max(-1.0, e0))
        s = math.sqrt(e1 * e1 + e2 * e2 + e3 * e3)
        # ϑ_e = 2 ln(q_e) = ratio * vec(q_e)
        if s < 1e-12:
            ratio = 2.0 / ww if ww > 0.5 else 0.0
        else:
            ratio = 2.0 * math.atan2(s, ww) / s
        wx, wy, wz = w
        g = self.gains
        k0, k1, k2 = self._krkc
        ix, iy, iz = sigma_cyl_xyz(
            wx + k0 * e1 * ratio, wy + k1 * e2 * ratio, wz + k2 * e3 * ratio, g.d_xy, g.d_z
        )
        c0, c1, c2 = self._kc
        d0, d1, d2 = self._kd
        ox, oy, oz = sigma_cyl_xyz(c0 * wx + d0 * ix, c1 * wy + d1 * iy, c2 * wz + d2 * iz, g.c_xy, g.c_z)
        jx, jy, jz = self._j
        r0, r1, r2 = self._jkr
        # Ω × JΩ − J K_r σ_c(...)
        return (
            wy * jz * wz - wz * jy * wy - r0 * ox,
            wz * jx * wx - wx * jz * wz - r1 * oy,
            wx * jy * wy - wy * jx * wx - r2 * oz,
        )

    def torque_bound_nm(self) -> np.ndarray:
        """Largest |J K_r σ_c| per axis [N m] (the gyroscopic term aside)."""
        g = self.gains
        return self.inertia_kg_m2 * g.k_r * np.array([g.c_xy, g.c_xy, g.c_z])


def _split_tilt_yaw(q: np.ndarray) -> tuple[np.ndarray, float]:
    """``q = q_t ⊗ q_z(ψ)``: the tilt (shortest arc of body z) and the heading ψ [rad] about it."""
    q_t = quat.shortest_arc(np.array([0.0, 0.0, 1.0]), quat.rotate(q, np.array([0.0, 0.0, 1.0])))
    q_z = quat.multiply(quat.conjugate(q_t), q)
    return q_t, 2.0 * math.atan2(float(q_z[3]), float(q_z[0]))


def limit_yaw_error(q_d: np.ndarray, q: np.ndarray, max_yaw_error_rad: float) -> np.ndarray:
    """Tilt before yaw: ``q_d`` with its heading brought within ``max_yaw_error_rad`` of ``q``'s.

    Eq. 16 tracks the whole quaternion error; with a large yaw error the tilt is carried round
    with the yaw and the thrust points the wrong way for a while. PX4 and ArduPilot prioritise
    tilt over yaw; the simulator's autopilot does the same with this before eq. 16. The thrust
    direction of ``q_d`` is unchanged. Both decompositions are ``q_t ⊗ q_z`` (eq. 15's form).
    """
    q_t, yaw_d = _split_tilt_yaw(q_d)
    _, yaw = _split_tilt_yaw(q)
    err = (yaw_d - yaw + math.pi) % (2.0 * math.pi) - math.pi
    if abs(err) <= max_yaw_error_rad:
        return q_d
    return quat.multiply(q_t, quat.from_yaw(yaw + math.copysign(max_yaw_error_rad, err)))
