"""Quadrotor rigid-body dynamics, eq. (1), integrated with fixed-step RK4.

``p' = v``, ``v' = q ⊗ (F_th/m) ⊗ q* + g``, ``q' = ½ q ⊗ Ω``, ``Ω' = J⁻¹(τ − Ω × JΩ)``.
World ENU (z up), body FLU; thrust along +z body. Pure numpy, no I/O.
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


def _derivative(x, thrust_n: float, tau, af: Airframe) -> tuple:
    """d/dt of the 13-state tuple (p, v, q, Ω); plain floats because numpy's per-call overhead
    on 3-vectors dominates at 1 kHz."""
    _, _, _, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = x
    a = thrust_n / af.mass_kg
    # third column of R(q) times the specific thrust
    ax = a * 2.0 * (qx * qz + qw * qy)
    ay = a * 2.0 * (qy * qz - qw * qx)
    az = a * (1.0 - 2.0 * (qx * qx + qy * qy)) - af.gravity_m_s2
    jx, jy, jz = af._j
    # Ω' = J⁻¹(τ − Ω × JΩ)
    hx, hy, hz = jx * wx, jy * wy, jz * wz
    return (
        vx,
        vy,
        vz,
        ax,
        ay,
        az,
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx + qy * wz - qz * wy),
        0.5 * (qw * wy - qx * wz + qz * wx),
        0.5 * (qw * wz + qx * wy - qy * wx),
        (tau[0] - (wy * hz - wz * hy)) / jx,
        (tau[1] - (wz * hx - wx * hz)) / jy,
        (tau[2] - (wx * hy - wy * hx)) / jz,
    )


def saturate(thrust_n: float, torque_nm, af: Airframe) -> tuple[float, tuple[float, float, float]]:
    """Clip the actuator commands to what the airframe can produce (N, N m body FLU)."""
    t = min(max(float(thrust_n), 0.0), af.max_thrust_n)
    lim = af._tau_max
    tau = tuple(min(max(float(torque_nm[i]), -lim[i]), lim[i]) for i in range(3))
    return t, tau


def step(
    state: RigidBodyState,
    thrust_n: float,
    torque_nm: np.ndarray,
    dt_s: float,
    af: Airframe,
    ground_z_m: float = 0.0,
) -> StepInfo:
    """Advance ``state`` in place by ``dt_s`` with RK4; commands are saturated first.

    Ground contact: the vehicle cannot go below ``ground_z_m``. Touching down zeroes the
    velocity and body rates and levels nothing (a crash detector reads ``touchdown_speed_m_s``).
    While resting on the ground with less thrust than weight, it stays put.
    """
    thrust_n, tau = saturate(thrust_n, torque_nm, af)
    x = (*state.p_m.tolist(), *state.v_m_s.tolist(), *state.q.tolist(), *state.omega_rad_s.tolist())
    on_ground_before = x[2] <= ground_z_m + 1e-9
    h = dt_s
    k1 = _derivative(x, thrust_n, tau, af)
    k2 = _derivative(tuple(a + 0.5 * h * b for a, b in zip(x, k1, strict=True)), thrust_n, tau, af)
    k3 = _derivative(tuple(a + 0.5 * h * b for a, b in zip(x, k2, strict=True)), thrust_n, tau, af)
    k4 = _derivative(tuple(a + h * b for a, b in zip(x, k3, strict=True)), thrust_n, tau, af)
    h6 = h / 6.0
    y = [
        a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
    ]
    n = math.sqrt(y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9])
    for i in range(6, 10):
        y[i] /= n
    info = StepInfo()
    if y[2] <= ground_z_m:
        info.on_ground = True
        if not on_ground_before:
            info.touchdown = True
            info.touchdown_speed_m_s = max(0.0, -y[5])
        y[2] = ground_z_m
        # friction: resting contact holds the vehicle; only lift can move it off the floor
        y[3] = y[4] = y[5] = 0.0
        y[10] = y[11] = y[12] = 0.0
    state.p_m[:] = y[0:3]
    state.v_m_s[:] = y[3:6]
    state.q[:] = y[6:10]
    state.omega_rad_s[:] = y[10:13]
    return info
