"""The online hover-thrust estimate (flightd/control/hover_thrust.py) on synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.control.hover_thrust import HoverThrustEstimator, HoverThrustParams

G = 9.80665
DT = 0.01  # 100 Hz control tick


def _hover_flight(est, true_h, seconds, rng, noise=0.3, outliers=0.0, sag_per_s=0.0):
    """A vehicle held near hover by a crude altitude loop that uses the estimate as feed-forward:
    T = h_est + small excitation; the measured acceleration follows the true hover thrust."""
    z = vz = 0.0
    for k in range(int(seconds / DT)):
        h_true = true_h * (1.0 + sag_per_s * k * DT)
        t = est.hover_thrust_norm * (1.0 - 0.05 * z - 0.05 * vz) + 0.01 * math.sin(2.0 * k * DT)
        a = G * (t / h_true - 1.0)
        vz += a * DT
        z += vz * DT
        meas = a + rng.normal(0.0, noise)
        if outliers and rng.random() < outliers:
            meas += rng.choice([-1.0, 1.0]) * 30.0
        est.update(t, meas, DT)
    return z


def test_converges_from_a_15_percent_mis_set():
    rng = np.random.default_rng(1)
    for true_h in (0.49 * 1.15, 0.49 * 0.85):
        est = HoverThrustEstimator(HoverThrustParams(initial_norm=0.49))
        _hover_flight(est, true_h, 10.0, rng)
        assert est.hover_thrust_norm == pytest.approx(true_h, rel=0.01), true_h
        assert est.std < 0.01


def test_a_correct_estimate_stays_put():
    est = HoverThrustEstimator(HoverThrustParams(initial_norm=0.49))
    for _ in range(1000):
        est.update(0.49, 0.0, DT)
    assert est.hover_thrust_norm == pytest.approx(0.49, abs=1e-9)


def test_rejects_outliers():
    rng = np.random.default_rng(2)
    est = HoverThrustEstimator(HoverThrustParams(initial_norm=0.49))
    _hover_flight(est, 0.56, 20.0, rng, outliers=0.05)
    assert est.rejected > 0.8 * 0.05 * 2000
    assert est.hover_thrust_norm == pytest.approx(0.56, rel=0.015)


def test_tracks_battery_sag():
    rng = np.random.default_rng(3)
    est = HoverThrustEstimator(HoverThrustParams(initial_norm=0.49))
    _hover_flight(est, 0.49, 60.0, rng, sag_per_s=0.1 / 60.0)  # +10 % over a minute
    assert est.hover_thrust_norm == pytest.approx(0.49 * 1.1, rel=0.02)


def test_bounded_and_ignores_garbage():
    est = HoverThrustEstimator(HoverThrustParams(initial_norm=0.5, min_norm=0.2, max_norm=0.8))
    for _ in range(100000):
        est.update(0.5, -9.0, DT)  # falling at nearly g with half thrust: claims a huge hover thrust
    assert 0.2 <= est.hover_thrust_norm <= 0.8
    before = est.hover_thrust_norm
    assert not est.update(math.nan, 0.0, DT)
    assert not est.update(0.5, math.inf, DT)
    assert not est.update(0.5, 0.0, -1.0)
    assert not est.update(0.0, 0.0, DT)  # no thrust (on the ground): nothing to learn
    assert est.hover_thrust_norm == before
    est.reset()
    assert est.hover_thrust_norm == 0.5


def test_bad_params_are_named():
    with pytest.raises(ValueError, match="initial_norm"):
        HoverThrustParams(initial_norm=0.95)
    with pytest.raises(ValueError, match="gate_sigma"):
        HoverThrustParams(gate_sigma=0.0)
