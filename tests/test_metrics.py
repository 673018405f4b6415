"""Metrics against hand-made trajectories whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.geometry import quaternion as quat
from sim.scenario.metrics import (
    Criteria,
    FormationSpec,
    Trajectories,
    TruthTable,
    Window,
    compute_metrics,
    count_bound_violations,
    settle_index,
    trajectories_from_truth,
)

R = 1.5
W = 0.3


def circle(n: int, t: np.ndarray, *, radius=R, rate=W, facing=True, centre=None) -> Trajectories:
    centre = np.zeros((len(t), 3)) if centre is None else centre
    pos, att = {}, {}
    for k in range(n):
        ang = rate * t + 2 * math.pi * k / n
        p = np.stack(
            [centre[:, 0] + radius * np.cos(ang), centre[:, 1] + radius * np.sin(ang), np.full_like(t, 1.5)],
            1,
        )
        yaw = ang + math.pi if facing else ang
        pos[k + 1] = p
        att[k + 1] = np.array([quat.from_yaw(y) for y in yaw])
    return Trajectories(t, pos, att, centre.copy())


SPEC = FormationSpec(R, W, 1.0)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_perfect_circle_passes_with_exact_numbers(n):
    t = np.linspace(0, 30, 1501)
    m = compute_metrics(circle(n, t), SPEC, Criteria(circling_rate_tol_frac=0.1), scenario="circle")
    assert m["passed"], m["failures"]
    assert m["settle_time_s"] == 0.0
    assert m["target_distance_rms_m"] == pytest.approx(0.0, abs=1e-12)
    assert m["pair_distance_rms_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["spacing_error_max_deg"] == pytest.approx(0.0, abs=1e-9)
    assert m["max_heading_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert m["circling_rate_rad_s"] == pytest.approx(W, rel=1e-9)
    assert m["min_separation_m"] == pytest.approx(2 * R * math.sin(math.pi / n), rel=1e-6)
    assert m["collisions"] == 0 and m["vehicles"] == n


def test_wrong_radius_and_heading_fail_with_reasons():
    t = np.linspace(0, 10, 501)
    m = compute_metrics(circle(2, t, radius=1.7, facing=False), SPEC, Criteria())
    assert m["target_distance_rms_m"] == pytest.approx(0.2, abs=1e-9)
    assert m["max_heading_error_deg"] == pytest.approx(180.0, abs=1e-6)
    assert not m["passed"]
    assert any("target distance RMS" in f for f in m["failures"])
    assert any("heading error" in f for f in m["failures"])


def test_settle_that_never_happens():
    t = np.linspace(0, 20, 1001)
    traj = circle(2, t)
    # vehicle 2 sits 90 degrees from its slot for the whole record
    traj.positions_m[2] = traj.positions_m[1] @ np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])
    m = compute_metrics(traj, SPEC, Criteria())
    assert m["settle_time_s"] is None and m["target_distance_rms_m"] is None
    assert not m["passed"] and "never settled" in m["failures"][0]


def test_settle_time_is_the_last_entry_into_tolerance():
    t = np.linspace(0, 20, 2001)
    traj = circle(2, t)
    # radius error 0.5 m until t = 4 s, a relapse at 7-8 s, then perfect
    for vid in traj.positions_m:
        p = traj.positions_m[vid]
        bad = (t < 4) | ((t > 7) & (t < 8))
        p[bad, :2] *= (R + 0.5) / R
    m = compute_metrics(traj, SPEC, Criteria(), window=Window(1.0, 20.0))
    assert m["settle_time_s"] == pytest.approx(8.0 - 1.0, abs=0.02)
    assert m["window_s"] == [1.0, 20.0]
    # without a window, the whole record is evaluated and says so
    assert compute_metrics(traj, SPEC, Criteria())["window_s"] == [0.0, 20.0]
    assert settle_index(np.array([True, False, True, True])) == 2
    assert settle_index(np.array([True, True, False])) is None


def test_collision_and_separation():
    t = np.linspace(0, 10, 1001)
    traj = circle(2, t)
    # vehicle 2 flies through vehicle 1 between 5 and 5.5 s
    hit = (t > 5) & (t < 5.5)
    traj.positions_m[2][hit] = traj.positions_m[1][hit] + [0.1, 0, 0]
    m = compute_metrics(traj, SPEC, Criteria())
    assert m["collisions"] == 1
    assert m["min_separation_m"] == pytest.approx(0.1, abs=1e-9)
    assert not m["passed"]
    assert any("min separation" in f for f in m["failures"]) and any("collisions" in f for f in m["failures"])


def test_moving_target_circle_and_crash_count():
    t = np.linspace(0, 20, 1001)
    centre = np.stack([0.3 * t, np.zeros_like(t), np.zeros_like(t)], 1)
    traj = circle(3, t, centre=centre, rate=0.0)
    m = compute_metrics(traj, SPEC, Criteria(), crashes=1)
    assert m["target_distance_rms_m"] == pytest.approx(0.0, abs=1e-9)
    assert m["circling_rate_rad_s"] == pytest.approx(0.0, abs=1e-9)
    assert m["collisions"] == 1 and not m["passed"]


def test_bound_violations_counted():
    f = np.array([[0, 0, 9.80665], [3.0, 0, 9.80665], [3.01, 0, 9.80665], [0, 0, 14.0], [np.nan, 0, 9.8]])
    assert count_bound_violations(f, 1.0, 3.0, 4.0, 9.80665) == 3


def test_truth_resampling():
    t = np.linspace(0, 1, 11)
    z = np.zeros((11, 3))
    q = np.tile(quat.IDENTITY, (11, 1))
    tb = t + 0.05
    pb = np.stack([tb, z[:, 1], z[:, 2]], 1)
    table = TruthTable({"target": (t, z, q), "uav1": (tb, pb, q)})
    traj = trajectories_from_truth(table, {1: "uav1"})
    np.testing.assert_allclose(traj.positions_m[1][1:, 0], t[1:], atol=1e-12)
