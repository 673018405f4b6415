"""Many peers are validated in one NumPy conversion; the result is bit for bit the per-peer
one, and a bad peer among many is still named."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.planning.surround import PlannerParams, SurroundPlanner, _many_xy, _xy


def test_many_xy_is_xy_bit_for_bit():
    rng = np.random.default_rng(5)
    vals = [tuple(rng.normal(size=3) * 3) for _ in range(10)] + [(-0.0, 0.0, 1.0), [0.0, -0.0]]
    vals[3] = np.array(vals[3])
    got = _many_xy(vals[:-1])  # same lengths
    want = [_xy(v, "p") for v in vals[:-1]]
    assert [(z.real, z.imag) for z in got] == [(z.real, z.imag) for z in want]
    assert [math.copysign(1.0, z.real) for z in got] == [math.copysign(1.0, z.real) for z in want]
    assert _many_xy([(1.0, 2.0), (1.0, 2.0, 3.0)]) is None  # ragged: the caller checks one by one
    assert _many_xy([(1.0, math.nan)]) is None
    assert _many_xy([("a", "b")]) is None


def test_a_bad_peer_among_many_is_named():
    planner = SurroundPlanner(PlannerParams(), 1)
    peers = {k: (2.0 * math.cos(k), 2.0 * math.sin(k)) for k in range(2, 12)}
    ok = planner.plan((1.5, 0.0), (0.0, 0.0), peers)
    assert ok.n_vehicles == 11
    peers[7] = (math.nan, 1.0)
    with pytest.raises(ValueError, match="peer 7"):
        planner.plan((1.5, 0.0), (0.0, 0.0), peers)
    peers[7] = (1.0,)
    with pytest.raises(ValueError, match="peer 7"):
        planner.plan((1.5, 0.0), (0.0, 0.0), peers)


def test_many_peers_plan_as_arrays_or_lists_alike():
    peers = {k: (2.5 * math.cos(0.6 * k), 2.5 * math.sin(0.6 * k), 1.5) for k in range(2, 10)}
    a = SurroundPlanner(PlannerParams(), 1)
    b = SurroundPlanner(PlannerParams(), 1)
    for _ in range(5):
        oa = a.plan((1.5, 0.1), (0.0, 0.0), {k: np.array(v) for k, v in peers.items()})
        ob = b.plan((1.5, 0.1), (0.0, 0.0), {k: list(v) for k, v in peers.items()})
        assert oa.p_d_m.tolist() == ob.p_d_m.tolist()
