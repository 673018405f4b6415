"""Quadrotor rigid-body dynamics, eq. (1), integrated with fixed-step RK4.

``p' = v``, ``v' = q ⊗ (F_th/m) ⊗ q* + g``, ``q' = ½ q ⊗ Ω``, ``Ω' = J⁻¹(τ − Ω × JΩ)``.
World ENU (z up), body FLU; thrust along +z body. Pure numpy, no I/O, on the caller's thread (the
simulator's loop thread, the lockstep simulators').
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightd.geometry import quaternion as quat
from sim.airframe import Airframe


@dataclass
class RigidBodyState:
    """p_m (3,) ENU, v_m_s (3,) ENU, q (4,) FLU→ENU, omega_rad_s (3,) body FLU."""

    p_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q: np.ndarray = field(default_factory=lambda: quat.IDENTITY.copy())
    omega_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> RigidBodyState:
        return RigidBodyState(self.p_m.copy(), self.v_m_s.copy(), self.q.copy(), self.omega_rad_s.copy())

    def as_vector(self) -> np.ndarray:
        return np.concatenate((self.p_m, self.v_m_s, self.q, self.omega_rad_s))

    @staticmethod
    def from_vector(x: np.ndarray) -> RigidBodyState:
        return RigidBodyState(x[0:3].copy(), x[3:6].copy(), x[6:10].copy(), x[10:13].copy())


@dataclass
class StepInfo:
    """What happened during one step: on_ground, and the vertical speed at touchdown (m/s, ≥ 0)."""

    on_ground: bool = False
    touchdown_speed_m_s: float = 0.0
    touchdown: bool = False


def rk4_inplace(
    s: list, thrust_n: float, tau, dt_s: float, af: Airframe, ground_z_m: float = 0.0, ext=(0.0, 0.0, 0.0)
) -> tuple[bool, bool, float]:
    """One RK4 step of eq. (1) on ``s`` (13 floats: p, v, q, Ω; a list, changed in place).

    Thrust [N] and torque [N m, body FLU] are saturated to the airframe first; ``ext`` is an
    external force [N, ENU] (gusts) acting through the step. Ground contact as :func:`step`.
    Returns ``(on_ground, touchdown, touchdown_speed_m_s)``. Plain floats, stages written out:
    this is the simulators' 500 Hz-1 kHz hot loop, where numpy's per-call overhead on 3-vectors
    would cost more than the arithmetic.
    """
    if isinstance(tau, np.ndarray):
        tau = tau.tolist()
    t = min(max(thrust_n, 0.0), af.max_thrust_n)
    mx, my, mz = af._tau_max
    tx = min(max(tau[0], -mx), mx)
    ty = min(max(tau[1], -my), my)
    tz = min(max(tau[2], -mz), mz)
    m = af.mass_kg
    a = t / m
    fx, fy, fz = ext[0] / m, ext[1] / m, ext[2] / m - af.gravity_m_s2
    jx, jy, jz = af._j

    ground = ground_z_m
    p0, p1, p2, v0, v1, v2, q0, q1, q2, q3, w0, w1, w2 = s
    before = p2 <= ground + 1e-9
    h = 0.5 * dt_s
    # Stages written out (no helper calls): this is the hot loop of small-n lockstep runs.
    # Stage derivatives: dv = a R(q) e3 + f, dq = 1/2 q ⊗ [0, Ω], dΩ = J⁻¹(τ - Ω × JΩ).
    jzy, jxz, jyx = jz - jy, jx - jz, jy - jx
    # k1 at (v, q, Ω)
    a1 = a * (2.0 * q0 * q2 + 2.0 * q1 * q3) + fx
    a2 = a * (2.0 * q2 * q3 - 2.0 * q0 * q1) + fy
    a3 = a * (1.0 - 2.0 * (q1 * q1 + q2 * q2)) + fz
    g0 = 0.5 * (-q1 * w0 - q2 * w1 - q3 * w2)
    g1 = 0.5 * (q0 * w0 + q2 * w2 - q3 * w1)
    g2 = 0.5 * (q0 * w1 - q1 * w2 + q3 * w0)
    g3 = 0.5 * (q0 * w2 + q1 * w1 - q2 * w0)
    o0 = (tx - jzy * w1 * w2) / jx
    o1 = (ty - jxz * w2 * w0) / jy
    o2 = (tz - jyx * w0 * w1) / jz
    # k2 at x + h k1
    b0, b1, b2 = v0 + h * a1, v1 + h * a2, v2 + h * a3
    r0, r1, r2, r3 = q0 + h * g0, q1 + h * g1, q2 + h * g2, q3 + h * g3
    u0, u1, u2 = w0 + h * o0, w1 + h * o1, w2 + h * o2
    c1 = a * (2.0 * r0 * r2 + 2.0 * r1 * r3) + fx
    c2 = a * (2.0 * r2 * r3 - 2.0 * r0 * r1) + fy
    c3 = a * (1.0 - 2.0 * (r1 * r1 + r2 * r2)) + fz
    h0 = 0.5 * (-r1 * u0 - r2 * u1 - r3 * u2)
    h1 = 0.5 * (r0 * u0 + r2 * u2 - r3 * u1)
    h2 = 0.5 * (r0 * u1 - r1 * u2 + r3 * u0)
    h3 = 0.5 * (r0 * u2 + r1 * u1 - r2 * u0)
    m0 = (tx - jzy * u1 * u2) / jx
    m1 = (ty - jxz * u2 * u0) / jy
    m2 = (tz - jyx * u0 * u1) / jz
    # k3 at x + h k2
    d0, d1, d2 = v0 + h * c1, v1 + h * c2, v2 + h * c3
    r0, r1, r2, r3 = q0 + h * h0, q1 + h * h1, q2 + h * h2, q3 + h * h3
    u0, u1, u2 = w0 + h * m0, w1 + h * m1, w2 + h * m2
    e1 = a * (2.0 * r0 * r2 + 2.0 * r1 * r3) + fx
    e2 = a * (2.0 * r2 * r3 - 2.0 * r0 * r1) + fy
    e3 = a * (1.0 - 2.0 * (r1 * r1 + r2 * r2)) + fz
    i0 = 0.5 * (-r1 * u0 - r2 * u1 - r3 * u2)
    i1 = 0.5 * (r0 * u0 + r2 * u2 - r3 * u1)
    i2 = 0.5 * (r0 * u1 - r1 * u2 + r3 * u0)
    i3 = 0.5 * (r0 * u2 + r1 * u1 - r2 * u0)
    n0 = (tx - jzy * u1 * u2) / jx
    n1 = (ty - jxz * u2 * u0) / jy
    n2 = (tz - jyx * u0 * u1) / jz
    # k4 at x + dt k3
    f0, f1, f2 = v0 + dt_s * e1, v1 + dt_s * e2, v2 + dt_s * e3
    r0, r1, r2, r3 = q0 + dt_s * i0, q1 + dt_s * i1, q2 + dt_s * i2, q3 + dt_s * i3
    u0, u1, u2 = w0 + dt_s * n0, w1 + dt_s * n1, w2 + dt_s * n2
    k1x = a * (2.0 * r0 * r2 + 2.0 * r1 * r3) + fx
    k1y = a * (2.0 * r2 * r3 - 2.0 * r0 * r1) + fy
    k1z = a * (1.0 - 2.0 * (r1 * r1 + r2 * r2)) + fz
    l0 = 0.5 * (-r1 * u0 - r2 * u1 - r3 * u2)
    l1 = 0.5 * (r0 * u0 + r2 * u2 - r3 * u1)
    l2 = 0.5 * (r0 * u1 - r1 * u2 + r3 * u0)
    l3 = 0.5 * (r0 * u2 + r1 * u1 - r2 * u0)
    z0 = (tx - jzy * u1 * u2) / jx
    z1 = (ty - jxz * u2 * u0) / jy
    z2 = (tz - jyx * u0 * u1) / jz
    c = dt_s / 6.0
    p0 += c * (v0 + 2.0 * b0 + 2.0 * d0 + f0)
    p1 += c * (v1 + 2.0 * b1 + 2.0 * d1 + f1)
    p2 += c * (v2 + 2.0 * b2 + 2.0 * d2 + f2)
    v0 += c * (a1 + 2.0 * c1 + 2.0 * e1 + k1x)
    v1 += c * (a2 + 2.0 * c2 + 2.0 * e2 + k1y)
    v2 += c * (a3 + 2.0 * c3 + 2.0 * e3 + k1z)
    q0 += c * (g0 + 2.0 * h0 + 2.0 * i0 + l0)
    q1 += c * (g1 + 2.0 * h1 + 2.0 * i1 + l1)
    q2 += c * (g2 + 2.0 * h2 + 2.0 * i2 + l2)
    q3 += c * (g3 + 2.0 * h3 + 2.0 * i3 + l3)
    w0 += c * (o0 + 2.0 * m0 + 2.0 * n0 + z0)
    w1 += c * (o1 + 2.0 * m1 + 2.0 * n1 + z1)
    w2 += c * (o2 + 2.0 * m2 + 2.0 * n2 + z2)
    qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    s[:] = (p0, p1, p2, v0, v1, v2, q0 / qn, q1 / qn, q2 / qn, q3 / qn, w0, w1, w2)
    if s[2] > ground:
        return False, False, 0.0
    speed = 0.0
    if not before:
        speed = max(0.0, -s[5])
    s[2] = ground
    s[3] = s[4] = s[5] = 0.0
    s[10] = s[11] = s[12] = 0.0
    return True, not before, speed


def step(
    state: RigidBodyState,
    thrust_n: float,
    torque_nm: np.ndarray,
    dt_s: float,
    af: Airframe,
    ground_z_m: float = 0.0,
) -> StepInfo:
    """Advance ``state`` in place by ``dt_s`` with RK4 (:func:`rk4_inplace`); commands are
    saturated to the airframe first.

    Ground contact: the vehicle cannot go below ``ground_z_m``. Touching down zeroes the
    velocity and body rates and levels nothing (a crash detector reads ``touchdown_speed_m_s``).
    While resting on the ground with less thrust than weight, it stays put.
    """
    y = [*state.p_m.tolist(), *state.v_m_s.tolist(), *state.q.tolist(), *state.omega_rad_s.tolist()]
    on_ground, touchdown, speed = rk4_inplace(y, float(thrust_n), torque_nm, dt_s, af, ground_z_m)
    info = StepInfo(on_ground=on_ground, touchdown_speed_m_s=speed, touchdown=touchdown)
    state.p_m[:] = y[0:3]
    state.v_m_s[:] = y[3:6]
    state.q[:] = y[6:10]
    state.omega_rad_s[:] = y[10:13]
    return info
