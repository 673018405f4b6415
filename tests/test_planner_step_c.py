"""The compiled planner step (flightd/planning/_pso_c.c) against the Python, bit for bit.

- ``_pso_c.minimize`` against :func:`flightd.planning.pso.minimize_reference` (the same PSO in
  plain Python): the same best, the same cost and the same final particles (positions, personal
  bests and their costs), floats by their bits, for random and adversarial rows.
- ``_pso_c.plan_step(..., rows_only=True)`` against :meth:`SurroundPlanner._begin`: the same cost
  rows, constant, radial trim and ingredients, over random formations, peers, obstacles,
  velocities, planner states and parameters, and inputs the C does not take (non-finite, huge,
  other types), where it must hand over to the Python (which raises or plans).
- Whole steps: planners with ``step="c"`` and ``step="python"`` (and the plain-Python PSO
  kernel) over sequences of steps: every ``PlanOutput`` field, the planner's state and the
  RNG's state after every step, a refused step (ValueError) leaving both alike.

Skipped where the extension is not built.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightd.planning import pso, surround
from flightd.planning.pso import DistanceCost, SwarmSettings, minimize_reference
from flightd.planning.surround import PlannerParams, SurroundPlanner

_pso_c = pso._pso_c
#: generated cases per property (``FLIGHTD_PLANNER_EXAMPLES=5000`` for a longer run)
EXAMPLES = int(os.environ.get("FLIGHTD_PLANNER_EXAMPLES", "400"))
pytestmark = pytest.mark.skipif(_pso_c is None, reason="the compiled planner step (_pso_c.c) is not built")


def _fbits(x: float):
    # every NaN alike: which NaN an operation with two NaN operands returns (the sign, the
    # payload) depends on the order of the operands the compiler picks, and means nothing
    return "nan" if x != x else struct.pack("<d", x)


def bits(v):
    """``v`` with every float replaced by its IEEE bits (complex: both parts), recursively."""
    if isinstance(v, float):
        return ("f", _fbits(v))
    if isinstance(v, complex):
        return ("c", _fbits(v.real), _fbits(v.imag))
    if isinstance(v, np.ndarray):
        if v.dtype.kind in "fc":
            return ("a", v.dtype.str, v.shape, [bits(x) for x in v.reshape(-1).tolist()])
        return ("a", v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, dict):
        return {k: bits(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return (type(v).__name__, [bits(x) for x in v])
    return (type(v).__name__, v)


def plan_bits(out) -> dict:
    return {f.name: bits(getattr(out, f.name)) for f in dataclasses.fields(out)}


def state_bits(p: SurroundPlanner):
    return bits(
        (p._last_h, p._ref, p._last_yaw, p._radial_trim, p._rng.bit_generator.state["state"]["state"])
    )


# ---- the PSO kernel against its plain-Python reference ----


def _random_rows(rng: random.Random, adversarial: bool) -> DistanceCost:
    m = rng.randint(1, 9)
    mb = rng.randint(0, m)

    def num(scale=1.0):
        if adversarial and rng.random() < 0.15:
            return rng.choice([math.inf, -math.inf, math.nan, 1e300, -1e300, 0.0, -0.0, 5e-324])
        return rng.gauss(0.0, scale)

    centres = [complex(num(2.0), num(2.0)) for _ in range(m)]
    d = [abs(num()) for _ in range(mb)]
    wb = [num() for _ in range(mb)]
    wa = [num() * rng.choice([0.0, 1.0]) for _ in range(m)]
    return DistanceCost.from_rows(centres, d, wb, wa, num())


@pytest.mark.parametrize("case", range(60))
def test_minimize_matches_the_reference_bit_for_bit(case):
    rng = random.Random(case)
    cost = _random_rows(rng, adversarial=case % 3 == 2)
    s = SwarmSettings(
        particles=rng.randint(2, 41),
        iterations=rng.randint(1, 31),
        inertia=rng.choice([0.7, 0.0, 0.95]),
        cognitive=rng.choice([1.5, 0.0, 2.3]),
        social=rng.choice([1.5, 0.0, 2.3]),
    )
    h = rng.choice([0.025, 0.5, 3.0])
    seeds = [complex(rng.gauss(0, 2 * h), rng.gauss(0, 2 * h)) for _ in range(rng.randint(0, 3))]
    if case % 5 == 4:
        seeds.append(complex(math.nan, math.inf))
    key = rng.getrandbits(64)
    out_c = np.zeros(7 * s.particles)
    out_py: list[float] = []
    hc, fc = _pso_c.minimize(
        cost.centres.view(np.float64),
        cost.d_m,
        cost.wb,
        cost.wa,
        key,
        seeds,
        h,
        s.particles,
        s.iterations,
        s.inertia,
        s.cognitive,
        s.social,
        out_c,
    )
    hp, fp = minimize_reference(cost, key, seeds, h, s, out_py)
    assert bits(hc) == bits(hp)
    assert bits(fc) == bits(fp)
    assert bits(out_c) == bits(np.array(out_py))


def test_the_solver_kernels_c_and_python_agree_bit_for_bit():
    rng = random.Random(7)
    cost = _random_rows(rng, adversarial=False)
    a = pso.SwarmSolver(SwarmSettings(), np.random.default_rng(3), kernel="c")
    b = pso.SwarmSolver(SwarmSettings(), np.random.default_rng(3), kernel="python")
    for _ in range(4):
        assert bits(a.minimize(cost, 0.025, [0.01j])) == bits(b.minimize(cost, 0.025, [0.01j]))


# ---- the cost rows ----

_FINITE = st.floats(-4.0, 4.0, allow_nan=False, width=64)
_ODD = st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 2e100, 0.0, -0.0, 1e-300])
_COORD = st.one_of(_FINITE, _FINITE, _FINITE, _FINITE, _FINITE, _FINITE, _ODD)


@st.composite
def _position(draw, three=None, coord=_COORD):
    n = draw(st.sampled_from([2, 3])) if three is None else (3 if three else 2)
    xs = [draw(coord) for _ in range(n)]
    kind = draw(st.integers(0, 29))
    if kind == 0:
        return np.array(xs)  # as the peer table holds them
    if kind == 1:
        # strided or (1, n): the Python takes them, the C hands them over
        return np.repeat(xs, 2)[::2] if draw(st.booleans()) else np.array([xs])
    return tuple(xs) if kind < 20 else list(xs)


@st.composite
def _scenario(draw):
    """A planner's parameters, state and one step's inputs; mostly plausible, sometimes not."""
    prm = PlannerParams(
        spacing_mode=draw(st.sampled_from(["slot", "chord"])),
        speed_bound=draw(st.sampled_from(["disc", "box"])),
        reference_leash_m=draw(st.sampled_from([0.3, 0.0, 5.0])),
        radial_trim_gain=draw(st.sampled_from([0.01, 0.0, 0.5])),
        target_feedforward=draw(st.booleans()),
        gamma=draw(st.sampled_from([0.2, 0.2, 1e-3])),  # 1e-3: math.exp overflows near a peer
        collision_lookahead_s=draw(st.sampled_from([1.0, 0.0])),
        slot_gain=draw(st.sampled_from([0.03, 1.0])),
        particles=draw(st.sampled_from([40, 2, 3])),
        iterations=draw(st.sampled_from([30, 1, 5])),
    )
    vid = draw(st.integers(0, 6))
    plausible = draw(st.integers(0, 3)) > 0
    coord = _FINITE if plausible else _COORD
    own = draw(_position(coord=coord))
    target = draw(st.one_of(_position(coord=coord), st.just(own)))  # the target on the vehicle
    ids = draw(st.lists(st.integers(-3, 12), max_size=8, unique=True))
    if draw(st.integers(0, 9)):
        ids = [pid for pid in ids if pid != vid]  # else the peers may hold our own id (refused)
    peers = {}
    for pid in ids:
        if draw(st.integers(0, 5)) == 0 and peers:
            peers[pid] = draw(st.sampled_from(list(peers.values())))  # coincident peers
        elif draw(st.integers(0, 8)) == 0:
            peers[pid] = own  # a peer on the vehicle
        else:
            peers[pid] = draw(_position(coord=coord))
    obstacles = draw(st.lists(_position(three=False, coord=coord), max_size=3))
    obstacles = tuple(obstacles) if draw(st.booleans()) else obstacles
    tv = draw(st.one_of(st.none(), _position(coord=coord)))
    ov = draw(st.one_of(st.none(), _position(coord=coord)))
    state = (
        draw(st.one_of(st.none(), st.builds(complex, _FINITE, _FINITE).map(lambda z: z / 100))),
        draw(st.one_of(st.none(), st.builds(complex, _FINITE, _FINITE))),
        draw(st.floats(-math.pi, math.pi)),
        draw(st.floats(-0.2, 0.2)),
    )
    return prm, vid, (own, target, peers, obstacles, tv, ov), state


def _planner(prm, vid, state, step):
    p = SurroundPlanner(prm, vid, step=step)
    p._last_h, p._ref, p._last_yaw, p._radial_trim = state
    return p


def _not_taken(inputs) -> bool:
    """Whether an input is of a form the C does not take (it then hands over to the Python): a
    number beyond 1e100, an array that is not one-dimensional and contiguous."""

    def walk(v):
        if isinstance(v, np.ndarray):
            return v.ndim != 1 or not v.flags.c_contiguous or walk(v.tolist())
        if isinstance(v, dict):
            return any(walk(x) for x in v.values())
        if isinstance(v, (list, tuple)):
            return any(walk(x) for x in v)
        return isinstance(v, float) and math.isfinite(v) and abs(v) > 1e100

    return walk(inputs)


def _rows_c(p: SurroundPlanner, inputs):
    return _pso_c.plan_step(
        p._c_params, *inputs, p._last_h, p._ref, p._last_yaw, p._radial_trim, p._raw, True
    )


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_scenario())
def test_cost_rows_match_the_python_bit_for_bit(sc):
    prm, vid, inputs, state = sc
    p = _planner(prm, vid, state, "c")
    rng_before = state_bits(p)
    got = _rows_c(p, inputs)
    assert state_bits(p) == rng_before  # the rows draw nothing
    try:
        trim, cost, info = p._begin(*inputs)
    except (ValueError, OverflowError):
        assert got is None  # the C hands a refused step to the Python
        return
    if got is None:
        # handed over although the Python plans: only for inputs the C does not take
        assert _not_taken(inputs)
        return
    centres, d, wb, wa, const, ing, trim_c = got
    assert bits(centres) == bits(cost.centres.tolist())
    assert bits(d) == bits(cost.d_m.tolist())
    assert bits(wb) == bits(cost.wb.tolist())
    assert bits(wa) == bits(cost.wa.tolist())
    assert bits(const) == bits(cost.const)
    assert bits(trim_c) == bits(trim)
    keys = ("eta", "omega_step_m", "slot_angle_rad", "ring", "spacing_m", "n", "target", "ff", "own", "base")
    assert bits(ing) == bits(tuple(info[k] for k in keys))


def test_inputs_the_c_does_not_take_go_to_the_python():
    p = SurroundPlanner(PlannerParams(), 1)
    ok = ((1.5, 0.0, 1.5), (0.0, 0.0, 0.0), {2: (-1.5, 0.0, 1.5)}, (), None, None)
    assert _rows_c(p, ok) is not None
    assert _rows_c(p, (np.array(ok[0]), np.array(ok[1]), {2: np.array(ok[2][2])}, *ok[3:])) is not None
    odd = [
        (np.array([1.5, 0.0, 1.5], dtype=np.float32), *ok[1:]),  # an array of float32
        (np.array([[1.5, 0.0, 1.5]]), *ok[1:]),  # an array of shape (1, 3)
        (np.array([1.5, 0.0, 1.5, 2.0, 0.0, 1.5])[::2], *ok[1:]),  # a strided array
        (np.array([1.5, 0.0, 1.5]).astype(">f8"), *ok[1:]),  # big-endian
        (memoryview(b"123456789012345678901234"), *ok[1:]),  # bytes
        ((1.5, 0, 1.5), *ok[1:]),  # an int component
        ((1.5, 0.0, math.nan), *ok[1:]),  # a non-finite z
        ((1.5, 0.0, 1.5, 0.0), *ok[1:]),  # four components
        (ok[0], ok[1], {2.0: (-1.5, 0.0)}, *ok[3:]),  # a float id
        (ok[0], ok[1], {True: (-1.5, 0.0)}, *ok[3:]),  # a bool id
        (ok[0], ok[1], {1: (-1.5, 0.0)}, *ok[3:]),  # our own id
        (ok[0], ok[1], {2**70: (-1.5, 0.0)}, *ok[3:]),  # an id beyond 64 bits
        (ok[0], ok[1], [(2, (-1.5, 0.0))], *ok[3:]),  # not a dict
        (*ok[:3], None, None, None),  # obstacles None
        (*ok[:3], np.zeros((0, 2)), None, None),  # obstacles as an array
        (*ok[:4], (0.1, math.inf), None),  # an infinite target velocity
        (*ok[:5], "fast"),  # a string
    ]
    for inputs in odd:
        assert _rows_c(p, inputs) is None, inputs
    p._last_yaw = 0  # an int yaw: not a float
    assert _rows_c(p, ok) is None


# ---- whole steps ----


def _step_both(a: SurroundPlanner, b: SurroundPlanner, inputs):
    """One step of each; returns the output of a (None when both refused it)."""
    try:
        ob = b.plan(*inputs)
    except (ValueError, OverflowError) as exc:
        with pytest.raises(type(exc)) as got:
            a.plan(*inputs)
        assert str(got.value) == str(exc)
        assert state_bits(a) == state_bits(b)
        return None
    oa = a.plan(*inputs)
    assert plan_bits(oa) == plan_bits(ob)
    assert state_bits(a) == state_bits(b)
    return oa


@settings(max_examples=max(1, EXAMPLES * 3 // 8), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_scenario(), st.integers(2, 6), st.randoms(use_true_random=False))
def test_steps_match_the_python_bit_for_bit(sc, steps, rnd):
    prm, vid, inputs, _ = sc
    a, b = SurroundPlanner(prm, vid, step="c"), SurroundPlanner(prm, vid, step="python")
    assert a.step == "c" and b.step == "python"
    own, target, peers, obstacles, tv, ov = inputs
    for _ in range(steps):
        out = _step_both(a, b, (own, target, peers, obstacles, tv, ov))
        if out is not None and rnd.random() < 0.7:
            own = tuple(out.p_d_m.tolist())  # fly the reference
        peers = {pid: tuple(x + rnd.uniform(-0.05, 0.05) for x in q) for pid, q in peers.items()}


@pytest.mark.parametrize("seed", range(4))
def test_a_formation_flown_with_the_plain_python_pso_matches(seed):
    """The whole chain against pure Python: Python step and the plain-Python PSO kernel."""
    rng = random.Random(seed)
    prm = PlannerParams(seed=seed)
    a = SurroundPlanner(prm, 1, step="c")
    b = SurroundPlanner(dataclasses.replace(prm, pso_kernel="python"), 1)
    assert b.step == "python"
    pos = {v: (1.5 * math.cos(v * 1.6 + rng.random()), 1.5 * math.sin(v * 1.6), 1.5) for v in range(1, 5)}
    for k in range(12):
        peers = {vid: q for vid, q in pos.items() if vid != 1}
        obstacles = [(0.4 + 0.01 * k, -1.2)] if seed % 2 else ()
        tgt, tv, ov = (0.01 * k, 0.0, 0.0), (0.2, 0.0, 0.0), (0.0, 0.3, 0.0)
        out = _step_both(a, b, (pos[1], tgt, peers, obstacles, tv, ov))
        pos[1] = (*out.p_d_m[:2].tolist(), 1.5)


def test_refused_and_handed_over_steps_leave_both_alike():
    a, b = SurroundPlanner(PlannerParams(), 1, step="c"), SurroundPlanner(PlannerParams(), 1, step="python")
    peers = {2: (-1.5, 0.0, 1.5), 3: (0.0, 1.5, 1.5)}
    seq = [
        ((1.5, 0.0, 1.5), (0.0, 0.0, 0.0), peers),
        ((1.5, math.nan, 1.5), (0.0, 0.0, 0.0), peers),  # refused: nothing changes
        (np.array([1.5, 0.01, 1.5], dtype=np.float32), (0.0, 0.0, 0.0), peers),  # the Python plans
        (np.array([1.5, 0.01, 1.5]), (0.0, 0.0, 0.0), peers),  # an array: the C plans
        ((1.5, 0.02, 1.5), (0.0, 0.0, 0.0), {**peers, 1: (0.0, 0.0)}),  # own id: refused
        ((1.5, 0.02, 1.5), (0.0, 0.0, 0.0), {2: (1.5, 0.02, 1.5)}),  # coincident peer
        ((1.5, 0.02, 1.5), (1.5, 0.02, 0.0), {}),  # alone, on the target
        ((1e200, 0.0, 1.5), (0.0, 0.0, 0.0), {}),  # huge: the Python plans
    ]
    for own, tgt, pr in seq:
        _step_both(a, b, (own, tgt, pr))


def test_the_step_switch(monkeypatch):
    assert SurroundPlanner(PlannerParams(), 1).step == "c"
    assert SurroundPlanner(PlannerParams(), 1, step="python").step == "python"
    assert SurroundPlanner(PlannerParams(pso_kernel="numpy"), 1).step == "python"
    monkeypatch.setenv(surround.PURE_PLANNER_ENV, "1")
    assert SurroundPlanner(PlannerParams(), 1).step == "python"
    assert SurroundPlanner(PlannerParams(), 1, step="c").step == "c"
    with pytest.raises(ValueError, match="compiled planner step"):
        SurroundPlanner(PlannerParams(pso_kernel="numpy"), 1, step="c")
    with pytest.raises(ValueError, match="step"):
        SurroundPlanner(PlannerParams(), 1, step="fast")
