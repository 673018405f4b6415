"""The attitude and body rates a simulated autopilot reports: the truth as its gyro and AHRS see
it, with their noise, so that no two attitude messages are ever bit-identical (a real IMU never
holds still to the last bit).

Runs on the simulator's real-time thread, once per tick that sends attitude telemetry
(``Autopilot.emit_telemetry`` inside ``World.step``). Pure: its own seeded random stream, no
MAVLink, no clock. ENU/FLU in and out: quaternions ``[w, x, y, z]``, rates FLU [rad/s].

Reported only: the autopilot's own inner loop flies on the truth (its filters are modelled in
:mod:`sim.inner`), so the noise here shapes what a MAVLink client sees, not how the vehicle flies.
"""

from __future__ import annotations

import numpy as np

from flightd.geometry import quaternion as quat

#: white noise on each reported body rate, 1 sigma [rad/s]: a MEMS gyro's noise density of about
#: 0.005 deg/s/sqrt(Hz) over the rate controller's filter bandwidth, plus vibration
GYRO_NOISE_RAD_S = 0.003
#: white noise on the reported attitude, 1 sigma per axis [rad] (about 0.05 deg): the jitter of
#: an AHRS/EKF attitude estimate at rest
ATTITUDE_NOISE_RAD = 0.0009


class AttitudeSensor:
    """Adds independent Gaussian noise to each sample: ``attitude_noise_rad`` (1 sigma, per body
    axis, as a small rotation) and ``gyro_noise_rad_s`` (1 sigma, per axis). Both 0 reports the
    truth. ``seed`` makes a vehicle's noise reproducible."""

    def __init__(
        self,
        seed: int = 0,
        *,
        attitude_noise_rad: float = ATTITUDE_NOISE_RAD,
        gyro_noise_rad_s: float = GYRO_NOISE_RAD_S,
    ):
        for name, v in (("attitude_noise_rad", attitude_noise_rad), ("gyro_noise_rad_s", gyro_noise_rad_s)):
            if not (np.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        self.attitude_noise_rad = float(attitude_noise_rad)
        self.gyro_noise_rad_s = float(gyro_noise_rad_s)
        self._rng = np.random.default_rng(seed)

    def sample(self, q: np.ndarray, omega_flu_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(attitude (4,), body rates (3,)) as reported, for the true ``q`` and ``omega_flu_rad_s``."""
        q_out = q
        if self.attitude_noise_rad > 0.0:
            err = self._rng.normal(0.0, self.attitude_noise_rad, 3)
            q_out = quat.normalize(quat.multiply(q, quat.exp(0.5 * err)))
        w_out = omega_flu_rad_s
        if self.gyro_noise_rad_s > 0.0:
            w_out = omega_flu_rad_s + self._rng.normal(0.0, self.gyro_noise_rad_s, 3)
        return q_out, w_out

    def sample_floats(
        self, q: np.ndarray, omega_flu_rad_s: np.ndarray
    ) -> tuple[tuple[float, float, float, float], tuple[float, float, float]]:
        """:meth:`sample` as plain floats: the same random draws and the same arithmetic in the
        same order (so the same values), without NumPy's per-call cost on 3- and 4-vectors."""
        qw, qx, qy, qz = q.tolist()
        q_out = (qw, qx, qy, qz)
        if self.attitude_noise_rad > 0.0:
            e0, e1, e2 = self._rng.normal(0.0, self.attitude_noise_rad, 3).tolist()
            d = quat.exp_wxyz((0.5 * e0, 0.5 * e1, 0.5 * e2))
            q_out = quat.normalize_wxyz(quat.multiply_wxyz(q_out, d))
        wx, wy, wz = omega_flu_rad_s.tolist()
        if self.gyro_noise_rad_s > 0.0:
            n0, n1, n2 = self._rng.normal(0.0, self.gyro_noise_rad_s, 3).tolist()
            wx, wy, wz = wx + n0, wy + n1, wz + n2
        return q_out, (wx, wy, wz)
