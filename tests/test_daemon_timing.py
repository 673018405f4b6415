"""The daemon's rolling timing summary (pure: filled with made-up samples, no processes)."""

from __future__ import annotations

import math

import pytest

from flightd.vehicle.timing import Timing


def test_empty_summary_is_nan_not_an_error():
    s = Timing().summary(0.01)
    assert s["ticks"] == 0
    for k in ("jitter_p99_ms", "latency_p99_ms", "data_age_p99_ms", "compute_p99_ms", "mocap_delay_p99_ms"):
        assert math.isnan(s[k]), k


def test_jitter_latency_and_compute_percentiles():
    t = Timing()
    # 99 periods on time and one 3 ms long: p50 jitter 0, max 3 ms
    for i in range(100):
        t.periods_s.append(0.013 if i == 50 else 0.010)
        t.latencies_s.append(0.001 * (i % 10))  # 0..9 ms evenly
        t.compute_s.append(0.0005)
    s = t.summary(0.01)
    assert s["ticks"] == 100
    assert s["jitter_p50_ms"] == pytest.approx(0.0, abs=1e-9)
    assert s["jitter_max_ms"] == pytest.approx(3.0)
    assert s["period_mean_ms"] == pytest.approx(10.03)
    assert s["latency_p50_ms"] == pytest.approx(4.5)
    assert s["compute_p99_ms"] == pytest.approx(0.5)


def test_mocap_delay_is_the_spread_above_the_fastest_recent_sample():
    t = Timing()
    offset = 1.7e9  # arrival on the monotonic clock minus a stamp on the mocap clock: any offset
    for i in range(1000):
        t.mocap_offsets_s.append(offset + (0.004 if i % 100 == 0 else 0.0001 * (i % 10)))
    s = t.summary(0.01)
    # 99 % of samples within 0.9 ms of the fastest, 1 % at 4 ms: the p99 lies just above 0.9
    assert s["mocap_delay_p50_ms"] == pytest.approx(0.5, abs=1e-3)
    assert s["mocap_delay_p99_ms"] == pytest.approx(0.931, abs=1e-3)
    # the window is the last 1000 samples: an old burst of late ones is forgotten
    for _ in range(1000):
        t.mocap_offsets_s.append(offset + 0.0002)
    s = t.summary(0.01)
    assert s["mocap_delay_p99_ms"] == pytest.approx(0.0, abs=1e-6)


def test_percentiles_match_numpys_and_the_ring_keeps_the_newest():
    import numpy as np

    from flightd.vehicle.timing import Ring, percentiles

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 6000):
        vals = rng.normal(size=n)
        for qs in ((1, 50, 99), (0, 100), (99.9,)):
            assert np.allclose(percentiles(vals, qs), np.percentile(vals, qs), rtol=0, atol=1e-12)
    assert all(math.isnan(v) for v in percentiles(np.zeros(0), (50, 99)))
    r = Ring(4)
    assert len(r) == 0 and r.values().size == 0
    for i in range(3):
        r.append(float(i))
    assert r.values().tolist() == [0.0, 1.0, 2.0] and len(r) == 3
    for i in range(3, 10):
        r.append(float(i))
    assert r.values().tolist() == [6.0, 7.0, 8.0, 9.0] and len(r) == 4


def test_the_summary_reports_the_hold_in_force():
    """With a phase-locked schedule, ``hold_ms`` is the hold the next tick uses: the configured
    one at start, the adaptive one once tight arrivals have brought it down."""
    from flightd.vehicle.schedule import MocapLockedSchedule
    from flightd.vehicle.timing import loop_summary

    s = MocapLockedSchedule(0.01, 0.0015, hold_s=0.001, jitter_budget_s=0.0003)
    s.start(0.0, 0.004)
    assert loop_summary(Timing(), 0.01, [], s)["hold_ms"] == pytest.approx(1.0)
    for _ in range(600):
        arrival = s.due_s + 5e-5
        s.after_tick(max(arrival, s.earliest_s()), arrival)
    out = loop_summary(Timing(), 0.01, [], s)
    assert out["hold_ms"] == pytest.approx(1e3 * s.hold_s) and out["hold_ms"] < 0.5
    assert "hold_ms" not in loop_summary(Timing(), 0.01, [])
