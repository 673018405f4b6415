"""Online hover-thrust estimate, in the manner of PX4's hover thrust estimator: a one-state
Kalman filter on the normalised thrust that holds hover, from the measured vertical
acceleration and the thrust command. Pure math, no I/O, no configuration; called by the
control thread once per control tick.

State ``h`` (normalised thrust 0..1 that balances gravity). Process model: a random walk,
``P += (q dt)²``-style growth with ``q = process_noise_std_per_s``. Measurement: the world
vertical acceleration (ENU, up positive, gravity removed) ``a_up = g (T_up / h − 1)``, where
``T_up`` is the commanded normalised thrust projected on world up (thrust × cos tilt). The
measurement is linearised at the current estimate (``H = −g T_up / h²``). An innovation beyond
``gate_sigma`` standard deviations is rejected (counted); the measurement noise adapts to the
recent residuals so that a noisy accelerometer or mocap differentiation is not over-trusted.
The estimate is bounded to ``[min_norm, max_norm]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from flightd.control.position import STANDARD_GRAVITY_M_S2


@dataclass(frozen=True)
class HoverThrustParams:
    """initial_norm: the configured hover thrust (0..1); initial_std: its uncertainty (1σ, same
    units); process_noise_std_per_s: how fast the true hover thrust may drift (1σ per √s, battery
    sag); accel_noise_std_m_s2: initial 1σ of the vertical acceleration measurement;
    gate_sigma: innovation gate; min_norm / max_norm: bounds of the estimate; accel_noise_tau_s:
    time constant of the measurement-noise adaptation; min_thrust_up_norm: below this projected
    thrust (free fall, ground) no update is made."""

    initial_norm: float = 0.5
    initial_std: float = 0.1
    process_noise_std_per_s: float = 0.0036
    accel_noise_std_m_s2: float = 0.5
    gate_sigma: float = 3.0
    min_norm: float = 0.1
    max_norm: float = 0.9
    accel_noise_tau_s: float = 2.0
    min_thrust_up_norm: float = 0.05
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2

    def __post_init__(self):
        problems = []
        if not 0.0 < self.min_norm < self.max_norm < 1.0 + 1e-12:
            problems.append(f"need 0 < min_norm < max_norm <= 1, got {self.min_norm}, {self.max_norm}")
        if not self.min_norm <= self.initial_norm <= self.max_norm:
            problems.append(f"initial_norm {self.initial_norm} outside [{self.min_norm}, {self.max_norm}]")
        for name in (
            "initial_std",
            "accel_noise_std_m_s2",
            "gate_sigma",
            "accel_noise_tau_s",
            "gravity_m_s2",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                problems.append(f"{name} must be > 0, got {v}")
        if not (math.isfinite(self.process_noise_std_per_s) and self.process_noise_std_per_s >= 0.0):
            problems.append(f"process_noise_std_per_s must be >= 0, got {self.process_noise_std_per_s}")
        if problems:
            raise ValueError("HoverThrustParams: " + "; ".join(problems))


class HoverThrustEstimator:
    """The filter. ``update(thrust_up_norm, accel_up_m_s2, dt_s)`` once per tick;
    :attr:`hover_thrust_norm` is the estimate, :attr:`std` its 1σ."""

    def __init__(self, params: HoverThrustParams | None = None):
        self.params = params or HoverThrustParams()
        self.reset()

    def reset(self, hover_thrust_norm: float | None = None) -> None:
        """Back to the configured value (or ``hover_thrust_norm``) with the initial uncertainty."""
        p = self.params
        h = p.initial_norm if hover_thrust_norm is None else float(hover_thrust_norm)
        self.hover_thrust_norm = min(p.max_norm, max(p.min_norm, h))
        self._var = p.initial_std**2
        self._accel_var = p.accel_noise_std_m_s2**2
        self.innovation_m_s2 = 0.0
        self.test_ratio = 0.0
        self.accepted = 0
        self.rejected = 0

    @property
    def std(self) -> float:
        """1σ of the estimate (normalised thrust)."""
        return math.sqrt(self._var)

    @property
    def accel_noise_std_m_s2(self) -> float:
        """The adapted 1σ of the acceleration measurement [m/s²]."""
        return math.sqrt(self._accel_var)

    def update(self, thrust_up_norm: float, accel_up_m_s2: float, dt_s: float) -> bool:
        """One predict + measurement step; returns whether the measurement was used.

        ``thrust_up_norm``: the thrust commanded over the last tick, projected on world up
        (normalised); ``accel_up_m_s2``: the measured vertical acceleration over the same tick
        (world up, gravity removed); ``dt_s`` > 0. Non-finite input is ignored."""
        p = self.params
        if not (math.isfinite(thrust_up_norm) and math.isfinite(accel_up_m_s2) and math.isfinite(dt_s)):
            return False
        if dt_s <= 0.0:
            return False
        # predict: the true hover thrust drifts as a random walk
        self._var += (p.process_noise_std_per_s**2) * dt_s
        self._var = min(self._var, 0.25)
        if thrust_up_norm < p.min_thrust_up_norm:
            return False
        g = p.gravity_m_s2
        h = self.hover_thrust_norm
        predicted = g * (thrust_up_norm / h - 1.0)
        jac = -g * thrust_up_norm / (h * h)
        innov = accel_up_m_s2 - predicted
        s = jac * jac * self._var + self._accel_var
        ratio = innov * innov / (p.gate_sigma**2 * s)
        self.innovation_m_s2 = innov
        self.test_ratio = ratio
        # adapt the measurement noise to the residuals (outliers capped at the gate)
        alpha = min(1.0, dt_s / p.accel_noise_tau_s)
        resid_var = min(innov * innov, p.gate_sigma**2 * s) - jac * jac * self._var
        floor = 1e-4
        self._accel_var = max(floor, self._accel_var + alpha * (max(resid_var, floor) - self._accel_var))
        if ratio > 1.0:
            self.rejected += 1
            return False
        k = self._var * jac / s
        self.hover_thrust_norm = min(p.max_norm, max(p.min_norm, h + k * innov))
        self._var = max(1e-10, (1.0 - k * jac) * self._var)
        self.accepted += 1
        return True
