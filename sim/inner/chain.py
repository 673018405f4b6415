"""The chain both autopilots' inner loops share: an attitude law giving a body-rate setpoint,
then a rate law giving normalised torques. Runs on the simulator's loop thread at the physics
rate (inside :meth:`sim.plant.InnerLoopPlant.step`). Pure, plain floats: attitudes ENU/FLU
``[w, x, y, z]``, rates body FLU [rad/s], torques −1..1 per axis.
"""

from __future__ import annotations

from typing import ClassVar, Protocol


class AttitudeLaw(Protocol):
    def configure(self, params) -> None: ...
    def reset(self, q=None) -> None: ...
    def rate_setpoint(self, q, q_d, omega_rad_s, dt_s: float) -> tuple[float, float, float]: ...


class RateLaw(Protocol):
    def configure(self, params) -> None: ...
    def reset(self) -> None: ...
    def update(self, rate_rad_s, rate_sp_rad_s, dt_s: float, landed: bool, sat_pos, sat_neg): ...


class InnerLoopChain:
    """Attitude law then rate law: ``torque_norm(q, ω, q_d, dt, landed, sat_pos, sat_neg)``.

    A flavour names itself (``name``, the plant and parameter tables key on it) and gives its two
    laws; ``rate_sp_rad_s`` keeps the last body-rate setpoint for telemetry and tests.
    """

    name: ClassVar[str] = ""

    def __init__(self, att: AttitudeLaw, rate: RateLaw):
        self.att = att
        self.rate = rate
        self.rate_sp_rad_s = (0.0, 0.0, 0.0)

    def configure(self, params) -> None:
        """New gains and limits from ``params`` (the autopilot's parameter names)."""
        self.att.configure(params)
        self.rate.configure(params)

    def reset(self, q=None) -> None:
        """Forget integrators and filters; an attitude law with a target puts it on ``q``."""
        self.rate.reset()
        self.att.reset(q)

    def torque_norm(self, q, omega_rad_s, q_d, dt_s: float, landed: bool, sat_pos, sat_neg):
        """Normalised torque (3 floats, FLU) flying attitude ``q_d`` from ``q``, ``omega_rad_s``.

        ``sat_pos`` / ``sat_neg``: per axis, the mixer could not deliver more positive /
        negative torque last step (anti-windup)."""
        self.rate_sp_rad_s = self.att.rate_setpoint(q, q_d, omega_rad_s, dt_s)
        return self.rate.update(omega_rad_s, self.rate_sp_rad_s, dt_s, landed, sat_pos, sat_neg)
