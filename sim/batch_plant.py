"""The realistic plant vectorised across vehicles: PX4's or ArduPilot's own inner loop, the
mixer, four lagging motors, rotor drag and the rigid body of n vehicles in one set of NumPy
calls per physics step, on the simulator's loop thread.

The scalar modules stay the reference: :mod:`sim.inner.px4`, :mod:`sim.inner.ardupilot`,
:mod:`sim.actuators` and :class:`sim.plant.InnerLoopPlant` describe the models; this module
computes the same formulas, branch for branch, with ``np.where`` over the vehicles (its test
compares the two step by step to 1e-9). It exists so that the real-time simulator does not
run a few hundred plain-Python operations per vehicle and physics step.

Layout is component-major, as in :mod:`sim.batch`: quaternions (4, n) ``[w, x, y, z]``
body FLU → world ENU, vectors (3, n), motors (4, n), per-vehicle scalars (n,). Every vehicle
of a batch shares one airframe and one inner loop (PX4 or ArduPilot); the gains may differ
per vehicle (a PARAM_SET reaches one vehicle's :class:`sim.plant.InnerLoopPlant`, which marks
the batch to re-read the gains from it).
"""

from __future__ import annotations

import math

import numpy as np

from sim.actuators import _SX, _SY, _SZ, MIX_FACTORS
from sim.airframe import Airframe
from sim.batch import BatchDynamics, _quat_product_map
from sim.inner.ardupilot import _ACCEL_RP_MAX, _ACCEL_RP_MIN, _ACCEL_Y_MAX, _ACCEL_Y_MIN, _THRUST_ERROR_RAD
from sim.inner.px4 import _I_FACTOR_RATE_RAD_S, _lowpass_alpha

_QMAP = _quat_product_map()
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])[:, None]
_SXA = np.array(_SX)[:, None]
_SYA = np.array(_SY)[:, None]
_SZA = np.array(_SZ)[:, None]


def _rows(*rows) -> np.ndarray:
    """(k, n) array of k rows of shape (n,): cheaper than ``np.stack`` for a handful of rows."""
    r0 = rows[0]
    out = np.empty((len(rows), *r0.shape), dtype=r0.dtype)
    for i, r in enumerate(rows):
        out[i] = r
    return out


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product per column: a (4, n) ⊗ b (4, n) → (4, n)."""
    n = a.shape[1]
    return _QMAP @ (a[:, None, :] * b[None, :, :]).reshape(16, n)


def conj(q: np.ndarray) -> np.ndarray:
    return q * _CONJ


def zaxis(q: np.ndarray) -> np.ndarray:
    """Body z axis in the world (3, n) of attitudes q (4, n)."""
    w, x, y, z = q
    return _rows(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def arc(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest rotation taking unit vectors a (3, n) onto b (3, n): ``(q (4, n), valid (n,))``;
    where a ≈ −b (not valid) q is the identity (:func:`sim.inner.px4._arc` returns None there)."""
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    x = a[1] * b[2] - a[2] * b[1]
    y = a[2] * b[0] - a[0] * b[2]
    z = a[0] * b[1] - a[1] * b[0]
    w = 1.0 + c
    nrm = np.sqrt(w * w + x * x + y * y + z * z)
    valid = nrm >= 1e-9
    q = _rows(w, x, y, z)
    if valid.all():
        return q / nrm, valid
    q = np.where(valid, q / np.where(valid, nrm, 1.0), np.array([1.0, 0.0, 0.0, 0.0])[:, None])
    return q, valid


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (3, n) of q (4, n), the short way round (:func:`sim.inner.ardupilot._to_rotvec`)."""
    q = np.where(q[0] < 0.0, -q, q)
    v = q[1:]
    s = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    small = s < 1e-12
    a = np.where(small, 2.0, 2.0 * np.arctan2(s, q[0]) / np.where(small, 1.0, s))
    return a * v


def from_rotvec(v: np.ndarray) -> np.ndarray:
    """Quaternions (4, n) of rotation vectors v (3, n) (:func:`sim.inner.ardupilot._from_rotvec`)."""
    a = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    small = a < 1e-12
    s = np.where(small, 0.5, np.sin(0.5 * a) / np.where(small, 1.0, a))
    return _rows(np.where(small, 1.0, np.cos(0.5 * a)), *(s * v))


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v (3, n) rotated by q (4, n) (:func:`sim.inner.ardupilot._rotate`)."""
    w, x, y, z = q
    t0 = 2.0 * (y * v[2] - z * v[1])
    t1 = 2.0 * (z * v[0] - x * v[2])
    t2 = 2.0 * (x * v[1] - y * v[0])
    return _rows(
        v[0] + w * t0 + (y * t2 - z * t1),
        v[1] + w * t1 + (z * t0 - x * t2),
        v[2] + w * t2 + (x * t1 - y * t0),
    )


def sqrt_controller(error: np.ndarray, p, accel_max, dt_s: float) -> np.ndarray:
    """:func:`sim.inner.ardupilot.sqrt_controller` elementwise (``p``, ``accel_max`` broadcast)."""
    p = np.broadcast_to(p, error.shape)
    a = np.broadcast_to(accel_max, error.shape)
    p_ok = np.where(p == 0.0, 1.0, p)
    linear = a / (p_ok * p_ok)
    a_ok = np.maximum(a, 0.0)
    mag = np.abs(error)
    root_lin = np.sqrt(2.0 * a_ok * np.maximum(mag - linear / 2.0, 0.0))
    rate = np.where(mag > linear, np.copysign(root_lin, error), error * p)
    rate = np.where(p == 0.0, np.copysign(np.sqrt(2.0 * a_ok * mag), error), rate)
    rate = np.where(a <= 0.0, error * p, rate)
    if dt_s > 0.0:
        cap = mag / dt_s
        rate = np.minimum(cap, np.maximum(-cap, rate))
    return rate


def mix(thrust: np.ndarray, u: np.ndarray, factors) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`sim.actuators.mix` per column: thrust (n,), torques u (3, n) → ``(f (4, n),
    sat_pos (3, n), sat_neg (3, n))``."""
    kr, kp, ky = factors
    ux, uy, uz = u
    t = np.minimum(np.maximum(thrust, 0.0), 1.0)
    rp = kr * _SXA * ux + kp * _SYA * uy
    hi = rp.max(axis=0)
    lo = rp.min(axis=0)
    t = np.where(t + hi > 1.0, np.maximum(0.0, 1.0 - hi), t)
    scale_rp = np.ones_like(t)
    top = (t + hi > 1.0 + 1e-9) & (hi > 0.0)
    bot = (t + lo < -1e-9) & (lo < 0.0)
    if top.any():
        scale_rp = np.where(top, np.minimum(scale_rp, (1.0 - t) / np.where(top, hi, 1.0)), scale_rp)
    if bot.any():
        scale_rp = np.where(bot, np.minimum(scale_rp, t / np.where(bot, -lo, 1.0)), scale_rp)
    f = t + scale_rp * rp
    yaw = ky * _SZA * uz
    up = (yaw > 0.0) & (f + yaw > 1.0)
    down = (yaw < 0.0) & (f + yaw < 0.0)
    scale_y = np.ones_like(t)
    if up.any() or down.any():
        y_safe = np.where(yaw == 0.0, 1.0, yaw)
        cand = np.where(
            up, np.maximum(0.0, 1.0 - f) / y_safe, np.where(down, np.maximum(0.0, f) / -y_safe, 1.0)
        )
        scale_y = np.minimum(1.0, cand.min(axis=0))
    f = np.minimum(1.0, np.maximum(0.0, f + scale_y * yaw))
    cut_rp = scale_rp < 1.0 - 1e-9
    cut_y = scale_y < 1.0 - 1e-9
    cut = _rows(cut_rp, cut_rp, cut_y)
    return f, cut & (u > 0.0), cut & (u < 0.0)


def curve_inverse(t: np.ndarray, fac: np.ndarray) -> np.ndarray:
    """:func:`sim.actuators.curve_inverse` elementwise: t (4, n) thrust fractions, fac (n,)."""
    fac = np.broadcast_to(fac, t.shape)
    lin = fac <= 1e-6
    f_ok = np.where(lin, 1.0, fac)
    b = 1.0 - f_ok
    root = (-b + np.sqrt(b * b + 4.0 * f_ok * np.maximum(t, 0.0))) / (2.0 * f_ok)
    out = np.where(lin, np.minimum(t, 1.0), np.minimum(1.0, root))
    return np.where(t <= 0.0, 0.0, out)


def rotor_drag_force_n(d, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """:func:`sim.actuators.rotor_drag_force_n` per column: drag [N, ENU] (3, n)."""
    d0, d1, d2 = (float(x) for x in d)
    w, x, y, z = q
    r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    vx, vy, vz = v
    bx = d0 * (r00 * vx + r10 * vy + r20 * vz)
    by = d1 * (r01 * vx + r11 * vy + r21 * vz)
    bz = d2 * (r02 * vx + r12 * vy + r22 * vz)
    return _rows(
        -(r00 * bx + r01 * by + r02 * bz),
        -(r10 * bx + r11 * by + r12 * bz),
        -(r20 * bx + r21 * by + r22 * bz),
    )


def _col(values) -> np.ndarray:
    """(k, n) array from n per-vehicle k-sequences."""
    return np.array([list(v) for v in values], dtype=float).T.copy()


class BatchPx4InnerLoop:
    """:class:`sim.inner.px4.Px4InnerLoop` for n vehicles (gains read from their scalar loops)."""

    def __init__(self, n: int):
        self.n = n
        self.integral = np.zeros((3, n))
        self.rate_f = np.zeros((3, n))
        self.d_f = np.zeros((3, n))
        self.has_prev = np.zeros(n, dtype=bool)
        self._dt_s = -1.0

    def configure(self, loops) -> None:
        """Gains and limits from the n scalar :class:`Px4InnerLoop` (clamps the integrators)."""
        att = [lp.att for lp in loops]
        rate = [lp.rate for lp in loops]
        self.yaw_w = np.array([a.yaw_w for a in att])
        self.gain = _col(a.gain for a in att)
        self.rate_max = _col(a.rate_max_rad_s for a in att)
        self.kp = _col(r.kp for r in rate)
        self.ki = _col(r.ki for r in rate)
        self.kd = _col(r.kd for r in rate)
        self.kff = _col(r.kff for r in rate)
        self.int_lim = _col(r.int_lim for r in rate)
        self.gyro_cutoff_hz = [r.gyro_cutoff_hz for r in rate]
        self.dgyro_cutoff_hz = [r.dgyro_cutoff_hz for r in rate]
        self._dt_s = -1.0
        self.integral = np.minimum(self.int_lim, np.maximum(-self.int_lim, self.integral))

    def reset(self, mask: np.ndarray, q: np.ndarray) -> None:
        """Forget the rate loop's states of the vehicles in ``mask`` (n,) bool."""
        self.integral[:, mask] = 0.0
        self.d_f[:, mask] = 0.0
        self.has_prev[mask] = False

    def state(self) -> tuple:
        return (self.integral.copy(), self.rate_f.copy(), self.d_f.copy(), self.has_prev.copy())

    def restore(self, saved: tuple, mask: np.ndarray) -> None:
        for cur, old in zip((self.integral, self.rate_f, self.d_f), saved[:3], strict=True):
            cur[:, mask] = old[:, mask]
        self.has_prev[mask] = saved[3][mask]

    def attitude(self, q: np.ndarray, q_d: np.ndarray) -> np.ndarray:
        """:meth:`Px4AttitudeControl.update` per column: rate setpoint (3, n) [rad/s, FLU]."""
        red, valid = arc(zaxis(q), zaxis(q_d))
        full = ~valid | (np.abs(red[1]) > 1.0 - 1e-5) | (np.abs(red[2]) > 1.0 - 1e-5)
        qd_red = qmul(red, q)
        if full.any():
            qd_red = np.where(full, q_d, qd_red)
        dyaw = qmul(conj(qd_red), q_d)
        dyaw = np.where(dyaw[0] < 0.0, -dyaw, dyaw)
        c0 = np.minimum(1.0, np.maximum(-1.0, dyaw[0]))
        c3 = np.minimum(1.0, np.maximum(-1.0, dyaw[3]))
        yaw_scaled = np.zeros((4, c0.shape[0]))
        yaw_scaled[0] = np.cos(self.yaw_w * np.arccos(c0))
        yaw_scaled[3] = np.sin(self.yaw_w * np.arcsin(c3))
        qd = qmul(qd_red, yaw_scaled)
        qe = qmul(conj(q), qd)
        s = np.where(qe[0] >= 0.0, 2.0, -2.0)
        r = s * qe[1:] * self.gain
        return np.minimum(self.rate_max, np.maximum(-self.rate_max, r))

    def rate(self, w, sp, dt_s: float, landed, sat_pos, sat_neg) -> np.ndarray:
        """:meth:`Px4RateControl.update` per column: normalised torque (3, n)."""
        if dt_s != self._dt_s:
            self._dt_s = dt_s
            self._a_g = np.array([_lowpass_alpha(c, dt_s) for c in self.gyro_cutoff_hz])
            self._a_d = np.array([_lowpass_alpha(c, dt_s) for c in self.dgyro_cutoff_hz])
        prev = self.rate_f
        hp = self.has_prev
        rf = np.where(hp, prev + self._a_g * (w - prev), w)
        if dt_s > 0.0:
            d_raw = np.where(hp, (rf - prev) / dt_s, 0.0)
        else:
            d_raw = np.zeros_like(rf)
        self.d_f += self._a_d * (d_raw - self.d_f)
        e = sp - rf
        out = self.kp * e + self.integral - self.kd * self.d_f + self.kff * sp
        if dt_s > 0.0:
            ei = np.where(sat_pos, np.minimum(e, 0.0), e)
            ei = np.where(sat_neg, np.maximum(ei, 0.0), ei)
            f = ei / _I_FACTOR_RATE_RAD_S
            f = np.maximum(0.0, 1.0 - f * f)
            v = self.integral + f * self.ki * ei * dt_s
            ok = np.isfinite(v) & ~landed
            self.integral = np.where(
                ok, np.minimum(self.int_lim, np.maximum(-self.int_lim, v)), self.integral
            )
        self.rate_f = rf
        self.has_prev = np.ones_like(hp)
        return out

    def torque_norm(self, q, w, q_d, dt_s, landed, sat_pos, sat_neg) -> np.ndarray:
        return self.rate(w, self.attitude(q, q_d), dt_s, landed, sat_pos, sat_neg)


class BatchArduPilotInnerLoop:
    """:class:`sim.inner.ardupilot.ArduPilotInnerLoop` for n vehicles."""

    def __init__(self, n: int):
        self.n = n
        self.target_q = np.zeros((4, n))
        self.target_q[0] = 1.0
        self.target_rate = np.zeros((3, n))
        self.integral = np.zeros((3, n))
        self.t_f = np.zeros((3, n))
        self.e_f = np.zeros((3, n))
        self.e_prev = np.zeros((3, n))
        self.d_f = np.zeros((3, n))
        self.has_prev = np.zeros(n, dtype=bool)
        self._dt_s = -1.0

    def configure(self, loops) -> None:
        att = [lp.att for lp in loops]
        rate = [lp.rate for lp in loops]
        self.ang_p = _col(a.ang_p for a in att)
        self.accel_max = _col(a.accel_max for a in att)
        self.rate_max = _col(a.rate_max for a in att)
        self.inv_tc = np.array([1.0 / a.input_tc_s for a in att])
        self.ff_enabled = np.array([a.ff_enabled for a in att], dtype=bool)
        a_half = self.accel_max / 2.0
        self.accel_ang = np.concatenate(
            (
                np.minimum(_ACCEL_RP_MAX, np.maximum(_ACCEL_RP_MIN, a_half[:2])),
                np.minimum(_ACCEL_Y_MAX, np.maximum(_ACCEL_Y_MIN, a_half[2:])),
            )
        )
        self.kp = _col(r.kp for r in rate)
        self.ki = _col(r.ki for r in rate)
        self.kd = _col(r.kd for r in rate)
        self.kff = _col(r.kff for r in rate)
        self.imax = _col(r.imax for r in rate)
        self.filters = (list(r.fltt for r in rate), list(r.flte for r in rate), list(r.fltd for r in rate))
        self._dt_s = -1.0
        self.integral = np.minimum(self.imax, np.maximum(-self.imax, self.integral))

    def reset(self, mask: np.ndarray, q: np.ndarray) -> None:
        for a in (self.integral, self.e_f, self.d_f, self.target_rate):
            a[:, mask] = 0.0
        self.has_prev[mask] = False
        self.target_q[:, mask] = q[:, mask]

    _STATE = ("target_q", "target_rate", "integral", "t_f", "e_f", "e_prev", "d_f")

    def state(self) -> tuple:
        return (*(getattr(self, k).copy() for k in self._STATE), self.has_prev.copy())

    def restore(self, saved: tuple, mask: np.ndarray) -> None:
        for k, old in zip(self._STATE, saved, strict=False):
            getattr(self, k)[:, mask] = old[:, mask]
        self.has_prev[mask] = saved[-1][mask]

    def _shape(self, q_d: np.ndarray, dt_s: float) -> None:
        err = to_rotvec(qmul(conj(self.target_q), q_d))
        a = self.accel_max
        want = sqrt_controller(err, self.inv_tc, a, dt_s)
        rm = self.rate_max
        want = np.where(rm > 0.0, np.minimum(rm, np.maximum(-rm, want)), want)
        step = a * dt_s
        cur = self.target_rate
        want = np.where(a > 0.0, np.minimum(cur + step, np.maximum(cur - step, want)), want)
        dq = from_rotvec(want * dt_s)
        tq = qmul(self.target_q, dq)
        tq = tq / np.sqrt(tq[0] * tq[0] + tq[1] * tq[1] + tq[2] * tq[2] + tq[3] * tq[3])
        ff = self.ff_enabled
        if ff.all():
            self.target_rate, self.target_q = want, tq
        else:
            self.target_rate = np.where(ff, want, 0.0)
            self.target_q = np.where(ff, tq, q_d)

    def attitude(self, q: np.ndarray, q_d: np.ndarray, w: np.ndarray, dt_s: float) -> np.ndarray:
        """:meth:`ArduPilotAttitudeControl.update` per column: body-rate target (3, n)."""
        self._shape(q_d, dt_s)
        tgt = self.target_q
        # thrust_heading_error(target, q)
        red, valid = arc(zaxis(q), zaxis(tgt))
        if not valid.all():
            red = np.where(valid, red, np.array([0.0, 1.0, 0.0, 0.0])[:, None])
        q_c = conj(q)
        tilt = to_rotvec(qmul(qmul(q_c, red), q))
        rest = qmul(conj(qmul(red, q)), tgt)
        rest = np.where(rest[0] < 0.0, -rest, rest)
        heading = 2.0 * np.arctan2(rest[3], rest[0])
        tilt_err = np.sqrt(tilt[0] * tilt[0] + tilt[1] * tilt[1])
        err = _rows(tilt[0], tilt[1], heading)
        out = sqrt_controller(err, self.ang_p, self.accel_ang, dt_s)
        rm = self.rate_max
        out = np.where(rm > 0.0, np.minimum(rm, np.maximum(-rm, out)), out)
        ff = rotate(qmul(q_c, tgt), self.target_rate)
        t = _THRUST_ERROR_RAD
        k = 1.0 - (tilt_err - t) / t
        yaw_ff = out[2] + ff[2]
        out2 = np.where(
            tilt_err > 2.0 * t, w[2], np.where(tilt_err > t, w[2] * (1.0 - k) + yaw_ff * k, yaw_ff)
        )
        return _rows(out[0] + ff[0], out[1] + ff[1], out2)

    def rate(self, w, target, dt_s: float, landed, sat_pos, sat_neg) -> np.ndarray:
        """:meth:`ArduPilotRateControl.update` per column: normalised torque (3, n)."""
        if dt_s != self._dt_s:
            self._dt_s = dt_s
            self._at, self._ae, self._ad = (
                _col([_lowpass_alpha(f, dt_s) for f in fl] for fl in filt) for filt in self.filters
            )
        first = ~self.has_prev
        t_f = np.where(first, target, self.t_f)
        tf = t_f + self._at * (target - t_f)
        e_raw = tf - w
        ef = np.where(first, e_raw, self.e_f + self._ae * (e_raw - self.e_f))
        if dt_s > 0.0:
            d = self.d_f + self._ad * ((ef - self.e_prev) / dt_s - self.d_f)
            self.d_f = np.where(first, self.d_f, d)
            limited = (sat_pos & (ef > 0.0)) | (sat_neg & (ef < 0.0)) | landed
            v = np.minimum(self.imax, np.maximum(-self.imax, self.integral + ef * self.ki * dt_s))
            self.integral = np.where(limited, self.integral, v)
        out = self.kp * ef + self.integral + self.kd * self.d_f + self.kff * tf
        self.t_f = tf
        self.e_f = ef
        self.e_prev = ef
        self.has_prev = np.ones_like(first)
        return out

    def torque_norm(self, q, w, q_d, dt_s, landed, sat_pos, sat_neg) -> np.ndarray:
        return self.rate(w, self.attitude(q, q_d, w, dt_s), dt_s, landed, sat_pos, sat_neg)


_BATCH_LOOPS = {"px4": BatchPx4InnerLoop, "ardupilot": BatchArduPilotInnerLoop}


class BatchPlant:
    """Inner loop + mixer + motors + drag + rigid body (eq. 1, :class:`sim.batch.BatchDynamics`)
    of n vehicles: :meth:`sim.plant.InnerLoopPlant.step` per column.

    ``plants``: the vehicles' scalar :class:`sim.plant.InnerLoopPlant` objects (one airframe,
    one inner loop). They keep the configuration (gains, the autopilot's thrust-curve
    parameter); this class keeps every state (inner loop, motors, saturation flags). Their own
    state fields are not advanced while they are batched.
    """

    def __init__(self, af: Airframe, plants, ground_z_m: float = 0.0):
        names = {p.name for p in plants}
        if len(names) != 1 or not plants:
            raise ValueError("BatchPlant needs at least one plant, all with one inner loop")
        self.name = names.pop()
        self.af = af
        self.plants = list(plants)
        n = self.n = len(self.plants)
        self.inner = _BATCH_LOOPS[self.name](n)
        self.factors = MIX_FACTORS[self.name]
        self.dyn = BatchDynamics(af, n, ground_z_m)
        self.x = self.dyn.x
        self.g = np.zeros((4, n))
        self.run_time_s = np.zeros(n)
        self.sat_pos = np.zeros((3, n), dtype=bool)
        self.sat_neg = np.zeros((3, n), dtype=bool)
        self.running = np.zeros(n, dtype=bool)
        self.thrust_n = np.zeros(n)
        self.torque_nm = np.zeros((3, n))
        self._motor_dt_s = -1.0
        self._alpha = 1.0
        self.dirty = True
        for p in self.plants:
            p.batch = self

    def configure(self) -> None:
        """Re-read every vehicle's gains and thrust-curve parameter."""
        self.inner.configure([p.inner for p in self.plants])
        self.curve_fac = np.array([p.curve_fac for p in self.plants])
        self.dirty = False

    def _motors(self, cmds: np.ndarray | None, on: np.ndarray, dt_s: float) -> None:
        af = self.af
        if dt_s != self._motor_dt_s:
            self._motor_dt_s = dt_s
            tau = af.motor_time_constant_s
            self._alpha = 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt_s / tau)
        a = self._alpha
        g = self.g
        g_off = g - a * g
        g_off[g_off < 1e-9] = 0.0
        if cmds is None:
            g = g_off
        else:
            self.run_time_s = np.where(on, self.run_time_s + dt_s, self.run_time_s)
            sag = af.thrust_sag_per_min * self.run_time_s / 60.0
            scale = af.thrust_scale * np.maximum(0.0, 1.0 - sag)
            c = np.minimum(1.0, np.maximum(0.0, cmds))
            fac = af.thrust_curve_fac
            g_on = g + a * (scale * (fac * c * c + (1.0 - fac) * c) - g)
            g = np.where(on, g_on, g_off)
        self.g = g
        tm = af._tau_max
        self.thrust_n = 0.25 * af.max_thrust_n * (g[0] + g[1] + g[2] + g[3])
        self.torque_nm = _rows(
            0.5 * tm[0] * (_SX[0] * g[0] + _SX[1] * g[1] + _SX[2] * g[2] + _SX[3] * g[3]),
            0.5 * tm[1] * (_SY[0] * g[0] + _SY[1] * g[1] + _SY[2] * g[2] + _SY[3] * g[3]),
            0.5 * tm[2] * (_SZ[0] * g[0] + _SZ[1] * g[1] + _SZ[2] * g[2] + _SZ[3] * g[3]),
        )

    def step(
        self,
        q_d: np.ndarray,
        on: np.ndarray,
        thrust_norm: np.ndarray,
        dt_s: float,
        ext_force_n: np.ndarray | None,
        on_ground: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One physics step of the state :attr:`x` (13, n), in place.

        q_d (4, n) desired attitudes (ignored where ``on`` is False: motors off); thrust_norm
        (n,) the 0..1 linearised collective; ext_force_n (3, n) [N, ENU] or None (ignored on
        the ground); on_ground (n,) the vehicles' ground contact after the previous step.
        Returns ``(on_ground, touchdown, touchdown_speed_m_s)``, each (n,)."""
        if self.dirty:
            self.configure()
        x = self.x
        q = x[6:10].copy()
        w = x[10:13].copy()
        v = x[3:6].copy()
        changed = on != self.running
        if changed.any():
            self.inner.reset(changed, q)
            self.running = on.copy()
        cmds = None
        if on.any():
            all_on = bool(on.all())
            saved = None if all_on else self.inner.state()
            qd = q_d if all_on else np.where(on, q_d, q)
            u = self.inner.torque_norm(q, w, qd, dt_s, on_ground, self.sat_pos, self.sat_neg)
            f, sp, sn = mix(thrust_norm, u, self.factors)
            cmds = curve_inverse(f, self.curve_fac)
            if all_on:
                self.sat_pos, self.sat_neg = sp, sn
            else:
                self.inner.restore(saved, ~on)
                self.sat_pos = np.where(on, sp, self.sat_pos)
                self.sat_neg = np.where(on, sn, self.sat_neg)
        self._motors(cmds, on, dt_s)
        drag = rotor_drag_force_n(self.af.rotor_drag_n_s_m, q, v)
        if ext_force_n is not None:
            drag += np.where(on_ground, 0.0, ext_force_n)
        return self.dyn.step(x, self.thrust_n, self.torque_nm, dt_s, drag)
