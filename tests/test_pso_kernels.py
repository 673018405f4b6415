"""The compiled PSO kernel and the NumPy reference kernel run the same algorithm."""

from __future__ import annotations

import numpy as np
import pytest

from flightd.planning.pso import KERNELS, DistanceCost, SwarmSettings, SwarmSolver, stream
from flightd.planning.surround import PlannerParams, SurroundPlanner, planner_param_violations

needs_c = pytest.mark.skipif("c" not in KERNELS, reason="the compiled kernel was not built (no C compiler)")


def random_cost(rng: np.random.Generator) -> DistanceCost:
    m = int(rng.integers(1, 12))
    mb = int(rng.integers(0, m + 1))
    return DistanceCost(
        rng.normal(size=m) + 1j * rng.normal(size=m),
        np.abs(rng.normal(size=mb)),
        np.abs(rng.normal(size=mb)),
        np.abs(rng.normal(size=m)) * rng.choice([0.0, 0.3]),
        float(rng.normal()),
    )


@needs_c
@pytest.mark.parametrize("seed", range(25))
def test_c_and_numpy_kernels_agree(seed):
    rng = np.random.default_rng(seed)
    cost = random_cost(rng)
    h_max = float(rng.choice([0.025, 0.5, 3.0]))
    seeds = [complex(*rng.normal(size=2) * h_max)] if seed % 2 else []
    settings = SwarmSettings(particles=int(rng.integers(2, 60)), iterations=int(rng.integers(1, 40)))
    c = SwarmSolver(settings, np.random.default_rng(seed), kernel="c")
    n = SwarmSolver(settings, np.random.default_rng(seed), kernel="numpy")
    for _ in range(3):  # several calls: the RNG streams must stay in step
        hc, fc = c.minimize(cost, h_max, seeds)
        hn, fn = n.minimize(cost, h_max, seeds)
        assert abs(hc - hn) < 1e-9
        assert fc == pytest.approx(fn, abs=1e-9)
        assert fc == pytest.approx(float(cost.values(np.array([hc]))[0]), abs=1e-9)
        assert abs(hc.real) <= h_max and abs(hc.imag) <= h_max


@needs_c
def test_planner_output_is_the_same_with_either_kernel():
    peers = {2: (0.05, 1.52), 3: (-1.5, -0.02), 4: (0.02, -1.49)}
    a = SurroundPlanner(PlannerParams(pso_kernel="c"), 1)
    b = SurroundPlanner(PlannerParams(pso_kernel="numpy"), 1)
    own = np.array([1.45, 0.08, 1.5])
    for _ in range(20):
        oa = a.plan(own, (0.0, 0.0), peers)
        ob = b.plan(own, (0.0, 0.0), peers)
        np.testing.assert_allclose(oa.p_d_m, ob.p_d_m, atol=1e-9)
        own = oa.p_d_m


def test_kernel_choice_is_validated():
    assert any("pso_kernel" in v for v in planner_param_violations(PlannerParams(pso_kernel="gpu")))
    with pytest.raises(ValueError, match="kernel"):
        SwarmSolver(SwarmSettings(), np.random.default_rng(0), kernel="gpu")


@needs_c
def test_c_kernel_rejects_malformed_buffers():
    from flightd.planning import _pso_c

    z = np.zeros(2)
    with pytest.raises(ValueError, match="wa"):
        _pso_c.minimize(z, np.zeros(1), np.zeros(1), np.zeros(3), 7, [], 1.0, 4, 2, 0.7, 1.5, 1.5)
    with pytest.raises(TypeError, match="float64"):
        _pso_c.minimize(
            np.zeros(2, np.float32), np.zeros(1), np.zeros(1), np.zeros(1), 7, [], 1.0, 4, 5, 0.7, 1.5, 1.5
        )
    with pytest.raises(ValueError, match="particles"):
        _pso_c.minimize(z, np.zeros(1), np.zeros(1), np.zeros(1), 7, [], 1.0, 1, 5, 0.7, 1.5, 1.5)
    with pytest.raises(TypeError, match="seeds"):
        _pso_c.minimize(z, np.zeros(1), np.zeros(1), np.zeros(1), 7, 3.0, 1.0, 4, 5, 0.7, 1.5, 1.5)
    with pytest.raises(TypeError):
        _pso_c.minimize(z, np.zeros(1), np.zeros(1), np.zeros(1), 7, ["x"], 1.0, 4, 5, 0.7, 1.5, 1.5)


def test_stream_is_splitmix64_of_the_key():
    # reference: splitmix64 written with Python integers (mod 2**64), two 32-bit halves per word
    mask = (1 << 64) - 1

    def ref(key, i):
        z = (key + (i // 2 + 1) * 0x9E3779B97F4A7C15) & mask
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        z ^= z >> 31
        return ((z >> 32) if i % 2 == 0 else (z & 0xFFFFFFFF)) * 2.0**-32

    for key in (0, 1, 0x9E3779B97F4A7C15, mask):
        for n in (50, 7):
            u = stream(key, n)
            assert u.tolist() == [ref(key, i) for i in range(n)]
            assert np.all((u >= 0) & (u < 1))
    # uniform enough for the swarm: mean and spread of a long stream
    u = stream(12345, 200_000)
    assert abs(u.mean() - 0.5) < 0.005 and abs(u.std() - (1 / 12) ** 0.5) < 0.005


@needs_c
def test_c_kernel_reads_the_same_stream():
    # one particle row, one iteration, no cost rows that matter: the result is the clipped initial
    # particle with the lower cost, so the kernels must agree on the initial factors exactly
    cost = DistanceCost(np.array([0.3 + 0.2j]), np.zeros(0), np.zeros(0), np.array([1.0]))
    c = SwarmSolver(SwarmSettings(particles=2, iterations=1), np.random.default_rng(3), kernel="c")
    n = SwarmSolver(SwarmSettings(particles=2, iterations=1), np.random.default_rng(3), kernel="numpy")
    for _ in range(5):
        (hc, fc), (hn, fn) = c.minimize(cost, 1.0), n.minimize(cost, 1.0)
        assert hc == hn  # positions come from the stream alone: bit for bit
        assert fc == pytest.approx(fn, abs=1e-12)  # sqrt in C, hypot in NumPy
