"""Surround planner (eqs. 21-25): validation, cost values, slots, bounds, reproducibility, and
kinematic formation behaviour (vehicles that move exactly to their reference each step)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.planning import (
    PlannerParams,
    SurroundPlanner,
    max_formation_size,
    planner_param_violations,
)

P = PlannerParams()


def _spread_starts(rng, n, lim=4.0, min_sep=1.3):
    """n random xy points in [-lim, lim]^2, pairwise >= min_sep apart and >= 0.3 m from the origin."""
    pts = []
    while len(pts) < n:
        p = rng.uniform(-lim, lim, 2)
        if np.hypot(*p) > 0.3 and all(np.hypot(*(p - q)) >= min_sep for q in pts):
            pts.append(p)
    return np.array(pts)


def kinematic_run(starts, steps, params=P, target=lambda k: (np.zeros(2), np.zeros(2)), noise_m=0.0, seed=0):
    """Point vehicles that land exactly on p_d every planning step (optional position noise).

    Returns positions (steps + 1, n, 2), target positions (steps + 1, 2) and the last outputs."""
    rng = np.random.default_rng(seed)
    n = len(starts)
    planners = [SurroundPlanner(params, i + 1) for i in range(n)]
    pos = np.array(starts, dtype=float)
    hist = [pos.copy()]
    tgt = [target(0)[0]]
    outs = []
    for k in range(steps):
        tp, tv = target(k)
        outs = [
            planners[i].plan(pos[i], tp, {j + 1: pos[j] for j in range(n) if j != i}, target_v_m_s=tv)
            for i in range(n)
        ]
        pos = np.array([o.p_d_m[:2] for o in outs]) + rng.normal(0.0, noise_m, (n, 2)) * (noise_m > 0)
        hist.append(pos.copy())
        tgt.append(target(k + 1)[0])
    return np.array(hist), np.array(tgt), outs


def _bearings(hist, tgt):
    rel = hist - tgt[:, None, :]
    return np.unwrap(np.arctan2(rel[..., 1], rel[..., 0]), axis=0), np.hypot(rel[..., 0], rel[..., 1])


def _gaps(hist_k, tgt_k):
    rel = hist_k - tgt_k
    a = np.sort(np.mod(np.arctan2(rel[:, 1], rel[:, 0]), 2 * np.pi))
    return np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))


# ---- parameter validation ------------------------------------------------------------------


def test_defaults_are_valid():
    assert planner_param_violations(P) == []


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"target_distance_m": -1.0}, "target_distance_m"),
        ({"target_distance_m": float("nan")}, "target_distance_m"),
        ({"altitude_m": 0.0}, "altitude_m"),
        ({"safety_distance_m": 0.0}, "safety_distance_m"),
        ({"gamma": -0.2}, "gamma"),
        ({"tie_break": -0.1}, "tie_break"),
        ({"period_s": 0.0}, "period_s"),
        ({"max_speed_m_s": float("inf")}, "max_speed_m_s"),
        ({"particles": 1}, "particles"),
        ({"particles": 4.5}, "particles"),
        ({"iterations": True}, "iterations"),
        ({"inertia": 1.0}, "inertia"),
        ({"seed": -3}, "seed"),
        ({"spacing_mode": "ring"}, "spacing_mode"),
        ({"slot_gain": 0.0}, "slot_gain"),
        ({"target_feedforward": "yes"}, "target_feedforward"),
        ({"circling_rate_rad_s": 1.0}, "circling speed"),
        ({"target_distance_m": 0.5}, "2*target_distance_m"),
        ({"reference_leash_m": -0.1}, "reference_leash_m"),
    ],
)
def test_bad_values_are_named(change, field):
    bad = dataclasses.replace(P, **change)
    msgs = planner_param_violations(bad)
    assert msgs, f"{change} accepted"
    assert any(field in m for m in msgs), msgs
    with pytest.raises(ValueError, match="planner parameters"):
        SurroundPlanner(bad, 1)


def test_bad_vehicle_id():
    with pytest.raises(ValueError, match="vehicle_id"):
        SurroundPlanner(P, "one")
    with pytest.raises(ValueError, match="vehicle_id"):
        SurroundPlanner(P, True)


def test_max_formation_size():
    # ring spacing 2 r sin(pi/n) must exceed c + margin = 1.1 m: with r = 1.5, n = 8 is the last
    assert P.spacing_m(8) > 1.1 > P.spacing_m(9)
    assert max_formation_size(P) == 8
    assert max_formation_size(dataclasses.replace(P, target_distance_m=8.0)) >= 32


# ---- input rejection -------------------------------------------------------------------------

NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    ("args", "kwargs", "what"),
    [
        (((NAN, 0.0), (0, 0), {}), {}, "own position"),
        (((1.0, 0.0), (INF, 0), {}), {}, "target position"),
        (((1.0, 0.0), (0, 0), {2: (NAN, 1.0)}), {}, "peer 2"),
        (((1.0, 0.0), (0, 0), {2: (1.0,)}), {}, "peer 2"),
        (((1.0, 0.0), (0, 0), {1: (3.0, 0.0)}), {}, "own id"),
        (((1.0, 0.0), (0, 0), {"2": (3.0, 0.0)}), {}, "not an integer"),
        (((1.0, 0.0), (0, 0), [(3.0, 0.0)]), {}, "map vehicle id"),
        (((1.0, 0.0), (0, 0), {}), {"obstacles_xy": [(0.0, INF)]}, "obstacle 0"),
        (((1.0, 0.0), (0, 0), {}), {"target_v_m_s": (NAN, 0.0)}, "target velocity"),
        ((("a", "b"), (0, 0), {}), {}, "own position"),
        (((1.0, 2.0, 3.0, 4.0), (0, 0), {}), {}, "own position"),
    ],
)
def test_non_finite_or_malformed_input_raises(args, kwargs, what):
    planner = SurroundPlanner(P, 1)
    with pytest.raises(ValueError, match=what):
        planner.plan(*args, **kwargs)
    # the planner still works afterwards
    out = planner.plan((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)})
    assert np.all(np.isfinite(out.p_d_m))


# ---- cost function: known values ----------------------------------------------------------------


def test_cost_known_values_slot_mode():
    prm = dataclasses.replace(P, circling_rate_rad_s=0.0)  # η = 0
    planner = SurroundPlanner(prm, 1)
    cost, info = planner.build_cost((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)})
    assert info["ring"] == (2,)
    assert info["eta"] == 0j
    # perfect formation: every term is zero at h = 0
    assert cost.values(0j) == pytest.approx(0.0, abs=1e-12)
    # h = 0.02 east: target term ρ 0.02, slot term 0.5 * 0.02, tie-break 0.1 * 0.02
    assert cost.values(0.02 + 0j) == pytest.approx(0.02 * (1.0 + 0.5 + 0.1))
    # h = 0.02 north: target |sqrt(1.5² + 0.02²) - 1.5|, slot 0.5 * 0.02, tie-break 0.1 * 0.02
    expect = (math.hypot(1.5, 0.02) - 1.5) + 0.5 * 0.02 + 0.1 * 0.02
    assert cost.values(0.02j) == pytest.approx(expect)


def test_cost_known_values_chord_mode_eq21():
    prm = dataclasses.replace(P, circling_rate_rad_s=0.0, spacing_mode="chord")
    planner = SurroundPlanner(prm, 1)
    cost, _ = planner.build_cost((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)})
    h = 0.01j
    a12 = 1.0 + math.exp((1.0 - 3.0) / 0.2)
    expect = (math.hypot(1.5, 0.01) - 1.5) + a12 * (math.hypot(3.0, 0.01) - 3.0) + 0.1 * 0.01
    assert cost.values(h) == pytest.approx(expect, rel=1e-9)


def test_collision_hinge_enters_only_near_and_for_obstacles():
    planner = SurroundPlanner(P, 1)
    far, _ = planner.build_cost((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)})
    near, _ = planner.build_cost((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)}, obstacles_xy=[(2.6, 0.0)])
    assert near.rows == far.rows + 1  # one hinge row (residual + distance on one centre)
    # at h = 0 the obstacle is 1.1 m away = guard: hinge zero; 0.02 towards it costs κ a 0.02
    d0 = float(near.values(0j) - far.values(0j))
    assert d0 == pytest.approx(0.0, abs=1e-12)
    kappa = 10.0 * (1.0 + math.exp((1.0 - 1.1) / 0.2))
    d1 = float(near.values(0.02 + 0j) - far.values(0.02 + 0j))
    assert d1 == pytest.approx(kappa * 0.02, rel=1e-9)


def test_eta_direction_and_omega():
    out = SurroundPlanner(P, 1).plan((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)})
    # perfect formation: ω_i = ω_d r T, tangential, counter-clockwise (east vehicle moves north)
    assert out.omega_step_m == pytest.approx(0.3 * 1.5 * 0.05)
    assert out.eta_m[0] == pytest.approx(0.0, abs=1e-12)
    assert out.eta_m[1] == pytest.approx(0.0225)
    assert out.h_m[1] > 0.015
    cw = SurroundPlanner(dataclasses.replace(P, circling_rate_rad_s=-0.3), 1)
    assert cw.plan((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)}).eta_m[1] == pytest.approx(-0.0225)
    # formation error shrinks ω exponentially (eq. 23)
    off = SurroundPlanner(P, 1).plan((2.0, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)})
    assert off.omega_step_m == pytest.approx(0.0225 * math.exp(-0.5))


def test_output_fields():
    out = SurroundPlanner(P, 3).plan((0.0, 2.0, 1.2), (0.0, 0.0, 0.0), {1: (1.0, -1.0), 2: (-1.0, -1.0)})
    assert out.p_d_m.shape == (3,)
    assert out.p_d_m[2] == P.altitude_m
    assert out.v_d_m_s[2] == 0.0
    assert out.v_d_m_s[:2] == pytest.approx(out.h_m / P.period_s)
    assert out.p_d_m[:2] == pytest.approx(np.array([0.0, 2.0]) + out.h_m)
    # yaw faces the target from the reference position
    assert out.yaw_rad == pytest.approx(math.atan2(-out.p_d_m[1], -out.p_d_m[0]))
    assert out.n_vehicles == 3
    assert out.spacing_m == pytest.approx(2 * 1.5 * math.sin(math.pi / 3))
    assert math.isfinite(out.cost)


# ---- slot assignment -----------------------------------------------------------------------------


def test_ring_neighbours_follow_angular_order_and_agree():
    # bearings 10°, 100°, 200°, 300° with shuffled ids
    ids = [7, 2, 9, 4]
    angles = np.radians([10.0, 100.0, 200.0, 300.0])
    pos = {vid: (2.0 * math.cos(a), 2.0 * math.sin(a)) for vid, a in zip(ids, angles, strict=True)}
    ring = {}
    for vid in ids:
        planner = SurroundPlanner(P, vid)
        _, info = planner.build_cost(pos[vid], (0.0, 0.0), {j: pos[j] for j in ids if j != vid})
        ring[vid] = info["ring"]
    assert ring == {7: (4, 2), 2: (7, 9), 9: (2, 4), 4: (9, 7)}
    for vid, (prev, nxt) in ring.items():  # consistent: my next has me as its previous
        assert ring[nxt][0] == vid and ring[prev][1] == vid


def test_ring_ties_broken_by_id():
    # two vehicles on the same bearing: order by id, every vehicle derives the same ring
    pos = {5: (1.0, 0.0), 3: (2.0, 0.0), 8: (-1.5, 0.0)}
    rings = {}
    for vid in pos:
        _, info = SurroundPlanner(P, vid).build_cost(pos[vid], (0, 0), {j: pos[j] for j in pos if j != vid})
        rings[vid] = info["ring"]
    assert rings == {3: (8, 5), 5: (3, 8), 8: (5, 3)}


# ---- bounds and reproducibility --------------------------------------------------------------------

coord = st.floats(-6.0, 6.0, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(
    own=st.tuples(coord, coord),
    tgt=st.tuples(coord, coord),
    peers=st.lists(st.tuples(coord, coord), min_size=0, max_size=5),
    vt=st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)),
)
def test_displacement_always_in_box(own, tgt, peers, vt):
    planner = SurroundPlanner(P, 1)
    hm = P.max_speed_m_s * P.period_s
    for _ in range(3):  # also with warm start and reference chain
        out = planner.plan(own, tgt, {j + 2: p for j, p in enumerate(peers)}, target_v_m_s=vt)
        assert np.all(np.abs(out.h_m) <= hm + 1e-12)
        assert np.all(np.abs(out.v_d_m_s[:2]) <= P.max_speed_m_s + 1e-9)
        assert np.all(np.isfinite(out.p_d_m)) and math.isfinite(out.yaw_rad)


def _sequence(planner, k=15):
    pos = {1: np.array([2.0, 0.3]), 2: np.array([-1.0, 1.0]), 3: np.array([0.2, -2.5])}
    outs = []
    for _ in range(k):
        me = planner.vehicle_id
        o = planner.plan(pos[me], (0, 0), {j: p for j, p in pos.items() if j != me})
        outs.append((o.p_d_m.tolist(), o.yaw_rad, o.cost))
        pos[me] = o.p_d_m[:2]
    return outs


def test_same_seed_same_outputs_reset_repeats():
    a, b = SurroundPlanner(P, 1), SurroundPlanner(P, 1)
    sa, sb = _sequence(a), _sequence(b)
    assert sa == sb
    a.reset()
    assert _sequence(a) == sa
    other = SurroundPlanner(dataclasses.replace(P, seed=5), 1)
    assert _sequence(other) != sa


# ---- kinematic formation behaviour -----------------------------------------------------------------


@pytest.mark.parametrize(("n", "seed"), [(2, 11), (2, 12), (3, 11), (4, 12), (5, 11), (6, 12), (8, 11)])
def test_symmetric_circling_from_any_start_kinematic(n, seed):
    starts = _spread_starts(np.random.default_rng(seed), n)
    steps = 600  # 30 s of planning at 20 Hz
    hist, tgt, _ = kinematic_run(starts, steps)
    ang, dist = _bearings(hist, tgt)
    last = slice(steps - 100, steps + 1)  # final 5 s
    assert np.abs(dist[last] - 1.5).max() < 0.01
    gaps = np.array([_gaps(hist[k], tgt[k]) for k in range(steps - 100, steps + 1)])
    assert np.degrees(np.abs(gaps - 2 * np.pi / n)).max() < 1.0
    rate = (ang[-1] - ang[steps - 100]) / (100 * P.period_s)
    assert rate == pytest.approx(np.full(n, 0.3), rel=0.02)
    # collision: every pair that got farther apart than c never comes closer than c again
    d = np.linalg.norm(hist[:, :, None] - hist[:, None, :], axis=-1)
    for i in range(n):
        for j in range(i):
            sep = d[:, i, j]
            above = np.nonzero(sep > 1.0)[0]
            assert above.size and sep[above[0] :].min() >= 1.0


def test_paper_form_needs_the_tie_break():
    """docs/paper.md (departures): eq. 21 as printed (chord spacing, f = |.|) does not circle two
    vehicles with a little position noise; the tie-break λ = 0.1 restores it.
    The default slot form circles either way."""

    def rate(**kw):
        prm = dataclasses.replace(P, reference_leash_m=0.0, **kw)
        hist, tgt, _ = kinematic_run([(1.5, 0.0), (-1.5, 0.0)], 600, prm, noise_m=0.005, seed=5)
        ang, _ = _bearings(hist, tgt)
        return (ang[-1] - ang[0]) / (600 * P.period_s)

    assert np.all(np.abs(rate(spacing_mode="chord", tie_break=0.0)) < 0.1)
    assert rate(spacing_mode="chord", tie_break=0.1) == pytest.approx([0.3, 0.3], rel=0.05)
    assert rate(spacing_mode="slot", tie_break=0.0) == pytest.approx([0.3, 0.3], rel=0.05)


def test_formation_reforms_when_a_peer_is_dropped():
    hist, tgt, _ = kinematic_run(_spread_starts(np.random.default_rng(3), 3), 600)
    assert np.degrees(np.abs(_gaps(hist[-1], tgt[-1]) - 2 * np.pi / 3)).max() < 1.0
    # vehicle 3 is lost: the other two plan with n = 2 and move to opposite sides
    pos = hist[-1][:2].copy()
    planners = [SurroundPlanner(P, 1), SurroundPlanner(P, 2)]
    for _ in range(400):
        outs = [planners[i].plan(pos[i], (0, 0), {2 - i: pos[1 - i]}) for i in range(2)]
        pos = np.array([o.p_d_m[:2] for o in outs])
    assert outs[0].n_vehicles == 2
    assert outs[0].spacing_m == pytest.approx(3.0)
    assert np.degrees(abs(_gaps(pos, np.zeros(2))[0] - np.pi)) < 1.0


def test_obstacle_on_the_circle_is_never_approached():
    # a lost peer's last position on the formation circle: a collision term, not a formation member
    lost = np.array([0.0, 1.5])
    pos = np.array([[1.5, 0.0], [-1.5, 0.0]])
    planners = [SurroundPlanner(P, 1), SurroundPlanner(P, 2)]
    closest = np.inf
    for _ in range(600):
        outs = [planners[i].plan(pos[i], (0, 0), {2 - i: pos[1 - i]}, obstacles_xy=[lost]) for i in range(2)]
        pos = np.array([o.p_d_m[:2] for o in outs])
        closest = min(closest, np.linalg.norm(pos - lost, axis=1).min())
    assert outs[0].n_vehicles == 2  # not counted in the formation
    assert closest >= 1.0
    assert closest < 1.3  # it did get in the way (the pair circled up to it)


def test_moving_target_followed_with_feedforward():
    def target(k):
        t = k * P.period_s
        return np.array([0.3 * t, 0.0]), np.array([0.3, 0.0])

    hist, tgt, outs = kinematic_run([(1.5, 0.0), (-1.5, 0.0), (0.0, 1.5)], 600, target=target)
    _, dist = _bearings(hist, tgt)
    assert np.abs(dist[300:] - 1.5).max() < 0.02
    gaps = np.array([_gaps(hist[k], tgt[k]) for k in range(300, 601)])
    assert np.degrees(np.abs(gaps - 2 * np.pi / 3)).max() < 1.0
    # circling yields to following: η capped at h_max - 1.5 |v_T T|
    assert abs(outs[0].omega_step_m) <= 0.025 - 1.5 * 0.015 + 1e-12


def test_collision_lookahead_along_own_velocity():
    planner = SurroundPlanner(P, 1)
    obstacle = [(2.9, 0.0)]  # 1.4 m east of the vehicle: outside the plain hinge's reach
    still, _ = planner.build_cost((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)}, obstacles_xy=obstacle)
    away, _ = planner.build_cost(
        (1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)}, obstacles_xy=obstacle, own_v_m_s=(-0.5, 0.0)
    )
    towards, _ = planner.build_cost(
        (1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)}, obstacles_xy=obstacle, own_v_m_s=(0.5, 0.0)
    )
    assert still.rows == away.rows == towards.rows - 1
    # flying at it at 0.5 m/s widens the hinge to c + margin + 1 s * 0.5 m/s = 1.6 m
    # residual rows: target, hinge, speed disc (then the plain rows: slot, tie-break)
    assert towards.d_m[1] == pytest.approx(1.6)
    assert towards.d_m[2] == pytest.approx(P.h_max_m)
    with pytest.raises(ValueError, match="own velocity"):
        planner.build_cost((1.5, 0.0), (0.0, 0.0), {}, own_v_m_s=(float("nan"), 0.0))


def test_reference_chain_on_a_leash():
    planner = SurroundPlanner(P, 1)
    first = planner.plan((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)})
    # the vehicle lags its reference by 2 cm: the next step starts from the reference
    lagging = first.p_d_m[:2] - np.array([0.0, 0.02])
    second = planner.plan(lagging, (0.0, 0.0), {2: (-1.5, 0.0)})
    assert second.p_d_m[:2] == pytest.approx(first.p_d_m[:2] + second.h_m)
    # pushed 1 m away: the base is pulled onto the 0.3 m leash towards the vehicle
    pushed = np.array([0.5, 0.0])
    third = planner.plan(pushed, (0.0, 0.0), {2: (-1.5, 0.0)})
    base = third.p_d_m[:2] - third.h_m
    assert np.linalg.norm(base - pushed) == pytest.approx(0.3)
    # leash 0 is eq. 25 as printed: p_d = p_i + h
    plain = SurroundPlanner(dataclasses.replace(P, reference_leash_m=0.0), 1)
    plain.plan((1.5, 0.0), (0.0, 0.0), {2: (-1.5, 0.0)})
    out = plain.plan(lagging, (0.0, 0.0), {2: (-1.5, 0.0)})
    assert out.p_d_m[:2] == pytest.approx(lagging + out.h_m)


def test_radial_trim_cancels_a_steady_outward_lag():
    # a vehicle that always flies 6 cm outside its reference (eq. 5 on a circle): the reference
    # circle is trimmed in until the vehicle itself is on d_iT, and the angular rate stays ω_d
    planner = SurroundPlanner(P, 1)
    own = np.array([1.56, 0.0])
    angles = []
    for _ in range(1500):
        out = planner.plan(own, (0.0, 0.0), {})
        ref = out.p_d_m[:2]
        own = ref * (np.linalg.norm(ref) + 0.06) / np.linalg.norm(ref)
        angles.append(math.atan2(own[1], own[0]))
    assert np.linalg.norm(own) == pytest.approx(1.5, abs=0.005)
    assert np.linalg.norm(ref) == pytest.approx(1.44, abs=0.005)
    rate = np.diff(np.unwrap(angles[-200:])).mean() / P.period_s
    assert rate == pytest.approx(0.3, rel=0.02)
    off = SurroundPlanner(dataclasses.replace(P, radial_trim_gain=0.0), 1)
    own = np.array([1.56, 0.0])
    for _ in range(300):
        ref = off.plan(own, (0.0, 0.0), {}).p_d_m[:2]
        own = ref * (np.linalg.norm(ref) + 0.06) / np.linalg.norm(ref)
    assert np.linalg.norm(own) == pytest.approx(1.56, abs=0.005)


def test_rejected_call_leaves_no_trace():
    a, b = SurroundPlanner(P, 1), SurroundPlanner(P, 1)
    seq = [((1.56, 0.0), {2: (-1.5, 0.0)}), ((1.55, 0.02), {2: (-1.5, -0.01)})]
    for own, peers in seq:
        a.plan(own, (0, 0), peers)
        with pytest.raises(ValueError):
            b.plan(own, (0, 0), {2: (float("nan"), 0.0)})
        b.plan(own, (0, 0), peers)
    oa = a.plan((1.54, 0.03), (0, 0), {2: (-1.5, -0.02)})
    ob = b.plan((1.54, 0.03), (0, 0), {2: (-1.5, -0.02)})
    assert oa.p_d_m.tolist() == ob.p_d_m.tolist() and oa.cost == ob.cost and oa.yaw_rad == ob.yaw_rad
