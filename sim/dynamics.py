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


def _derivative(x: np.ndarray, thrust_n: float, torque_nm: np.ndarray, af: Airframe) -> np.ndarray:
    q = x[6:10]
    w = x[10:13]
    acc = quat.rotate(q, np.array([0.0, 0.0, thrust_n / af.mass_kg]))
    acc[2] -= af.gravity_m_s2
    qdot = 0.5 * quat.multiply(q, np.array([0.0, w[0], w[1], w[2]]))
    j = af.inertia_kg_m2
    wdot = (torque_nm - np.cross(w, j * w)) / j
    out = np.empty(13)
    out[0:3] = x[3:6]
    out[3:6] = acc
    out[6:10] = qdot
    out[10:13] = wdot
    return out


def saturate(thrust_n: float, torque_nm, af: Airframe) -> tuple[float, np.ndarray]:
    """Clip the actuator commands to what the airframe can produce."""
    t = min(max(float(thrust_n), 0.0), af.max_thrust_n)
    tau = np.clip(np.asarray(torque_nm, dtype=float), -af.max_torque_nm, af.max_torque_nm)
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
    thrust_n, torque_nm = saturate(thrust_n, torque_nm, af)
    x = state.as_vector()
    on_ground_before = x[2] <= ground_z_m + 1e-9
    k1 = _derivative(x, thrust_n, torque_nm, af)
    k2 = _derivative(x + 0.5 * dt_s * k1, thrust_n, torque_nm, af)
    k3 = _derivative(x + 0.5 * dt_s * k2, thrust_n, torque_nm, af)
    k4 = _derivative(x + dt_s * k3, thrust_n, torque_nm, af)
    x = x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    n = math.sqrt(float(x[6] ** 2 + x[7] ** 2 + x[8] ** 2 + x[9] ** 2))
    x[6:10] /= n
    info = StepInfo()
    if x[2] <= ground_z_m:
        info.on_ground = True
        if not on_ground_before:
            info.touchdown = True
            info.touchdown_speed_m_s = max(0.0, -float(x[5]))
        x[2] = ground_z_m
        # friction: resting contact holds the vehicle; only lift can move it off the floor
        x[3:6] = 0.0
        x[10:13] = 0.0
    state.p_m[:] = x[0:3]
    state.v_m_s[:] = x[3:6]
    state.q[:] = x[6:10]
    state.omega_rad_s[:] = x[10:13]
    return info
