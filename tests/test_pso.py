"""The PSO kernel: structured cost values, box bounds, reproducibility, optimality."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.planning.pso import DistanceCost, SwarmSettings, SwarmSolver


def _grid_min(cost: DistanceCost, h_max: float, k: int = 401) -> tuple[complex, float]:
    g = np.linspace(-h_max, h_max, k)
    hh = g[:, None] + 1j * g[None, :]
    v = cost.values(hh)
    i = np.unravel_index(int(np.argmin(v)), v.shape)
    return complex(hh[i]), float(v[i])


def test_cost_known_values():
    # one residual row (|‖c-h‖ - 1|, weight 2), one plain distance row (‖c'-h‖, weight 0.5), const 3
    cost = DistanceCost(centres=[3.0 + 4.0j, 1.0j], d_m=[1.0], wb=[2.0], wa=[0.0, 0.5], const=3.0)
    # h = 0: 2 * |5 - 1| + 0.5 * 1 + 3 = 11.5
    assert cost.values(0j) == pytest.approx(11.5)
    # h = 3: ‖4j‖ = 4 -> 2*3; ‖1j - 3‖ = sqrt(10) -> 0.5 sqrt(10); + 3
    assert cost.values(3.0 + 0j) == pytest.approx(6.0 + 0.5 * math.sqrt(10.0) + 3.0)
    # the pyswarms-style call takes (P, 2) reals
    vals = cost(np.array([[0.0, 0.0], [3.0, 0.0]]))
    assert vals.shape == (2,)
    assert vals == pytest.approx([11.5, 9.0 + 0.5 * math.sqrt(10.0)])


def test_cost_hinge_identity():
    # hinge κ max(0, s - δ) written as κ/2 (|δ - s| - (δ - s)): the planner's collision rows
    kappa, s = 7.0, 1.1
    cost = DistanceCost(centres=[0j], d_m=[s], wb=[kappa / 2], wa=[-kappa / 2], const=kappa * s / 2)
    for delta in (0.0, 0.3, 1.0, 1.1, 1.5, 4.0):
        assert cost.values(complex(delta, 0.0)) == pytest.approx(kappa * max(0.0, s - delta), abs=1e-12)


def test_cost_rejects_inconsistent_shapes():
    with pytest.raises(ValueError, match="disagree"):
        DistanceCost(centres=[0j, 1j], d_m=[1.0], wb=[1.0, 2.0], wa=[0.0, 0.0])
    with pytest.raises(ValueError, match="disagree"):
        DistanceCost(centres=[], d_m=[], wb=[], wa=[])


def test_solver_rejects_bad_settings():
    with pytest.raises(ValueError, match="particles"):
        SwarmSolver(SwarmSettings(particles=1), np.random.default_rng(0))
    with pytest.raises(ValueError, match="iteration"):
        SwarmSolver(SwarmSettings(iterations=0), np.random.default_rng(0))


def test_finds_interior_minimum():
    # minimum of ‖h - (0.01 + 0.02j)‖ + |‖h - 2‖ - 2| is at 0.01 + 0.02j... inside the box
    target = 0.01 + 0.02j
    cost = DistanceCost(centres=[target, 2.0 + 0j], d_m=[2.0], wb=[0.1], wa=[1.0, 0.0])
    solver = SwarmSolver(SwarmSettings(), np.random.default_rng(1))
    h, val = solver.minimize(cost, 0.05)
    assert abs(h - target) < 2e-3
    assert val == pytest.approx(float(cost.values(h)))


def test_minimum_on_the_box_corner():
    # pulled far away to +x +y: the answer is the corner (h_max, h_max)
    cost = DistanceCost(centres=[10.0 + 10.0j], d_m=[], wb=[], wa=[1.0])
    solver = SwarmSolver(SwarmSettings(), np.random.default_rng(2))
    h, _ = solver.minimize(cost, 0.05)
    assert h.real == pytest.approx(0.05, abs=1e-9)
    assert h.imag == pytest.approx(0.05, abs=1e-9)


def test_same_seed_same_result_and_sequence():
    cost = DistanceCost(centres=[0.3 + 0.1j, -0.2 + 1.0j], d_m=[0.2, 1.0], wb=[1.0, 0.7], wa=[0.0, 0.1])
    a = SwarmSolver(SwarmSettings(), np.random.default_rng(42))
    b = SwarmSolver(SwarmSettings(), np.random.default_rng(42))
    seq_a = [a.minimize(cost, 0.05) for _ in range(5)]
    seq_b = [b.minimize(cost, 0.05) for _ in range(5)]
    assert seq_a == seq_b
    c = SwarmSolver(SwarmSettings(particles=5, iterations=2), np.random.default_rng(43))
    d = SwarmSolver(SwarmSettings(particles=5, iterations=2), np.random.default_rng(44))
    assert [c.minimize(cost, 0.05)[0] for _ in range(3)] != [d.minimize(cost, 0.05)[0] for _ in range(3)]


centres = st.complex_numbers(max_magnitude=3.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    c=st.lists(centres, min_size=1, max_size=6),
    data=st.data(),
    h_max=st.floats(0.001, 0.5),
    seed=st.integers(0, 2**32 - 1),
    warm=centres,
)
def test_result_in_box_and_never_worse_than_seeds(c, data, h_max, seed, warm):
    m = len(c)
    mb = data.draw(st.integers(0, m))
    d = data.draw(st.lists(st.floats(0.0, 3.0), min_size=mb, max_size=mb))
    wb = data.draw(st.lists(st.floats(0.0, 5.0), min_size=mb, max_size=mb))
    wa = data.draw(st.lists(st.floats(-1.0, 5.0), min_size=m, max_size=m))
    cost = DistanceCost(np.array(c), np.array(d), np.array(wb), np.array(wa))
    solver = SwarmSolver(SwarmSettings(particles=12, iterations=8), np.random.default_rng(seed))
    h, val = solver.minimize(cost, h_max, seeds=[warm])
    assert abs(h.real) <= h_max + 1e-12
    assert abs(h.imag) <= h_max + 1e-12
    assert val == pytest.approx(float(cost.values(h)), rel=1e-9, abs=1e-9)
    w = complex(min(max(warm.real, -h_max), h_max), min(max(warm.imag, -h_max), h_max))
    assert val <= float(cost.values(w)) + 1e-9


def test_close_to_grid_optimum_on_planner_like_costs():
    rng = np.random.default_rng(7)
    solver = SwarmSolver(SwarmSettings(), np.random.default_rng(8))
    worst = 0.0
    for _ in range(20):
        # target ring + slot attraction + tie-break, like one planning step
        ct = complex(*rng.uniform(-2, 2, 2))
        slot = complex(*rng.uniform(-0.1, 0.1, 2))
        cost = DistanceCost([ct, slot, 0.01j], [abs(ct) + rng.uniform(-0.1, 0.1)], [1.0], [0.0, 0.5, 0.1])
        _, best = _grid_min(cost, 0.025)
        _, val = solver.minimize(cost, 0.025)
        worst = max(worst, val - best)
    assert worst < 2e-3
