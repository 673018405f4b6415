"""Lag compensation of a low-passed velocity estimate with the acceleration the attitude implies.

Pure math; run by the daemon's control thread once per tick (:mod:`flightd.vehicle.control_step`).

The daemon's velocity of self is a first-order low-pass (time constant τ) of mocap finite
differences (:class:`flightd.vehicle.state.MocapTrack`). For a first-order low-pass the exact
identity ``v = LP_τ(v) + τ LP_τ(v')`` holds, so the lag ``v - LP_τ(v)`` is ``τ`` times the
low-passed acceleration. The acceleration of a multirotor is known without differentiating
anything: the thrust axis ``n = q ẑ`` (measured attitude) holding altitude gives the horizontal
acceleration ``g n_xy / n_z``. Hence

    v_c = LP_τ(v) + τ LP_τ(g n_xy / n_z)        (horizontal; vertical left as measured)

has no lag where that acceleration model holds, and adds no noise of its own (the attitude is
smooth). A model error δa (drag, wind, climbing at a_z: δa ≈ a_z/g of the horizontal part)
enters only as ``τ LP_τ(δa)``, at most ``τ |δa|`` (4 mm/s per 0.1 m/s² for τ = 0.04 s).

Why: eq. 5 flown through an attitude loop is sensitive to delay in its velocity, and the
filter's lag made neighbouring vehicles overshoot their references towards each other
(docs/daemon.md#control-path; measurements in benchmarks/RESULTS.md). Pure numpy.
"""

from __future__ import annotations

import math

import numpy as np

from flightd.control.position import STANDARD_GRAVITY_M_S2
from flightd.geometry import quaternion as quat

#: a gap between updates beyond which a low-pass restarts, s: this compensator and the mocap
#: velocity filter it compensates (flightd.vehicle.state) restart together
MAX_GAP_S = 0.2
#: thrust axes flatter than this (|tilt| > ~60 deg) give no acceleration estimate
MIN_AXIS_Z = 0.5


def tilt_acceleration_xy(q, gravity_m_s2: float = STANDARD_GRAVITY_M_S2) -> np.ndarray:
    """Horizontal acceleration (2,) ENU m/s² of a vehicle holding altitude at attitude ``q``
    ([w, x, y, z], FLU→ENU): ``g n_xy / n_z`` with n the body z axis in the world."""
    return np.array(_tilt_acceleration(q, gravity_m_s2))


def _tilt_acceleration(q, g: float) -> tuple[float, float]:
    nx, ny, nz = quat.body_z_wxyz(q)
    if nz < MIN_AXIS_Z:
        return 0.0, 0.0
    return g * nx / nz, g * ny / nz


class VelocityLagCompensator:
    """``v_c = v_lp + τ LP_τ(a_tilt)`` (module docstring). ``tau_s`` = the velocity filter's τ;
    0 disables (the velocity passes through)."""

    def __init__(self, tau_s: float, gravity_m_s2: float = STANDARD_GRAVITY_M_S2):
        if not (math.isfinite(tau_s) and tau_s >= 0):
            raise ValueError(f"tau_s must be a non-negative number (got {tau_s!r})")
        self.tau_s = float(tau_s)
        self.g = float(gravity_m_s2)
        self.reset()

    def reset(self) -> None:
        self._acc = (0.0, 0.0)
        self._t_s: float | None = None

    @property
    def acc_lp(self) -> np.ndarray:
        """LP_τ(a_tilt), (2,) ENU m/s²."""
        return np.array(self._acc)

    def update(self, t_s: float, v_lp_m_s, q) -> np.ndarray:
        """Compensated velocity (3,) at time ``t_s`` from the low-passed velocity ``v_lp_m_s``
        (3,) ENU and the measured attitude ``q``."""
        return np.array(self.update_xyz(t_s, v_lp_m_s, q))

    def update_xyz(self, t_s: float, v_lp_m_s, q) -> tuple[float, float, float]:
        """:meth:`update` on plain floats (3-tuple / 4-tuple or arrays in): the control tick's form."""
        vx, vy, vz = v_lp_m_s.tolist() if isinstance(v_lp_m_s, np.ndarray) else v_lp_m_s
        if self.tau_s <= 0:
            return float(vx), float(vy), float(vz)
        ax, ay = _tilt_acceleration(q, self.g)
        if self._t_s is None or not (0.0 <= t_s - self._t_s <= MAX_GAP_S):
            self._acc = (ax, ay)  # (re)start: the steady state of a constant acceleration
        else:
            dt = t_s - self._t_s
            k = dt / (self.tau_s + dt)
            lx, ly = self._acc
            self._acc = (lx + k * (ax - lx), ly + k * (ay - ly))
        self._t_s = float(t_s)
        lx, ly = self._acc
        return vx + self.tau_s * lx, vy + self.tau_s * ly, float(vz)
