"""The simulated autopilots' own position controller: eq. (5) plus a vertical integrator, for
the modes the autopilot flies by itself (HOLD / POSCTL, TAKEOFF, LAND, RTL, ALT_HOLD's climb
rate, position offboard / GUIDED targets). Runs on the simulator's loop thread; pure math.

Eq. 5 alone has no integral and its position term is bounded (k_b b_z), so a vehicle whose true
hover thrust is not the nominal one holds off its target altitude, or cannot hold at all. Real
autopilots integrate the vertical velocity error: PX4's MPC_Z_VEL_I_ACC (default 2 m/s² per
m/s·s) and ArduPilot's PSC_ACCZ_I. Here, on eq. 5's vertical sliding variable
``s_z = (k_t k_a)_z e_z + ė_z`` (the velocity error against eq. 5's own velocity reference):

    I ← clamp(I − k_i s_z dt, ±I_max),    F_u,z ← F_u,z + m I

with ``k_i`` [1/s] from the flavour (PX4: MPC_Z_VEL_I_ACC; ArduPilot: the same default) and
``I_max`` = 0.5 g (covers a hover thrust off by half). The integrator is frozen while the
autopilot reports landed or disarmed (as PX4 and ArduPilot freeze theirs on the ground) and is
kept across mode changes. ENU, SI units. With the nominal hover thrust it stays near zero.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from flightd.control.position import PositionController

#: integrator bound as a fraction of gravity
I_MAX_G = 0.5
#: a gap between two calls longer than this is not integrated over [s]
_MAX_DT_S = 0.05


def own_position_controller(ctrl) -> PositionController:
    """The eq. 5 controller in ``ctrl``: itself, or the one an :class:`AutopilotPositionControl` wraps."""
    return ctrl.inner if isinstance(ctrl, AutopilotPositionControl) else ctrl


class AutopilotPositionControl:
    """Eq. 5 (``inner``, a :class:`PositionController`) with the vertical integrator above.

    ``clock()`` → the autopilot's time [s]; ``frozen()`` → True while the integrator must not
    move (landed, disarmed); ``k_i()`` → the integral gain [1/s] (read at each call, so a
    parameter set takes effect at once). Same call signature as :class:`PositionController`.
    """

    def __init__(
        self,
        inner: PositionController,
        clock: Callable[[], float],
        frozen: Callable[[], bool],
        k_i: Callable[[], float],
    ):
        self.inner = inner
        self.clock = clock
        self.frozen = frozen
        self.k_i = k_i
        self.integral_m_s2 = 0.0
        self._t_last_s: float | None = None
        self._ktka_z = float(inner.gains.k_t[2] * inner.gains.k_a[2])
        self._i_max = I_MAX_G * inner.gravity_m_s2

    @property
    def gains(self):
        return self.inner.gains

    @property
    def mass_kg(self) -> float:
        return self.inner.mass_kg

    def reset(self) -> None:
        self.integral_m_s2 = 0.0
        self._t_last_s = None

    def _integrate(self, p_z: float, v_z: float, p_d_z: float, v_d_z: float) -> None:
        t = self.clock()
        last = self._t_last_s
        self._t_last_s = t
        if last is None or self.frozen():
            return
        dt = t - last
        if not 0.0 < dt <= _MAX_DT_S:
            return
        s_z = self._ktka_z * (p_z - p_d_z) + (v_z - v_d_z)
        i = self.integral_m_s2 - float(self.k_i()) * s_z * dt
        if i == i:  # not NaN
            self.integral_m_s2 = min(self._i_max, max(-self._i_max, i))

    def force(self, p_m, v_m_s, p_d_m, v_d_m_s) -> np.ndarray:
        """Bounded control force [N, ENU] of eq. 5 plus ``m I`` on z."""
        return np.array(self.force_xyz(p_m, v_m_s, p_d_m, v_d_m_s))

    def force_xyz(self, p_m, v_m_s, p_d_m, v_d_m_s) -> tuple[float, float, float]:
        fx, fy, fz = self.inner.force_xyz(p_m, v_m_s, p_d_m, v_d_m_s)
        self._integrate(float(p_m[2]), float(v_m_s[2]), float(p_d_m[2]), float(v_d_m_s[2]))
        return fx, fy, fz + self.inner.mass_kg * self.integral_m_s2
