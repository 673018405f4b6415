"""Airframe parameters of the simulated quadrotor, in one place, with units, and the presets.

Pure data (no I/O); read by the physics and the actuator model on the simulator's loop thread.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from flightd.control.position import STANDARD_GRAVITY_M_S2


@dataclass(frozen=True)
class Airframe:
    """Rigid-body and actuator properties.

    mass_kg: total mass. inertia_kg_m2: diagonal of J (FLU body axes). max_thrust_n: nominal
    collective thrust at full throttle (thrust 1.0). max_torque_nm: per-axis torque limits
    (x, y, z); for the motor model (:mod:`sim.actuators`) it is the torque with two motors at
    full thrust and the two opposite ones off.

    The paper's idealised vehicle (``inner_loop: paper``) uses only the fields above: thrust is
    linear in the 0..1 command and instant. The fields below describe the real vehicle that the
    autopilots' own inner loops fly through a mixer and four motors:

    motor_time_constant_s: first-order lag of each motor's thrust [s] (0 = instant).
    thrust_curve_fac: the motors' true thrust curve, ``thrust = f c² + (1 − f) c`` of the 0..1
    motor command ``c`` (PX4's THR_MDL_FAC / ArduPilot's MOT_THST_EXPO model).
    rotor_drag_n_s_m: (3,) linear rotor drag per body axis (FLU) [N per m/s of body velocity].
    thrust_scale: true thrust / nominal thrust at the start (a hover thrust that is not the
    configured one: true hover = nominal hover / thrust_scale).
    thrust_sag_per_min: fraction of thrust lost per minute with the motors running (battery sag).
    """

    mass_kg: float = 1.0
    inertia_kg_m2: np.ndarray = field(default_factory=lambda: np.array([0.01, 0.01, 0.02]))
    max_thrust_n: float = 20.0
    max_torque_nm: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.5, 0.3]))
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2
    motor_time_constant_s: float = 0.03
    thrust_curve_fac: float = 0.0
    rotor_drag_n_s_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_scale: float = 1.0
    thrust_sag_per_min: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "inertia_kg_m2", np.asarray(self.inertia_kg_m2, dtype=float))
        object.__setattr__(self, "max_torque_nm", np.asarray(self.max_torque_nm, dtype=float))
        object.__setattr__(self, "rotor_drag_n_s_m", np.asarray(self.rotor_drag_n_s_m, dtype=float))
        # plain-float copy of J for the integrator's scalar hot path
        object.__setattr__(self, "_j", tuple(float(v) for v in self.inertia_kg_m2))
        object.__setattr__(self, "_tau_max", tuple(float(v) for v in self.max_torque_nm))

    @property
    def hover_thrust_norm(self) -> float:
        """Nominal normalised thrust that holds hover: m g / max thrust."""
        return self.mass_kg * self.gravity_m_s2 / self.max_thrust_n

    @property
    def true_hover_thrust_norm(self) -> float:
        """Normalised (linearised) thrust command that really holds hover at the start."""
        return self.hover_thrust_norm / self.thrust_scale


DEFAULT_AIRFRAME = Airframe()

#: Airframe presets (``airframe.preset`` in SIM.yaml). "paper" is the vehicle the paper's
#: experiments and the daemon's gains assume; the others are plausible real quadrotors: a
#: 250 g micro-quad (3-inch class), a 1 kg quad (5-inch / 330 mm class) and a 2.5 kg quad
#: (550 mm class). Torque limits follow from arm length and per-motor thrust, yaw torque from
#: a rotor torque/thrust ratio of about 0.016 m; drag about 0.3 N/(m/s) per kg horizontally.
PRESETS: dict[str, Airframe] = {
    "paper": DEFAULT_AIRFRAME,
    "micro-250g": Airframe(
        mass_kg=0.25,
        inertia_kg_m2=np.array([3.0e-4, 3.0e-4, 5.5e-4]),
        max_thrust_n=8.0,
        max_torque_nm=np.array([0.18, 0.18, 0.03]),
        motor_time_constant_s=0.015,
        thrust_curve_fac=0.3,
        rotor_drag_n_s_m=np.array([0.075, 0.075, 0.0125]),
    ),
    "default-1kg": Airframe(
        mass_kg=1.0,
        inertia_kg_m2=np.array([0.01, 0.01, 0.02]),
        max_thrust_n=20.0,
        max_torque_nm=np.array([1.2, 1.2, 0.16]),
        motor_time_constant_s=0.03,
        thrust_curve_fac=0.3,
        rotor_drag_n_s_m=np.array([0.3, 0.3, 0.05]),
    ),
    "quad-2.5kg": Airframe(
        mass_kg=2.5,
        inertia_kg_m2=np.array([0.045, 0.045, 0.08]),
        max_thrust_n=50.0,
        max_torque_nm=np.array([4.9, 4.9, 0.4]),
        motor_time_constant_s=0.045,
        thrust_curve_fac=0.3,
        rotor_drag_n_s_m=np.array([0.75, 0.75, 0.125]),
    ),
}


def preset(name: str, **overrides) -> Airframe:
    """The preset ``name`` (a key of :data:`PRESETS`) with any fields replaced by ``overrides``."""
    if name not in PRESETS:
        raise ValueError(f"unknown airframe preset {name!r} (presets: {', '.join(PRESETS)})")
    return replace(PRESETS[name], **overrides) if overrides else PRESETS[name]
