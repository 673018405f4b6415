"""Ground targets (sim/target.py) and the disturbance schedule (sim/disturbances.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.disturbances import DisturbanceSchedule, Gust, Push, disturbances_from_config
from sim.target import RandomWalkTarget, StaticTarget, WaypointTarget, target_from_config

# ---- targets -----------------------------------------------------------------------------------


def test_static_target():
    t = StaticTarget((1.0, -2.0), yaw_rad=0.5)
    for ts in (0.0, 3.7, 1e4):
        p, v, yaw = t.pose_at(ts)
        assert p.tolist() == [1.0, -2.0, 0.0]
        assert v.tolist() == [0.0, 0.0, 0.0]
        assert yaw == 0.5
    p, _, _ = t.pose_at(1.0)
    p[0] = 99.0  # callers cannot change the target through the returned array
    assert t.pose_at(1.0)[0][0] == 1.0


def test_waypoints_known_positions():
    t = WaypointTarget([[0, 0], [3, 0], [3, 3]], 0.3, start_time_s=5.0)
    cases = {
        0.0: ([0, 0, 0], [0, 0, 0], 0.0),
        5.0: ([0, 0, 0], [0, 0, 0], 0.0),
        10.0: ([1.5, 0, 0], [0.3, 0, 0], 0.0),
        20.0: ([3, 1.5, 0], [0, 0.3, 0], math.pi / 2),
        25.0: ([3, 3, 0], [0, 0, 0], math.pi / 2),
        100.0: ([3, 3, 0], [0, 0, 0], math.pi / 2),
    }
    for ts, (p, v, yaw) in cases.items():
        pp, vv, yy = t.pose_at(ts)
        assert pp == pytest.approx(p, abs=1e-12), ts
        assert vv == pytest.approx(v, abs=1e-12), ts
        assert yy == pytest.approx(yaw), ts
    assert t.lap_time_s == pytest.approx(20.0)


def test_waypoints_per_segment_speed_and_loop():
    t = WaypointTarget([[0, 0], [2, 0], [2, 2]], [1.0, 0.5, 2.0], loop=True)
    # segments: 2 s at 1 m/s, 4 s at 0.5 m/s, back along the diagonal 2.83 m at 2 m/s
    lap = 2.0 + 4.0 + math.hypot(2, 2) / 2.0
    assert t.lap_time_s == pytest.approx(lap)
    for ts in (0.7, 3.1, 6.9):
        assert t.pose_at(ts)[0] == pytest.approx(t.pose_at(ts + 3 * lap)[0])
    assert t.pose_at(4.0)[1] == pytest.approx([0.0, 0.5, 0.0])
    # continuous along the path
    prev = t.pose_at(0.0)[0]
    for ts in np.arange(0.01, 2 * lap, 0.01):
        p = t.pose_at(ts)[0]
        assert np.linalg.norm(p - prev) <= 2.0 * 0.01 + 1e-9
        prev = p


def test_a_loop_may_repeat_its_first_waypoint_at_the_end():
    """The closed form [A, B, C, A] of a loop is the same path as [A, B, C]: no zero-length segment."""
    square = [[0, 0], [2, 0], [2, 1.5], [0, 1.5]]
    open_form = target_from_config(
        {"kind": "waypoints", "waypoints_m": square, "speed_m_s": 0.3, "loop": True}
    )
    closed = target_from_config(
        {"kind": "waypoints", "waypoints_m": [*square, [0, 0, 0]], "speed_m_s": 0.3, "loop": True}
    )
    assert closed.lap_time_s == pytest.approx(open_form.lap_time_s) == pytest.approx(7.0 / 0.3)
    assert len(closed.points_m) == len(open_form.points_m) == 5
    for ts in np.arange(0.0, 3 * open_form.lap_time_s, 0.37):
        for a, b in zip(closed.pose_at(ts), open_form.pose_at(ts), strict=True):
            assert a == pytest.approx(b, abs=1e-12), ts
    # per-segment speeds count the segments of the closed form as written
    t = WaypointTarget([[0, 0], [2, 0], [0, 0]], [1.0, 2.0], loop=True)
    assert t.lap_time_s == pytest.approx(3.0)
    # without loop the repeat is an ordinary closing segment; a loop of one repeated point is not
    assert WaypointTarget([*square, [0, 0]], 0.3).lap_time_s == pytest.approx(7.0 / 0.3)
    with pytest.raises(ValueError, match="zero-length"):
        WaypointTarget([[1, 1], [1, 1]], 1.0, loop=True)


@pytest.mark.parametrize(
    ("args", "msg"),
    [
        (([[0, 0]], 1.0), "at least 2"),
        (([[0, 0], [0, 0]], 1.0), "zero-length"),
        (([[0, 0], [1, 0]], -1.0), "speeds_m_s"),
        (([[0, 0], [1, 0], [2, 0]], [1.0]), "segments"),
        (([[0, 0], [float("nan"), 0]], 1.0), r"waypoints_m\[1\]"),
        (("abc", 1.0), "list of points"),
    ],
)
def test_waypoints_errors(args, msg):
    with pytest.raises(ValueError, match=msg):
        WaypointTarget(*args)


def test_random_walk_deterministic_bounded_constant_speed():
    kw = dict(seed=3, speed_m_s=0.5, max_turn_rate_rad_s=0.6, bounds_m=[[-4, 4], [-3, 3]])
    a = RandomWalkTarget(**kw)
    b = RandomWalkTarget(**kw)
    times = np.arange(0.0, 200.0, 0.37)
    pa = [a.pose_at(t) for t in times]
    pb = [b.pose_at(t) for t in times[::-1]][::-1]  # queried backwards: same poses
    for (p1, v1, y1), (p2, v2, y2) in zip(pa, pb, strict=True):
        assert np.array_equal(p1, p2) and np.array_equal(v1, v2) and y1 == y2
    pos = np.array([p for p, _, _ in pa])
    assert pos[:, 0].min() >= -4 and pos[:, 0].max() <= 4
    assert pos[:, 1].min() >= -3 and pos[:, 1].max() <= 3
    assert np.ptp(pos[:, 0]) > 2.0  # it does wander
    speeds = np.array([np.linalg.norm(v) for _, v, _ in pa])
    assert np.median(speeds) == pytest.approx(0.5, rel=1e-6)
    # bounded turn rate
    yaws = np.unwrap([a.pose_at(t)[2] for t in np.arange(0.0, 100.0, 0.02)])
    assert np.abs(np.diff(yaws)).max() <= 0.6 * 0.02 + 1e-9
    other = RandomWalkTarget(**{**kw, "seed": 4})
    assert not np.allclose(other.pose_at(50.0)[0], a.pose_at(50.0)[0])


def test_random_walk_errors():
    with pytest.raises(ValueError, match="bounds_m"):
        RandomWalkTarget(1, 0.5, 0.5, [[1, 0], [0, 1]])
    with pytest.raises(ValueError, match="outside"):
        RandomWalkTarget(1, 0.5, 0.5, [[0, 1], [0, 1]], start_m=(5, 5))
    with pytest.raises(ValueError, match="seed"):
        RandomWalkTarget(-1, 0.5, 0.5, [[0, 1], [0, 1]])
    with pytest.raises(ValueError, match="time"):
        StaticTarget((0, 0)).pose_at(float("nan"))


def test_target_from_config():
    assert isinstance(target_from_config({"kind": "static", "position_m": [1, 2]}), StaticTarget)
    w = target_from_config(
        {"kind": "waypoints", "waypoints_m": [[0, 0], [1, 0]], "speed_m_s": 0.3, "loop": True}
    )
    assert isinstance(w, WaypointTarget) and w.loop
    r = target_from_config(
        {
            "kind": "random_walk",
            "seed": 1,
            "speed_m_s": 0.3,
            "max_turn_rate_rad_s": 0.4,
            "bounds_m": [[-2, 2], [-2, 2]],
        }
    )
    assert isinstance(r, RandomWalkTarget)


@pytest.mark.parametrize(
    ("cfg", "msg"),
    [
        ({"kind": "car"}, "target.kind"),
        ([1, 2], "mapping"),
        ({"kind": "static"}, "position_m"),
        ({"kind": "static", "position_m": [0, 0], "speed": 1}, "unknown key.*speed"),
        ({"kind": "waypoints", "waypoints_m": [[0, 0], [1, 0]]}, "speed_m_s"),
        ({"kind": "waypoints", "waypoints_m": [[0, 0], [1, 0]], "speed_m_s": "fast"}, "speeds_m_s"),
        ({"kind": "static", "position_m": [0, "x"]}, "target position"),
        ({"kind": "waypoints", "waypoints_m": [[0, 0], [1, 0]], "speed_m_s": 1, "loop": "no"}, "loop"),
    ],
)
def test_target_config_errors_name_the_key(cfg, msg):
    with pytest.raises(ValueError, match=msg):
        target_from_config(cfg)


# ---- disturbances --------------------------------------------------------------------------------


def test_push_and_gust_validation():
    with pytest.raises(ValueError, match="displacement_m, impulse_n_s, or towards_vehicle_id"):
        Push(1.0, 2)
    with pytest.raises(ValueError, match="vehicle_id"):
        Push(1.0, "a", displacement_m=(1, 0))
    with pytest.raises(ValueError, match="displacement_m"):
        Push(1.0, 1, displacement_m=(float("nan"), 0))
    with pytest.raises(ValueError, match="duration_s"):
        Gust(0.0, 0.0, (1, 0, 0))
    with pytest.raises(ValueError, match="force_n"):
        Gust(0.0, 1.0, (1, 0, 0, 0))
    p = Push(2.0, 1, displacement_m=(1.5, 0.0))
    assert p.displacement_m.tolist() == [1.5, 0.0, 0.0]
    assert p.impulse_n_s is None


def test_schedule_fires_each_push_once_and_sums_gusts():
    sched = DisturbanceSchedule(
        [
            Push(1.0005, 1, displacement_m=(0.5, 0, 0)),
            Push(0.25, 2, impulse_n_s=(0, 1, 0)),
            Gust(2.0, 1.0, (1.0, 0.0, 0.0), vehicle_id=1),
            Gust(2.5, 1.0, (0.0, 2.0, 0.0)),
        ]
    )
    fired = []
    dt = 0.001
    for k in range(4000):
        fired += [(k, p.vehicle_id) for p in sched.pushes_between(k * dt, (k + 1) * dt)]
    assert fired == [(250, 2), (1000, 1)]
    ids = [1, 2, 3]
    assert sched.gust_force_n(1.9, ids).tolist() == [[0, 0, 0]] * 3
    assert sched.gust_force_n(2.2, ids).tolist() == [[1, 0, 0], [0, 0, 0], [0, 0, 0]]
    assert sched.gust_force_n(2.7, ids).tolist() == [[1, 2, 0], [0, 2, 0], [0, 2, 0]]
    assert sched.gust_force_n(3.0, ids).tolist() == [[0, 2, 0]] * 3  # the first ended at 3.0 (half-open)
    assert sched.gust_force_n(3.5, ids).tolist() == [[0, 0, 0]] * 3
    assert sched.force_at(2.7, 1).tolist() == [1, 2, 0]
    assert sched.gust_changes_s() == [2.0, 2.5, 3.0, 3.5]
    assert not DisturbanceSchedule()
    assert sched


def test_disturbances_from_config():
    sched = disturbances_from_config(
        [
            {"kind": "push", "t_s": 20.0, "vehicle_id": 1, "displacement_m": [1.5, 0, 0]},
            {"kind": "gust", "t_start_s": 5, "duration_s": 2, "force_n": [0, 0.5, 0]},
        ]
    )
    assert len(sched.pushes) == 1 and len(sched.gusts) == 1
    assert sched.gusts[0].vehicle_id is None


@pytest.mark.parametrize(
    ("cfg", "msg"),
    [
        ({"kind": "push"}, "must be a list"),
        ([{"kind": "shove"}], r"disturbances\[0\]\.kind"),
        ([{"kind": "push", "t_s": 1}], r"disturbances\[0\].*vehicle_id"),
        ([{"kind": "push", "t_s": 1, "vehicle_id": 1, "force": 2}], "unknown key.*force"),
        (
            [
                {"kind": "gust", "t_start_s": 0, "duration_s": 1, "force_n": [0, 0, 1]},
                {"kind": "gust", "t_start_s": 0},
            ],
            r"disturbances\[1\].*duration_s",
        ),
        (
            [{"kind": "gust", "t_start_s": 0, "duration_s": -1, "force_n": [0, 0, 1]}],
            r"disturbances\[0\]: gust duration",
        ),
        ([{"kind": "push", "t_s": "soon", "vehicle_id": 1, "displacement_m": [1, 0]}], "t_s"),
    ],
)
def test_disturbance_config_errors_name_entry_and_key(cfg, msg):
    with pytest.raises(ValueError, match=msg):
        disturbances_from_config(cfg)


def test_push_towards_a_neighbour():
    from sim.disturbances import Push, disturbances_from_config

    p = Push(5.0, 1, towards_vehicle_id=2, distance_m=1.5)
    np.testing.assert_allclose(p.displacement_towards([0.0, 0.0, 1.5], [3.0, 4.0, 1.5]), [0.9, 1.2, 0.0])
    np.testing.assert_allclose(p.displacement_towards([1.0, 1.0, 1.0], [1.0, 1.0, 2.0]), [0.0, 0.0, 0.0])
    (q,) = disturbances_from_config(
        [{"kind": "push", "t_s": 1, "vehicle_id": 2, "towards_vehicle_id": 1, "distance_m": 1.0}]
    ).pushes_between(0.0, 2.0)
    assert q.towards_vehicle_id == 1 and q.distance_m == 1.0
    with pytest.raises(ValueError, match="both towards_vehicle_id and distance_m"):
        Push(1.0, 1, towards_vehicle_id=2)
    with pytest.raises(ValueError, match="another vehicle"):
        Push(1.0, 1, towards_vehicle_id=1, distance_m=1.0)
    with pytest.raises(ValueError, match="needs displacement_m"):
        Push(1.0, 1)
