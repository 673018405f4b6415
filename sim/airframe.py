"""Airframe parameters of the simulated quadrotor, in one place, with units."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flightd.control.position import STANDARD_GRAVITY_M_S2


@dataclass(frozen=True)
class Airframe:
    """Rigid-body and actuator limits.

    mass_kg: total mass. inertia_kg_m2: diagonal of J (FLU body axes). max_thrust_n: collective
    thrust at full throttle (thrust 1.0). max_torque_nm: per-axis torque limits (x, y, z).
    Thrust is linear in the 0..1 command (PX4's attitude-offboard convention, no hover scaling).
    """

    mass_kg: float = 1.0
    inertia_kg_m2: np.ndarray = field(default_factory=lambda: np.array([0.01, 0.01, 0.02]))
    max_thrust_n: float = 20.0
    max_torque_nm: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.5, 0.3]))
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2

    def __post_init__(self):
        object.__setattr__(self, "inertia_kg_m2", np.asarray(self.inertia_kg_m2, dtype=float))
        object.__setattr__(self, "max_torque_nm", np.asarray(self.max_torque_nm, dtype=float))
        # plain-float copy of J for the integrator's scalar hot path
        object.__setattr__(self, "_j", tuple(float(v) for v in self.inertia_kg_m2))
        object.__setattr__(self, "_tau_max", tuple(float(v) for v in self.max_torque_nm))

    @property
    def hover_thrust_norm(self) -> float:
        """Normalised thrust that holds hover: m g / max thrust."""
        return self.mass_kg * self.gravity_m_s2 / self.max_thrust_n


DEFAULT_AIRFRAME = Airframe()
