"""The simulated autopilots' own position controller: eq. (5) plus a vertical integrator, for
the modes the autopilot flies by itself (HOLD / POSCTL, TAKEOFF, LAND, RTL, ALT_HOLD's climb
rate, position offboard / GUIDED targets). Runs on the simulator's loop thread; pure math.

Eq. 5 alone has no integral and its position term is bounded (k_b b_z), so a vehicle whose true
hover thrust is not the nominal one holds off its target altitude, or cannot hold at all. Real
autopilots learn the missing thrust: ArduPilot integrates the vertical acceleration error
(PSC_ACCZ_I), PX4 the vertical velocity error (MPC_Z_VEL_I_ACC) and estimates the hover thrust.
Here, in ArduPilot's manner, the integrator compares the vertical acceleration eq. 5 asked for
over the last interval with the one measured (the estimate's vertical velocity differenced):

    a_asked = F_eq5,z / m − g,   a_meas = Δv_z / Δt,
    I ← clamp(I + k_i (a_asked − a_meas) Δt, ±I_max),    F_u,z ← F_eq5,z + m I

so at rest ``I = (F_eq5,z / m)(1/s − 1)`` for a true thrust scale ``s``: the vehicle accelerates
as eq. 5 asks, whatever its hover thrust, and the position loop's own transients (a ramp it
lags behind) do not wind it up. ``k_i`` [1/s] from the flavour (the SIM_Z_ACC_I parameter,
default 2: a time constant of 0.5 s); ``I_max`` = 0.5 g (a hover thrust off by up to a third).
Frozen while the autopilot reports landed or disarmed (as both freeze theirs on the ground),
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
        self._v_last_z = 0.0
        self._asked_m_s2 = 0.0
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

    def _integrate(self, v_z: float) -> None:
        t = self.clock()
        last = self._t_last_s
        if last is not None and t == last:
            return  # a second call in the same tick: nothing measured since
        self._t_last_s = t
        v_last = self._v_last_z
        self._v_last_z = v_z
        if last is None or self.frozen():
            return
        dt = t - last
        if not 0.0 < dt <= _MAX_DT_S:
            return
        err = self._asked_m_s2 - (v_z - v_last) / dt
        i = self.integral_m_s2 + float(self.k_i()) * err * dt
        if i == i:  # not NaN
            self.integral_m_s2 = min(self._i_max, max(-self._i_max, i))

    def force(self, p_m, v_m_s, p_d_m, v_d_m_s) -> np.ndarray:
        """Bounded control force [N, ENU] of eq. 5 plus ``m I`` on z."""
        return np.array(self.force_xyz(p_m, v_m_s, p_d_m, v_d_m_s))

    def force_xyz(self, p_m, v_m_s, p_d_m, v_d_m_s) -> tuple[float, float, float]:
        fx, fy, fz = self.inner.force_xyz(p_m, v_m_s, p_d_m, v_d_m_s)
        self._integrate(float(v_m_s[2]))
        m = self.inner.mass_kg
        if fz == fz:
            self._asked_m_s2 = fz / m - self.inner.gravity_m_s2
        return fx, fy, fz + m * self.integral_m_s2
