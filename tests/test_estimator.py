"""The simulated autopilot's vision estimate (sim/vehicle.py Estimator, ``estimate: vision``):
IMU propagation between samples, fusion at the delayed stamp (EKF2_EV_DELAY / VISO_DELAY_MS),
reset, timeout. Pure: driven with a synthetic truth trajectory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.dynamics import RigidBodyState
from sim.vehicle import VISION_TIMEOUT_S, Estimator

DT = 0.002


def _fly(
    est: Estimator, duration_s: float, truth_fn, vision_fn, vision_hz: float = 50.0, latency_s: float = 0.0
):
    """Step ``est`` along ``truth_fn(t) -> (p, v)``; a vision sample taken at each 1/vision_hz
    (``vision_fn(t, p_true)`` → position or None) arrives ``latency_s`` later. Returns the
    (t, estimate p, truth p, estimate v, truth v) of every step."""
    out = []
    pending: list[tuple[float, np.ndarray]] = []
    next_frame = 0.0
    s = RigidBodyState()
    for k in range(round(duration_s / DT) + 1):
        t = k * DT
        p, v = truth_fn(t)
        s.p_m[:] = p
        s.v_m_s[:] = v
        est.update(t, s)
        if t + 1e-9 >= next_frame:
            next_frame += 1.0 / vision_hz
            z = vision_fn(t, np.array(p))
            if z is not None:
                pending.append((t + latency_s, np.array(z, dtype=float)))
        while pending and pending[0][0] <= t + 1e-9:
            est.on_vision(t, pending.pop(0)[1])
        out.append((t, est.p_m.copy(), np.array(p), est.v_m_s.copy(), np.array(v), est.valid))
    return out


def _circle(t: float):
    """A 1 m circle at 1 rad/s, 2 m up (ENU): position and velocity."""
    return (math.cos(t), math.sin(t), 2.0), (-math.sin(t), math.cos(t), 0.0)


def test_truth_estimate_is_the_truth():
    est = Estimator("truth")
    rows = _fly(est, 1.0, _circle, lambda t, p: None)
    for _, p, p_true, v, v_true, valid in rows:
        assert valid and np.array_equal(p, p_true) and np.array_equal(v, v_true)


def test_no_estimate_before_vision_and_after_the_timeout():
    est = Estimator("vision")
    rows = _fly(est, 2.0, _circle, lambda t, p: p if 0.5 <= t < 1.0 else None)
    valid = {round(t, 3): ok for t, *_, ok in rows}
    assert not valid[0.4] and valid[0.6] and valid[1.0 + VISION_TIMEOUT_S - 0.05]
    assert not valid[1.0 + VISION_TIMEOUT_S + 0.05]


def test_estimate_follows_the_vision_poses_not_the_truth():
    """Vision 0.3 m east of the truth: the estimate is there, while its velocity (from the IMU)
    is the truth's; a 0.3 m jump of the poses is absorbed within a few time constants, without
    overshoot beyond 2 %; a jump beyond VISION_RESET_M resets the estimate onto the new poses."""
    est = Estimator("vision")
    offset = np.array([0.3, 0.0, 0.0])
    jump = np.array([0.0, 2.0, 0.0])
    rows = _fly(
        est,
        4.0,
        _circle,
        lambda t, p: p + (offset if t < 1.5 else 2 * offset if t < 3.0 else 2 * offset + jump),
    )
    for t, p, p_true, v, v_true, _ in rows:
        if 1.0 <= t < 1.5:
            assert p - p_true == pytest.approx(offset, abs=1e-6)
            assert v == pytest.approx(v_true, abs=1e-6)
        if 1.5 <= t < 3.0:
            assert (p - p_true)[0] < 2 * offset[0] + 0.006  # overshoot under 2 % of the jump
        if 2.0 <= t < 3.0:
            assert p - p_true == pytest.approx(2 * offset, abs=0.01)
            assert v == pytest.approx(v_true, abs=1e-9)
        if t >= 3.05:
            assert p - p_true == pytest.approx(2 * offset + jump, abs=1e-6)


def test_between_samples_the_estimate_moves_with_the_imu():
    """Vision at 5 Hz on a circle: between samples the estimate moves as the truth does
    (propagated from the IMU), not frozen and not extrapolated at constant velocity."""
    est = Estimator("vision")
    rows = _fly(est, 3.0, _circle, lambda t, p: p, vision_hz=5.0)
    late = [np.linalg.norm(p - p_true) for t, p, p_true, *_ in rows if t > 1.0]
    assert max(late) < 1e-6


@pytest.mark.parametrize("latency_s", [0.02, 0.08])
def test_the_ekf_delay_compensates_the_vision_latency(latency_s):
    """Samples arriving ``latency_s`` after capture: fused at arrival minus the EKF's delay. With
    the delay equal to the latency the estimate is the truth; with no delay it trails the
    motion (a stale position treated as current) by about speed × latency."""
    errs = {}
    for delay_s in (0.0, latency_s):
        est = Estimator("vision", delay_s=delay_s)
        rows = _fly(est, 4.0, _circle, lambda t, p: p, latency_s=latency_s)
        errs[delay_s] = max(np.linalg.norm(p - p_true) for t, p, p_true, *_ in rows if t > 2.0)
    assert errs[latency_s] < 2e-3
    assert errs[0.0] > 0.5 * latency_s * 1.0  # speed 1 m/s


def test_delay_read_from_the_parameter_table():
    params = {"EKF2_EV_DELAY": 40.0}
    est = Estimator("vision")
    est.bind_delay(params, "EKF2_EV_DELAY", 1e-3)
    _fly(est, 0.2, _circle, lambda t, p: p)
    assert est.delay_s == pytest.approx(0.04)
    params["EKF2_EV_DELAY"] = 0.0
    _fly(est, 0.2, _circle, lambda t, p: p)
    assert est.delay_s == 0.0
