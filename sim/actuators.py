"""Mixer and motors of a quadrotor in X configuration, for the autopilots' own inner loops.

Runs on the simulator's loop thread at the physics rate, plain floats (FLU body, SI units).

The mixer turns a collective thrust (0..1, linearised thrust) and normalised body torques
(−1..1, FLU) into four motor commands, as the autopilot's control allocation does:
``f_i = t + k_r s_x,i u_x + k_p s_y,i u_y + k_y s_z,i u_z`` with the flavour's normalisation
(PX4's allocator: roll/pitch factors 1/√2 and yaw 1 for a symmetric X; ArduPilot's motor matrix:
0.5 on every axis). Desaturation as PX4 does it with air-mode off: collective thrust is only
ever reduced to fit the top, roll and pitch are then scaled down to fit, yaw is mixed last and
cut to what fits. Each axis whose request was cut is reported saturated (for the rate loops'
anti-windup). Then the autopilot's thrust-curve inverse (THR_MDL_FAC / MOT_THST_EXPO) maps
each linear thrust to a 0..1 motor command.

The motors are the truth: the airframe's own thrust curve, thrust scale and battery sag give
each motor's thrust target, which the motor reaches with a first-order lag. Collective thrust
and body torques follow from the four thrusts: ``T = T_max/4 Σ g_i``,
``τ = τ_max ⊙ Σ s_i g_i / 2`` (two motors full and two off give ``τ_max``).
"""

from __future__ import annotations

import math

from sim.airframe import Airframe

# motor order front-right, rear-left, front-left, rear-right (PX4's quad-X numbering);
# torque signs in FLU: roll = sign(y), pitch = −sign(x), yaw = the rotor's reaction torque
_SX = (-1.0, 1.0, 1.0, -1.0)
_SY = (-1.0, 1.0, -1.0, 1.0)
_SZ = (-1.0, -1.0, 1.0, 1.0)

#: mixer normalisation (roll, pitch, yaw factor) per flavour
MIX_FACTORS = {"px4": (1.0 / math.sqrt(2.0), 1.0 / math.sqrt(2.0), 1.0), "ardupilot": (0.5, 0.5, 0.5)}


def curve(c: float, fac: float) -> float:
    """Thrust fraction of a 0..1 motor command on the curve ``fac c² + (1 − fac) c``."""
    return fac * c * c + (1.0 - fac) * c


def curve_inverse(t: float, fac: float) -> float:
    """Motor command giving thrust fraction ``t`` (0..1) on :func:`curve` (the autopilot's linearisation)."""
    if t <= 0.0:
        return 0.0
    if fac <= 1e-6:
        return min(t, 1.0)
    b = 1.0 - fac
    return min(1.0, (-b + math.sqrt(b * b + 4.0 * fac * t)) / (2.0 * fac))


def mix(thrust: float, u, factors) -> tuple[list[float], tuple[bool, bool, bool], tuple[bool, bool, bool]]:
    """Four linear motor thrusts (0..1) for collective ``thrust`` and normalised torques ``u``.

    Returns ``(f, sat_pos, sat_neg)``: per axis whether positive / negative torque was cut."""
    kr, kp, ky = factors
    ux, uy, uz = float(u[0]), float(u[1]), float(u[2])
    t = min(max(thrust, 0.0), 1.0)
    rp = [kr * _SX[i] * ux + kp * _SY[i] * uy for i in range(4)]
    hi = max(rp)
    lo = min(rp)
    # air-mode off: the collective may come down to make room at the top, never up
    if t + hi > 1.0:
        t = max(0.0, 1.0 - hi)
    scale_rp = 1.0
    if t + hi > 1.0 + 1e-9 and hi > 0.0:
        scale_rp = min(scale_rp, (1.0 - t) / hi)
    if t + lo < -1e-9 and lo < 0.0:
        scale_rp = min(scale_rp, t / -lo)
    f = [t + scale_rp * rp[i] for i in range(4)]
    yaw = [ky * _SZ[i] * uz for i in range(4)]
    scale_y = 1.0
    for i in range(4):
        y = yaw[i]
        if y > 0.0 and f[i] + y > 1.0:
            scale_y = min(scale_y, max(0.0, 1.0 - f[i]) / y)
        elif y < 0.0 and f[i] + y < 0.0:
            scale_y = min(scale_y, max(0.0, f[i]) / -y)
    f = [min(1.0, max(0.0, f[i] + scale_y * yaw[i])) for i in range(4)]
    cut_rp = scale_rp < 1.0 - 1e-9
    cut_y = scale_y < 1.0 - 1e-9
    sat_pos = (cut_rp and ux > 0.0, cut_rp and uy > 0.0, cut_y and uz > 0.0)
    sat_neg = (cut_rp and ux < 0.0, cut_rp and uy < 0.0, cut_y and uz < 0.0)
    return f, sat_pos, sat_neg


class QuadMotors:
    """Four motors with the airframe's true thrust curve, thrust scale, sag and lag."""

    def __init__(self, af: Airframe):
        self.af = af
        self.thrust_frac = [0.0, 0.0, 0.0, 0.0]
        self.run_time_s = 0.0
        self._dt_s = -1.0
        self._alpha = 1.0

    def true_scale(self) -> float:
        """Thrust available now as a fraction of nominal (thrust scale and battery sag)."""
        sag = self.af.thrust_sag_per_min * self.run_time_s / 60.0
        return self.af.thrust_scale * max(0.0, 1.0 - sag)

    def spinning(self) -> bool:
        """Any motor still producing thrust."""
        return any(x > 0.0 for x in self.thrust_frac)

    def step(self, commands, dt_s: float) -> tuple[float, tuple[float, float, float]]:
        """Advance the motors by ``dt_s`` towards ``commands`` (four 0..1 values, or None = off).

        Returns ``(collective thrust [N], body torque [N m, FLU])`` at the end of the step."""
        af = self.af
        if dt_s != self._dt_s:
            self._dt_s = dt_s
            tau = af.motor_time_constant_s
            self._alpha = 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt_s / tau)
        g = self.thrust_frac
        a = self._alpha
        if commands is None:
            for i in range(4):
                g[i] -= a * g[i]
                if g[i] < 1e-9:
                    g[i] = 0.0
        else:
            self.run_time_s += dt_s
            scale = self.true_scale()
            fac = af.thrust_curve_fac
            for i in range(4):
                c = min(1.0, max(0.0, commands[i]))
                g[i] += a * (scale * curve(c, fac) - g[i])
        tm = af._tau_max
        thrust_n = 0.25 * af.max_thrust_n * (g[0] + g[1] + g[2] + g[3])
        tx = 0.5 * tm[0] * (_SX[0] * g[0] + _SX[1] * g[1] + _SX[2] * g[2] + _SX[3] * g[3])
        ty = 0.5 * tm[1] * (_SY[0] * g[0] + _SY[1] * g[1] + _SY[2] * g[2] + _SY[3] * g[3])
        tz = 0.5 * tm[2] * (_SZ[0] * g[0] + _SZ[1] * g[1] + _SZ[2] * g[2] + _SZ[3] * g[3])
        return thrust_n, (tx, ty, tz)


def rotor_drag_force_n(af: Airframe, q, v_m_s) -> tuple[float, float, float]:
    """Linear rotor drag [N, ENU] on a vehicle at attitude ``q`` (wxyz, FLU→ENU) moving at
    ``v_m_s`` (ENU): ``−R diag(d) Rᵀ v`` with the airframe's body-axis coefficients ``d``."""
    d0, d1, d2 = (float(x) for x in af.rotor_drag_n_s_m)
    if d0 == 0.0 and d1 == 0.0 and d2 == 0.0:
        return 0.0, 0.0, 0.0
    w, x, y, z = q
    # rotation matrix columns (body axes in the world)
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    vx, vy, vz = float(v_m_s[0]), float(v_m_s[1]), float(v_m_s[2])
    bx = d0 * (r00 * vx + r10 * vy + r20 * vz)
    by = d1 * (r01 * vx + r11 * vy + r21 * vz)
    bz = d2 * (r02 * vx + r12 * vy + r22 * vz)
    return (
        -(r00 * bx + r01 * by + r02 * bz),
        -(r10 * bx + r11 * by + r12 * bz),
        -(r20 * bx + r21 * by + r22 * bz),
    )
