"""The IMU noise of the simulated autopilot's attitude telemetry (sim/autopilot/attitude_sensor.py), pure."""

from __future__ import annotations

import numpy as np
import pytest

from flightd.geometry import quaternion as quat
from sim.autopilot.attitude_sensor import ATTITUDE_NOISE_RAD, GYRO_NOISE_RAD_S, AttitudeSensor

Q = quat.from_yaw(0.7)
W = np.array([0.1, -0.2, 0.3])


def test_noise_has_the_documented_size_and_no_sample_repeats():
    s = AttitudeSensor(seed=3)
    samples = [s.sample(Q, W) for _ in range(4000)]
    ang = np.array([quat.angle_between(q, Q) for q, _ in samples])
    dw = np.array([w - W for _, w in samples])
    # the angle of a 3-axis Gaussian rotation: RMS = sqrt(3) sigma
    assert np.sqrt(np.mean(ang**2)) == pytest.approx(np.sqrt(3) * ATTITUDE_NOISE_RAD, rel=0.1)
    assert dw.std(axis=0) == pytest.approx(np.full(3, GYRO_NOISE_RAD_S), rel=0.1)
    assert abs(dw.mean()) < 3 * GYRO_NOISE_RAD_S / np.sqrt(len(dw))
    keys = {tuple(q) + tuple(w) for q, w in samples}
    assert len(keys) == len(samples)
    assert all(abs(np.linalg.norm(q) - 1.0) < 1e-12 for q, _ in samples)


def test_zero_noise_reports_the_truth_and_bad_settings_are_refused():
    q, w = AttitudeSensor(attitude_noise_rad=0.0, gyro_noise_rad_s=0.0).sample(Q, W)
    assert np.array_equal(q, Q) and np.array_equal(w, W)
    with pytest.raises(ValueError, match="gyro_noise_rad_s"):
        AttitudeSensor(gyro_noise_rad_s=-1.0)
    with pytest.raises(ValueError, match="attitude_noise_rad"):
        AttitudeSensor(attitude_noise_rad=float("nan"))


@pytest.mark.parametrize(
    "noise", [(ATTITUDE_NOISE_RAD, GYRO_NOISE_RAD_S), (0.0, GYRO_NOISE_RAD_S), (0.3, 0.0)]
)
def test_float_sample_is_the_array_sample(noise):
    # the telemetry's plain-float path draws the same numbers and computes the same values
    att, gyro = noise
    a = AttitudeSensor(seed=5, attitude_noise_rad=att, gyro_noise_rad_s=gyro)
    b = AttitudeSensor(seed=5, attitude_noise_rad=att, gyro_noise_rad_s=gyro)
    rng = np.random.default_rng(9)
    for _ in range(3000):
        q = quat.normalize(rng.normal(size=4))
        w = rng.normal(size=3)
        qa, wa = a.sample(q, w)
        qb, wb = b.sample_floats(q, w)
        assert np.abs(np.array(qb) - qa).max() <= 1e-15
        assert np.abs(np.array(wb) - wa).max() <= 1e-15
