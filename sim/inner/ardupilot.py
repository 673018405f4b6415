"""ArduCopter's inner loop: ``AC_AttitudeControl``'s input shaping and angle P (square-root
controller with acceleration limits), then the ``AC_PID`` rate loops, as in ArduCopter 4.x, on
the simulator's loop thread.

Written from ArduPilot's public description of those controllers. Parameters carry ArduPilot's
names, units and Copter defaults (:data:`ARDUPILOT_INNER_DEFAULTS`: angle gains in 1/s,
accelerations in cdeg/s², filters in Hz, rates in deg/s).

The chain per step, per axis (roll, pitch, yaw, body FLU):

- input shaping (ATC_RATE_FF_ENAB = 1): the attitude *target* moves towards the commanded
  attitude at a rate from the square-root controller with time constant ATC_INPUT_TC and the
  axis' ATC_ACCEL_*_MAX, its change of rate limited by that acceleration; the target's rate is
  fed forward;
- angle P: the error between target and vehicle (tilt first, then heading) goes through the
  square-root controller with ATC_ANG_*_P and half the acceleration limit (clamped as
  ArduCopter does) and ATC_RATE_*_MAX if set; with a tilt error above 30° yaw feed-forward
  fades out and above 60° the yaw rate target is the measured yaw rate;
- rate PID: ``P e + I + D ė + FF ω_t``; target, error and derivative each low-passed at
  ATC_RAT_*_FLTT / _FLTE / _FLTD (first order, 0 = off); the integrator is limited to ±IMAX,
  frozen on the ground and not grown into a saturation the mixer reports.

Frames: the formulas are invariant under ArduPilot's NED/FRD ↔ this simulator's ENU/FLU
relabelling. Output torques are normalised (−1..1) as AP_Motors takes them.

Not modelled: ATC_ANG_LIM_TC and the angle limit (ANGLE_MAX), throttle-gain boost, PD scaling,
the slew-rate limiter of AC_PID (ATC_RAT_*_SMAX), the notch filters, EKF resets.
"""

from __future__ import annotations

import math

from sim.inner.chain import InnerLoopChain
from sim.inner.px4 import _arc, _lowpass_alpha, _qmul, _zaxis, merged

ARDUPILOT_INNER_DEFAULTS: dict[str, float] = {
    "ATC_ANG_RLL_P": 4.5,
    "ATC_ANG_PIT_P": 4.5,
    "ATC_ANG_YAW_P": 4.5,
    "ATC_ACCEL_R_MAX": 110000.0,
    "ATC_ACCEL_P_MAX": 110000.0,
    "ATC_ACCEL_Y_MAX": 27000.0,
    "ATC_RATE_R_MAX": 0.0,
    "ATC_RATE_P_MAX": 0.0,
    "ATC_RATE_Y_MAX": 0.0,
    "ATC_INPUT_TC": 0.15,
    "ATC_RATE_FF_ENAB": 1.0,
    "ATC_RAT_RLL_P": 0.135,
    "ATC_RAT_RLL_I": 0.135,
    "ATC_RAT_RLL_D": 0.0036,
    "ATC_RAT_RLL_FF": 0.0,
    "ATC_RAT_RLL_IMAX": 0.5,
    "ATC_RAT_RLL_FLTT": 20.0,
    "ATC_RAT_RLL_FLTE": 0.0,
    "ATC_RAT_RLL_FLTD": 20.0,
    "ATC_RAT_PIT_P": 0.135,
    "ATC_RAT_PIT_I": 0.135,
    "ATC_RAT_PIT_D": 0.0036,
    "ATC_RAT_PIT_FF": 0.0,
    "ATC_RAT_PIT_IMAX": 0.5,
    "ATC_RAT_PIT_FLTT": 20.0,
    "ATC_RAT_PIT_FLTE": 0.0,
    "ATC_RAT_PIT_FLTD": 20.0,
    "ATC_RAT_YAW_P": 0.18,
    "ATC_RAT_YAW_I": 0.018,
    "ATC_RAT_YAW_D": 0.0,
    "ATC_RAT_YAW_FF": 0.0,
    "ATC_RAT_YAW_IMAX": 0.5,
    "ATC_RAT_YAW_FLTT": 20.0,
    "ATC_RAT_YAW_FLTE": 2.5,
    "ATC_RAT_YAW_FLTD": 0.0,
}

#: ArduCopter clamps the angle controller's acceleration to these [rad/s²] (roll/pitch, yaw)
_ACCEL_RP_MIN, _ACCEL_RP_MAX = math.radians(40.0), math.radians(720.0)
_ACCEL_Y_MIN, _ACCEL_Y_MAX = math.radians(10.0), math.radians(120.0)
#: tilt error above which yaw feed-forward fades out (and at twice it, is dropped) [rad]
_THRUST_ERROR_RAD = math.radians(30.0)


def sqrt_controller(error: float, p: float, accel_max: float, dt_s: float) -> float:
    """ArduPilot's square-root controller: linear ``p·error`` near zero, ``√(2 a |e|)`` beyond
    ``a / p²`` (so the approach decelerates at most at ``accel_max``); never overshoots in one step."""
    if accel_max <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * accel_max * abs(error)), error)
    else:
        linear = accel_max / (p * p)
        if error > linear:
            rate = math.sqrt(2.0 * accel_max * (error - linear / 2.0))
        elif error < -linear:
            rate = -math.sqrt(2.0 * accel_max * (-error - linear / 2.0))
        else:
            rate = error * p
    if dt_s > 0.0:
        cap = abs(error) / dt_s
        rate = min(cap, max(-cap, rate))
    return rate


def _to_rotvec(q) -> tuple[float, float, float]:
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return 2.0 * x, 2.0 * y, 2.0 * z
    a = 2.0 * math.atan2(s, w) / s
    return a * x, a * y, a * z


def _from_rotvec(v) -> tuple[float, float, float, float]:
    a = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if a < 1e-12:
        return (1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2])
    s = math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), s * v[0], s * v[1], s * v[2])


def _normalize(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _rotate(q, v):
    w, x, y, z = q
    t0 = 2.0 * (y * v[2] - z * v[1])
    t1 = 2.0 * (z * v[0] - x * v[2])
    t2 = 2.0 * (x * v[1] - y * v[0])
    return (
        v[0] + w * t0 + (y * t2 - z * t1),
        v[1] + w * t1 + (z * t0 - x * t2),
        v[2] + w * t2 + (x * t1 - y * t0),
    )


def _conj(q):
    return (q[0], -q[1], -q[2], -q[3])


def thrust_heading_error(target, q) -> tuple[tuple[float, float, float], float]:
    """Attitude error [rad, body FLU] from ``q`` to ``target``: the tilt (shortest rotation of the
    body z axis onto the target's) as x, y and the remaining heading error as z; and the tilt
    error angle [rad]."""
    red = _arc(_zaxis(q), _zaxis(target))
    if red is None:
        red = (0.0, 1.0, 0.0, 0.0)
    # tilt correction expressed in the body frame
    q_tilt_body = _qmul(_qmul(_conj(q), red), q)
    tilt = _to_rotvec(q_tilt_body)
    # heading: what is left after the tilt, about the body z axis
    rest = _qmul(_conj(_qmul(red, q)), target)
    if rest[0] < 0.0:
        rest = (-rest[0], -rest[1], -rest[2], -rest[3])
    heading = 2.0 * math.atan2(rest[3], rest[0])
    angle = math.sqrt(tilt[0] * tilt[0] + tilt[1] * tilt[1])
    return (tilt[0], tilt[1], heading), angle


class ArduPilotAttitudeControl:
    """Input shaping and angle P: commanded attitude → body-rate target [rad/s, FLU]."""

    def __init__(self, params=None):
        self.target_q: tuple[float, float, float, float] | None = None
        self.target_rate = [0.0, 0.0, 0.0]
        self.configure(params or {})

    def configure(self, params) -> None:
        p = merged(ARDUPILOT_INNER_DEFAULTS, params)
        self.ang_p = (p["ATC_ANG_RLL_P"], p["ATC_ANG_PIT_P"], p["ATC_ANG_YAW_P"])
        cd = math.radians(0.01)
        self.accel_max = (p["ATC_ACCEL_R_MAX"] * cd, p["ATC_ACCEL_P_MAX"] * cd, p["ATC_ACCEL_Y_MAX"] * cd)
        names = ("ATC_RATE_R_MAX", "ATC_RATE_P_MAX", "ATC_RATE_Y_MAX")
        self.rate_max = tuple(math.radians(p[k]) for k in names)
        self.input_tc_s = max(0.01, p["ATC_INPUT_TC"])
        self.ff_enabled = p["ATC_RATE_FF_ENAB"] >= 0.5

    def reset(self, q=None) -> None:
        """Put the target on the vehicle's attitude ``q`` (arming, motors off); without ``q`` the
        next commanded attitude becomes the target."""
        self.target_q = None if q is None else tuple(q)
        self.target_rate = [0.0, 0.0, 0.0]

    def rate_setpoint(self, q, q_d, omega_rad_s, dt_s: float) -> tuple[float, float, float]:
        return self.update(q, q_d, omega_rad_s, dt_s)

    def _shape(self, q_d, dt_s: float) -> None:
        if self.target_q is None:
            self.target_q = tuple(q_d)
        if not self.ff_enabled:
            self.target_q = tuple(q_d)
            self.target_rate = [0.0, 0.0, 0.0]
            return
        err = _to_rotvec(_qmul(_conj(self.target_q), q_d))
        for i in range(3):
            a = self.accel_max[i]
            want = sqrt_controller(err[i], 1.0 / self.input_tc_s, a, dt_s)
            if self.rate_max[i] > 0.0:
                want = min(self.rate_max[i], max(-self.rate_max[i], want))
            if a > 0.0:
                step = a * dt_s
                cur = self.target_rate[i]
                want = min(cur + step, max(cur - step, want))
            self.target_rate[i] = want
        # the target attitude advances at its (body-frame) target rate
        dq = _from_rotvec([r * dt_s for r in self.target_rate])
        self.target_q = _normalize(_qmul(self.target_q, dq))

    def update(self, q, q_d, omega_rad_s, dt_s: float) -> tuple[float, float, float]:
        """Body-rate target [rad/s, FLU] for attitude ``q`` with commanded attitude ``q_d``."""
        q = tuple(q)
        self._shape(tuple(q_d), dt_s)
        err, tilt_err = thrust_heading_error(self.target_q, q)
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            a = self.accel_max[i] / 2.0
            if i < 2:
                a = min(_ACCEL_RP_MAX, max(_ACCEL_RP_MIN, a))
            else:
                a = min(_ACCEL_Y_MAX, max(_ACCEL_Y_MIN, a))
            out[i] = sqrt_controller(err[i], self.ang_p[i], a, dt_s)
            if self.rate_max[i] > 0.0:
                out[i] = min(self.rate_max[i], max(-self.rate_max[i], out[i]))
        # feed-forward of the target's rate, rotated from the target frame into the body
        ff = _rotate(_qmul(_conj(q), self.target_q), self.target_rate)
        if tilt_err > 2.0 * _THRUST_ERROR_RAD:
            out[0] += ff[0]
            out[1] += ff[1]
            out[2] = float(omega_rad_s[2])
        elif tilt_err > _THRUST_ERROR_RAD:
            k = 1.0 - (tilt_err - _THRUST_ERROR_RAD) / _THRUST_ERROR_RAD
            out[0] += ff[0]
            out[1] += ff[1]
            out[2] = float(omega_rad_s[2]) * (1.0 - k) + (out[2] + ff[2]) * k
        else:
            out[0] += ff[0]
            out[1] += ff[1]
            out[2] += ff[2]
        return out[0], out[1], out[2]


class ArduPilotRateControl:
    """The three ``AC_PID`` rate loops: body-rate target → normalised torque (FLU)."""

    _AXES = ("RLL", "PIT", "YAW")

    def __init__(self, params=None):
        self.integral = [0.0, 0.0, 0.0]
        self._t_f: list[float] | None = None
        self._e_f = [0.0, 0.0, 0.0]
        self._e_prev: list[float] | None = None
        self._d_f = [0.0, 0.0, 0.0]
        self._dt_s = -1.0
        self.configure(params or {})

    def configure(self, params) -> None:
        p = merged(ARDUPILOT_INNER_DEFAULTS, params)
        ax = self._AXES
        self.kp = tuple(p[f"ATC_RAT_{a}_P"] for a in ax)
        self.ki = tuple(p[f"ATC_RAT_{a}_I"] for a in ax)
        self.kd = tuple(p[f"ATC_RAT_{a}_D"] for a in ax)
        self.kff = tuple(p[f"ATC_RAT_{a}_FF"] for a in ax)
        self.imax = tuple(p[f"ATC_RAT_{a}_IMAX"] for a in ax)
        self.fltt = tuple(p[f"ATC_RAT_{a}_FLTT"] for a in ax)
        self.flte = tuple(p[f"ATC_RAT_{a}_FLTE"] for a in ax)
        self.fltd = tuple(p[f"ATC_RAT_{a}_FLTD"] for a in ax)
        self._dt_s = -1.0
        self.integral = [min(m, max(-m, v)) for v, m in zip(self.integral, self.imax, strict=True)]

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self._t_f = None
        self._e_f = [0.0, 0.0, 0.0]
        self._e_prev = None
        self._d_f = [0.0, 0.0, 0.0]

    def update(
        self,
        rate_rad_s,
        target_rad_s,
        dt_s: float,
        landed: bool = False,
        sat_pos=(False, False, False),
        sat_neg=(False, False, False),
    ) -> tuple[float, float, float]:
        if dt_s != self._dt_s:
            self._dt_s = dt_s
            self._at = [_lowpass_alpha(f, dt_s) for f in self.fltt]
            self._ae = [_lowpass_alpha(f, dt_s) for f in self.flte]
            self._ad = [_lowpass_alpha(f, dt_s) for f in self.fltd]
        first = self._t_f is None
        if first:
            self._t_f = [float(t) for t in target_rad_s]
        out = [0.0, 0.0, 0.0]
        e_now = [0.0, 0.0, 0.0]
        for i in range(3):
            tf = self._t_f[i] + self._at[i] * (target_rad_s[i] - self._t_f[i])
            self._t_f[i] = tf
            e_raw = tf - float(rate_rad_s[i])
            ef = e_raw if first else self._e_f[i] + self._ae[i] * (e_raw - self._e_f[i])
            self._e_f[i] = ef
            e_now[i] = ef
            if self._e_prev is not None and dt_s > 0.0:
                self._d_f[i] += self._ad[i] * ((ef - self._e_prev[i]) / dt_s - self._d_f[i])
            if not landed and dt_s > 0.0:
                limited = (sat_pos[i] and ef > 0.0) or (sat_neg[i] and ef < 0.0)
                if not limited:
                    m = self.imax[i]
                    self.integral[i] = min(m, max(-m, self.integral[i] + ef * self.ki[i] * dt_s))
            out[i] = self.kp[i] * ef + self.integral[i] + self.kd[i] * self._d_f[i] + self.kff[i] * tf
        self._e_prev = e_now
        return out[0], out[1], out[2]


class ArduPilotInnerLoop(InnerLoopChain):
    """Input shaping, angle P, rate PIDs: ArduCopter's chain (:class:`sim.inner.chain.InnerLoopChain`)."""

    name = "ardupilot"

    def __init__(self, params=None):
        super().__init__(ArduPilotAttitudeControl(params), ArduPilotRateControl(params))
