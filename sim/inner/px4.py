"""PX4's multicopter inner loop: the quaternion attitude P controller of ``mc_att_control``
and the rate PID of ``mc_rate_control``, as in PX4 v1.14/v1.15, on the simulator's loop thread.

Written from PX4's public description of those controllers (the reduced/full attitude split with
yaw weighting of Brescianini, Hehn and D'Andrea, 2013; the rate PID with saturation-aware
anti-windup and an integrator that shrinks with large rate errors). Parameters carry PX4's names
and default values (:data:`PX4_INNER_DEFAULTS`; gains in PX4's units, rates in deg/s).

Frames: PX4 computes in NED/FRD; every formula here is invariant under the NED↔ENU /
FRD↔FLU relabelling (body z axis, yaw about body z, symmetric per-axis limits), so it runs in
ENU/FLU directly. Quaternions ``[w, x, y, z]`` body → world. Output torques are normalised
(−1..1 per axis) as PX4's control allocator takes them (:mod:`sim.actuators`).

Not modelled: the attitude setpoint reference model of later PX4 versions, yaw-rate
feed-forward (offboard attitude setpoints carry none), MC_*RATE_FF (default 0 and kept as a
parameter), the thrust-dependent TPA gain scheduling, battery scaling, notch filters.
"""

from __future__ import annotations

import math

from sim.inner.chain import InnerLoopChain

#: PX4 defaults of the modelled parameters (v1.14/v1.15 parameter files)
PX4_INNER_DEFAULTS: dict[str, float] = {
    "MC_ROLL_P": 6.5,
    "MC_PITCH_P": 6.5,
    "MC_YAW_P": 2.8,
    "MC_YAW_WEIGHT": 0.4,
    "MC_ROLLRATE_MAX": 220.0,
    "MC_PITCHRATE_MAX": 220.0,
    "MC_YAWRATE_MAX": 200.0,
    "MC_ROLLRATE_P": 0.15,
    "MC_ROLLRATE_I": 0.2,
    "MC_ROLLRATE_D": 0.003,
    "MC_ROLLRATE_FF": 0.0,
    "MC_ROLLRATE_K": 1.0,
    "MC_RR_INT_LIM": 0.30,
    "MC_PITCHRATE_P": 0.15,
    "MC_PITCHRATE_I": 0.2,
    "MC_PITCHRATE_D": 0.003,
    "MC_PITCHRATE_FF": 0.0,
    "MC_PITCHRATE_K": 1.0,
    "MC_PR_INT_LIM": 0.30,
    "MC_YAWRATE_P": 0.2,
    "MC_YAWRATE_I": 0.1,
    "MC_YAWRATE_D": 0.0,
    "MC_YAWRATE_FF": 0.0,
    "MC_YAWRATE_K": 1.0,
    "MC_YR_INT_LIM": 0.30,
    "IMU_GYRO_CUTOFF": 40.0,
    "IMU_DGYRO_CUTOFF": 30.0,
}

#: rate error at which PX4's integrator gain has fallen to zero [rad/s] (400 deg/s)
_I_FACTOR_RATE_RAD_S = math.radians(400.0)


def merged(defaults: dict[str, float], params) -> dict[str, float]:
    """``defaults`` overridden by the entries of ``params`` that name one of them, as floats."""
    out = dict(defaults)
    for k, v in dict(params).items():
        if k in defaults:
            out[k] = float(v)
    return out


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _zaxis(q):
    w, x, y, z = q
    return 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)


def _arc(a, b):
    """Shortest rotation taking unit vector a onto b, [w, x, y, z]; None when a ≈ −b."""
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    x = a[1] * b[2] - a[2] * b[1]
    y = a[2] * b[0] - a[0] * b[2]
    z = a[0] * b[1] - a[1] * b[0]
    w = 1.0 + c
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-9:
        return None
    return (w / n, x / n, y / n, z / n)


def _lowpass_alpha(cutoff_hz: float, dt_s: float) -> float:
    """Weight of a new sample in a first-order low-pass (1 = no filtering)."""
    if cutoff_hz <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * cutoff_hz)
    return dt_s / (rc + dt_s)


class Px4AttitudeControl:
    """``mc_att_control``'s P law: desired attitude → body-rate setpoint [rad/s, FLU].

    The tilt (reduced attitude: the shortest rotation of the body z axis onto the desired one)
    is corrected with full gain; the remaining yaw rotation is scaled by MC_YAW_WEIGHT, and the
    yaw gain is divided by the same weight so that a pure yaw error still sees MC_YAW_P.
    The rate setpoint is limited per axis to MC_*RATE_MAX.
    """

    def __init__(self, params=None):
        self.configure(params or {})

    def configure(self, params) -> None:
        """Read gains and limits from ``params`` (PX4 names; missing names keep PX4 defaults)."""
        p = merged(PX4_INNER_DEFAULTS, params)
        self.yaw_w = min(1.0, max(0.0, p["MC_YAW_WEIGHT"]))
        yaw_p = p["MC_YAW_P"] / self.yaw_w if self.yaw_w > 1e-4 else p["MC_YAW_P"]
        self.gain = (p["MC_ROLL_P"], p["MC_PITCH_P"], yaw_p)
        self.rate_max_rad_s = tuple(
            math.radians(p[k]) for k in ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX")
        )

    def reset(self, q=None) -> None:
        """Nothing to forget: the P law keeps no state."""

    def rate_setpoint(self, q, q_d, omega_rad_s, dt_s: float) -> tuple[float, float, float]:
        """:meth:`update`; the measured rate and the step are not used."""
        return self.update(q, q_d)

    def update(self, q, q_d) -> tuple[float, float, float]:
        """Rate setpoint [rad/s, body FLU] for attitude ``q`` towards ``q_d`` (4-sequences, wxyz)."""
        q = tuple(q)
        q_d = tuple(q_d)
        red = _arc(_zaxis(q), _zaxis(q_d))
        if red is None or abs(red[1]) > 1.0 - 1e-5 or abs(red[2]) > 1.0 - 1e-5:
            # thrust axis exactly reversed: full attitude control (no yaw scaling) does the right thing
            qd_red = q_d
        else:
            qd_red = _qmul(red, q)
        qi = (qd_red[0], -qd_red[1], -qd_red[2], -qd_red[3])
        dyaw = _qmul(qi, q_d)
        if dyaw[0] < 0.0:
            dyaw = (-dyaw[0], -dyaw[1], -dyaw[2], -dyaw[3])
        c0 = min(1.0, max(-1.0, dyaw[0]))
        c3 = min(1.0, max(-1.0, dyaw[3]))
        yaw_scaled = (math.cos(self.yaw_w * math.acos(c0)), 0.0, 0.0, math.sin(self.yaw_w * math.asin(c3)))
        qd = _qmul(qd_red, yaw_scaled)
        qe = _qmul((q[0], -q[1], -q[2], -q[3]), qd)
        s = 2.0 if qe[0] >= 0.0 else -2.0
        out = []
        for i in range(3):
            r = s * qe[i + 1] * self.gain[i]
            lim = self.rate_max_rad_s[i]
            out.append(min(lim, max(-lim, r)))
        return out[0], out[1], out[2]


class Px4RateControl:
    """``mc_rate_control``'s rate PID: rate setpoint → normalised torque (−1..1 per axis, FLU).

    ``u = K (P e + I ∫e − D d(ω_f)/dt) + FF ω_sp`` per axis, with ``e = ω_sp − ω_f`` on the gyro
    low-passed at IMU_GYRO_CUTOFF and the derivative of the rate (not of the error) low-passed at
    IMU_DGYRO_CUTOFF (first-order filters here; PX4 uses second-order ones). The integrator:
    frozen on the ground, limited to ±MC_*_INT_LIM, not pushed further into a saturation the
    mixer reports, and its gain shrinks as ``1 − (e / 400°/s)²`` for large errors.
    """

    def __init__(self, params=None):
        self.integral = [0.0, 0.0, 0.0]
        self._rate_f: list[float] | None = None
        self._d_f = [0.0, 0.0, 0.0]
        self._last_dt_s = -1.0
        self.configure(params or {})

    def configure(self, params) -> None:
        """Read gains from ``params`` (PX4 names; missing names keep PX4 defaults)."""
        p = merged(PX4_INNER_DEFAULTS, params)
        axes = ("ROLLRATE", "PITCHRATE", "YAWRATE")
        k = [p[f"MC_{a}_K"] for a in axes]
        self.kp = tuple(k[i] * p[f"MC_{a}_P"] for i, a in enumerate(axes))
        self.ki = tuple(k[i] * p[f"MC_{a}_I"] for i, a in enumerate(axes))
        self.kd = tuple(k[i] * p[f"MC_{a}_D"] for i, a in enumerate(axes))
        self.kff = tuple(p[f"MC_{a}_FF"] for a in axes)
        self.int_lim = (p["MC_RR_INT_LIM"], p["MC_PR_INT_LIM"], p["MC_YR_INT_LIM"])
        self.gyro_cutoff_hz = p["IMU_GYRO_CUTOFF"]
        self.dgyro_cutoff_hz = p["IMU_DGYRO_CUTOFF"]
        self._last_dt_s = -1.0
        self.integral = [min(lim, max(-lim, v)) for v, lim in zip(self.integral, self.int_lim, strict=True)]

    def reset(self) -> None:
        """Forget the integrator and filter states (motors off, disarmed)."""
        self.integral = [0.0, 0.0, 0.0]
        self._rate_f = None
        self._d_f = [0.0, 0.0, 0.0]

    def update(
        self,
        rate_rad_s,
        rate_sp_rad_s,
        dt_s: float,
        landed: bool = False,
        sat_pos=(False, False, False),
        sat_neg=(False, False, False),
    ) -> tuple[float, float, float]:
        """Normalised torque for body rates ``rate_rad_s`` towards ``rate_sp_rad_s`` (FLU, rad/s).

        ``sat_pos`` / ``sat_neg``: per axis, the mixer could not deliver more positive /
        negative torque last step (anti-windup)."""
        if dt_s != self._last_dt_s:
            self._last_dt_s = dt_s
            self._a_g = _lowpass_alpha(self.gyro_cutoff_hz, dt_s)
            self._a_d = _lowpass_alpha(self.dgyro_cutoff_hz, dt_s)
        w = [float(rate_rad_s[0]), float(rate_rad_s[1]), float(rate_rad_s[2])]
        prev = self._rate_f
        if prev is None:
            rf = w
        else:
            a = self._a_g
            rf = [prev[i] + a * (w[i] - prev[i]) for i in range(3)]
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            d_raw = 0.0 if prev is None or dt_s <= 0.0 else (rf[i] - prev[i]) / dt_s
            self._d_f[i] += self._a_d * (d_raw - self._d_f[i])
            e = rate_sp_rad_s[i] - rf[i]
            ff = self.kff[i] * rate_sp_rad_s[i]
            out[i] = self.kp[i] * e + self.integral[i] - self.kd[i] * self._d_f[i] + ff
            if not landed and dt_s > 0.0:
                if sat_pos[i]:
                    e = min(e, 0.0)
                if sat_neg[i]:
                    e = max(e, 0.0)
                f = e / _I_FACTOR_RATE_RAD_S
                f = max(0.0, 1.0 - f * f)
                v = self.integral[i] + f * self.ki[i] * e * dt_s
                if math.isfinite(v):
                    lim = self.int_lim[i]
                    self.integral[i] = min(lim, max(-lim, v))
        self._rate_f = rf
        return out[0], out[1], out[2]


class Px4InnerLoop(InnerLoopChain):
    """Attitude P then rate PID, PX4's chain (:class:`sim.inner.chain.InnerLoopChain`)."""

    name = "px4"

    def __init__(self, params=None):
        super().__init__(Px4AttitudeControl(params), Px4RateControl(params))
