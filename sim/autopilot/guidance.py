"""The guidance laws of the simulated autopilots' modes: what attitude and thrust each flies.

Runs on the simulator's real-time thread (inside ``World.step``), called by
:class:`sim.autopilot.base.Autopilot` at :data:`GUIDANCE_HZ` (attitude setpoints at physics rate).
Pure: no MAVLink, no I/O, no clock of its own; every law reads the vehicle's estimate (or, for
the climb-rate loop, the AHRS/baro truth) and returns a command.

A command is ``(q_d, thrust_n)``: the desired attitude (ENU/FLU quaternion ``[w, x, y, z]``) and
the collective thrust [N]; ``(None, 0.0)`` is motors idle. Positions ENU [m], speeds [m/s].
"""

from __future__ import annotations

import math

import numpy as np

from flightd.control.position import attitude_reference
from flightd.geometry import quaternion as quat
from sim.vehicle import SimVehicle, tilt_rad, yaw_enu_rad

#: guidance (eq. 5) rate in position-controlled modes [Hz]
GUIDANCE_HZ = 100.0
#: tilt before yaw: the heading flown is kept within this of the current one [rad]
MAX_YAW_ERROR_RAD = 0.5
#: sink rate of a position mode that lost its position estimate [m/s]
NO_POSITION_SINK_M_S = 0.5
#: the take-off is complete this close below its altitude [m]
TAKEOFF_DONE_M = 0.1
#: a return is over home within this horizontal distance [m]
RTL_HOME_RADIUS_M = 0.3
#: the least height above home a return flies at [m]
RTL_MIN_HEIGHT_M = 2.0

Command = tuple[np.ndarray | None, float]
IDLE: Command = (None, 0.0)


def stop_point_m(p_m: np.ndarray, v_m_s: np.ndarray, a_m_s2: float) -> np.ndarray:
    """Where a vehicle at ``p_m`` moving horizontally at ``v_m_s`` (ENU, shape (3,)) comes to
    rest braking at ``a_m_s2`` [m/s²] along its velocity: ``p + v |v| / (2 a)`` in x, y; z kept."""
    out = np.array(p_m, dtype=float)
    vx, vy = float(v_m_s[0]), float(v_m_s[1])
    if a_m_s2 > 0 and math.isfinite(vx) and math.isfinite(vy):
        k = math.hypot(vx, vy) / (2.0 * a_m_s2)
        out[0] += k * vx
        out[1] += k * vy
    return out


class Guidance:
    """The laws of one vehicle's modes. Reads ``vehicle.state`` (truth: AHRS attitude and baro
    climb), ``vehicle.estimator`` (position and velocity), ``vehicle.pos_ctrl`` (eq. 5, looked
    up at each call: a flavour may replace it) and ``vehicle.af.max_thrust_n``."""

    def __init__(self, vehicle: SimVehicle):
        self.v = vehicle

    def force_to_command(self, force_n: np.ndarray, yaw_rad: float) -> Command:
        """A world force [N] (ENU, shape (3,)) flown at heading ``yaw_rad`` (ENU)."""
        q_d = attitude_reference(force_n, yaw_rad)
        return q_d, min(float(np.linalg.norm(force_n)), self.v.af.max_thrust_n)

    def level_q(self) -> np.ndarray:
        """Level at the current heading."""
        return quat.from_yaw(yaw_enu_rad(self.v.state.q))

    def climb_rate_thrust_n(self, climb_m_s: float, q_d: np.ndarray) -> float:
        """Thrust [N] that drives the vertical speed to ``climb_m_s`` (eq. 5's z channel on the
        AHRS/baro vertical speed), divided by cos(tilt of q_d) so the lift is what is needed."""
        s = self.v.state
        f = self.v.pos_ctrl.force(s.p_m, s.v_m_s, s.p_m, np.array([s.v_m_s[0], s.v_m_s[1], climb_m_s]))
        c = max(0.5, math.cos(tilt_rad(q_d)))
        return min(max(f[2] / c, 0.0), self.v.af.max_thrust_n)

    def hold(self, p_d_m: np.ndarray, yaw_rad: float, v_d_m_s: np.ndarray | None = None) -> Command:
        """Eq. 5 on the estimate towards ``p_d_m`` (and ``v_d_m_s``, default at rest)."""
        est = self.v.estimator
        f = self.v.pos_ctrl.force(est.p_m, est.v_m_s, p_d_m, np.zeros(3) if v_d_m_s is None else v_d_m_s)
        return self.force_to_command(f, yaw_rad)

    def level_descent(self) -> Command:
        """What a position mode flies without a position estimate: level, sinking slowly."""
        q_d = self.level_q()
        return q_d, self.climb_rate_thrust_n(-NO_POSITION_SINK_M_S, q_d)

    def level_hold(self) -> Command:
        """Level, climb rate 0 (the manual modes without a pilot)."""
        q_d = self.level_q()
        return q_d, self.climb_rate_thrust_n(0.0, q_d)

    def takeoff(
        self,
        hold_p_m: np.ndarray,
        z0_m: float,
        target_z_m: float,
        elapsed_s: float,
        speed_m_s: float,
        yaw_rad: float,
    ) -> tuple[Command, bool]:
        """A ramp from ``z0_m`` up to ``target_z_m`` at ``speed_m_s`` over ``hold_p_m``'s x, y;
        returns (command, whether the estimate reached the altitude)."""
        z_ref = min(target_z_m, z0_m + speed_m_s * elapsed_s)
        v_z = speed_m_s if z_ref < target_z_m else 0.0
        p_d = np.array([hold_p_m[0], hold_p_m[1], z_ref])
        done = bool(self.v.estimator.p_m[2] >= target_z_m - TAKEOFF_DONE_M)
        return self.hold(p_d, yaw_rad, np.array([0.0, 0.0, v_z])), done

    def land(self, hold_p_m: np.ndarray, speed_m_s: float, yaw_rad: float) -> Command:
        """Descend at ``speed_m_s`` over ``hold_p_m``'s x, y, braking any horizontal speed."""
        est = self.v.estimator
        p_d = np.array([hold_p_m[0], hold_p_m[1], est.p_m[2]])
        return self.hold(p_d, yaw_rad, np.array([0.0, 0.0, -speed_m_s]))

    def over_home(self, home_m: np.ndarray) -> bool:
        """The estimate is within :data:`RTL_HOME_RADIUS_M` of home, horizontally."""
        p = self.v.estimator.p_m
        return math.hypot(p[0] - home_m[0], p[1] - home_m[1]) < RTL_HOME_RADIUS_M

    def return_home(self, home_m: np.ndarray, z0_m: float, yaw_rad: float) -> Command:
        """Fly to above home at the entry altitude, at least :data:`RTL_MIN_HEIGHT_M` over it."""
        p_d = np.array([home_m[0], home_m[1], max(z0_m, home_m[2] + RTL_MIN_HEIGHT_M)])
        return self.hold(p_d, yaw_rad)


class BodyRateReference:
    """Body-rate setpoints as an attitude: integrates a reference attitude at the commanded rates
    (FLU [rad/s], shape (3,)) for an attitude inner loop to track; re-anchored on the vehicle when
    it falls more than :attr:`REANCHOR_RAD` behind."""

    REANCHOR_RAD = 0.5

    def __init__(self) -> None:
        self.q_d: np.ndarray | None = None

    def reset(self) -> None:
        self.q_d = None

    def step(self, q: np.ndarray, omega_flu_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
        """The reference after ``dt_s`` [s], the vehicle at attitude ``q`` (ENU/FLU)."""
        if self.q_d is None or quat.angle_between(self.q_d, q) > self.REANCHOR_RAD:
            self.q_d = q.copy()
        self.q_d = quat.normalize(quat.multiply(self.q_d, quat.exp(0.5 * dt_s * omega_flu_rad_s)))
        return self.q_d
