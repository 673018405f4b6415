"""The compiled control law (flightd/control/_law_c.c) against the pure Python step it mirrors
(flightd.vehicle.control_step.ControlStep, ``law="python"``): two steps of the same config fed
the same calls over thousands of random ticks, every phase and transition, climb-rate mode, the
hover-thrust estimator on and off, the lag compensation on and off, fence clipping, targets near,
far and None, stale plans, tick gaps and time going backwards, huge and non-finite inputs, inputs
the compiled tick hands to the pure one (lists, wrong lengths), and errors.

Equal means exactly equal: the C code does the Python's operations in the Python's order (it asks
the interpreter's math.hypot for every norm, and keeps Python's min/max with NaN and math.atan2's
special cases), so every float
of every Setpoint and of the state is the same number (NaN where the Python gives NaN, the same
sign of zero). Errors: the same type and message."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightd.vehicle import control_step as cs
from flightd.vehicle.control_step import HOLD, IDLE, LAND, LAWS, TAKEOFF, TRACK, ControlStep, Plan
from tests.helpers import offline_vehicle_config

needs_compiled = pytest.mark.skipif(
    "c" not in LAWS, reason="the compiled control law was not built (no C compiler)"
)

CONFIGS = {
    "px4-estimator": {},
    "px4-no-estimator": {"control": {"hover_thrust_estimator": {"enabled": False}}},
    "ardupilot-climb-rate": {
        "vehicle": {"autopilot": "ardupilot", "ardupilot": {"guid_options_thrust": False}}
    },
    "ardupilot-thrust-estimator": {
        "vehicle": {"autopilot": "ardupilot", "ardupilot": {"guid_options_thrust": True}}
    },
    "no-lag-compensation": {"control": {"velocity_filter_tau_s": 0.0}},
}
PHASES = (IDLE, TAKEOFF, TRACK, HOLD, LAND)
EXTREMES = (
    0.0,
    -0.0,
    1e-300,
    -1e-300,
    5e-324,
    1e300,
    -1e300,
    1.7e308,
    -1.7e308,
    math.inf,
    -math.inf,
    math.nan,
)


def _cfg(tmp_path, name):
    extra = {"log": {"flight_log": False}}
    for k, v in CONFIGS[name].items():
        extra.setdefault(k, {}).update(v)
    return offline_vehicle_config(tmp_path / f"{name}.yaml", extra)


def _real(x) -> bool:
    return isinstance(x, float | int | np.floating | np.integer) and not isinstance(x, bool | np.bool_)


def _same(a, b) -> bool:
    """Exactly the same value: floats bit for bit up to the NaN payload, the same sign of zero,
    everything else of the same type and equal."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.shape == b.shape
            and a.dtype == b.dtype
            and _same(a.tolist(), b.tolist())
        )
    if _real(a) and _real(b) and (isinstance(a, float) or isinstance(b, float)):
        # a time stamp given as an int or a NumPy float64 stays one in some of the pure step's
        # state and results, where the compiled law keeps a C double: the same number
        a, b = float(a), float(b)
        if a != a or b != b:
            return a != a and b != b
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    if type(a) is not type(b):
        return False
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _setpoint_fields(sp) -> tuple:
    return tuple(getattr(sp, f) for f in cs.Setpoint.__dataclass_fields__)


def _state(c: ControlStep) -> dict:
    """Every attribute of the step's state that the step or another reader uses."""
    est = c.hover_estimator
    out = {
        "phase": c.phase,
        "phase_t0_s": c.phase_t0_s,
        "anchor_m": c.anchor_m,
        "ground_z_m": c.ground_z_m,
        "yaw_hold_rad": c.yaw_hold_rad,
        "touchdown": c.touchdown,
        "holding": c._holding_in_track,
        "last_thrust": c._last_thrust_norm,
        "est_t": c._est_t_s,
        "est_vz": c._est_vz_m_s,
        "est_accel": c._est_accel_m_s2,
        "est_thrust_up": c._est_thrust_up,
        "comp_acc": c.velocity_comp._acc,
        "comp_acc_lp": c.velocity_comp.acc_lp,
        "comp_t": c.velocity_comp._t_s,
        "hover": c.hover_thrust_norm,
    }
    if est is not None:
        out.update(
            est_h=est.hover_thrust_norm,
            est_var=est._var,
            est_std=est.std,
            est_accel_var=est._accel_var,
            est_accel_std=est.accel_noise_std_m_s2,
            est_innov=est.innovation_m_s2,
            est_ratio=est.test_ratio,
            est_accepted=est.accepted,
            est_rejected=est.rejected,
        )
    return out


def _outcome(fn):
    try:
        return ("ok", fn())
    except Exception as e:  # the two paths must fail alike, whatever the error
        return ("error", type(e), str(e))


def _assert_same_outcome(ref, got, what):
    assert ref[0] == got[0], (what, ref, got)
    if ref[0] == "error":
        assert ref[1:] == got[1:], (what, ref, got)
        return
    r, g = ref[1], got[1]
    if r is None or g is None:
        assert r is None and g is None, (what, r, g)
        return
    assert type(r) is type(g), (what, r, g)
    if isinstance(r, cs.Setpoint):
        for name, x, y in zip(
            cs.Setpoint.__dataclass_fields__, _setpoint_fields(r), _setpoint_fields(g), strict=True
        ):
            assert _same(x, y), (what, name, x, y)
        assert r.finite() == g.finite()
    else:
        assert _same(r, g), (what, r, g)


def _assert_same_state(a: ControlStep, b: ControlStep, what):
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert _same(sa[k], sb[k]), (what, k, sa[k], sb[k])


class _Pair:
    """The pure and the compiled step of one config, called alike; counts the compiled step's
    hand-overs to the pure one."""

    def __init__(self, cfg, monkeypatch):
        self.ref = ControlStep(cfg, law="python")
        self.comp = ControlStep(cfg, law="c")
        assert self.ref.law == "python" and self.comp.law == "c"
        self.fallbacks = 0
        self.ticks = 0
        pure = ControlStep.step

        def counting(step_self, *args, **kwargs):
            if step_self is self.comp:
                self.fallbacks += 1
            return pure(step_self, *args, **kwargs)

        monkeypatch.setattr(ControlStep, "step", counting)
        _assert_same_state(self.ref, self.comp, "new")

    def begin(self, *args, **kwargs):
        ref = _outcome(lambda: self.ref.begin(*args, **kwargs))
        got = _outcome(lambda: self.comp.begin(*args, **kwargs))
        _assert_same_outcome(ref, got, ("begin", args))
        _assert_same_state(self.ref, self.comp, ("begin", args))

    def step(self, *args, **kwargs):
        self.ticks += 1
        ref = _outcome(lambda: self.ref.step(*args, **kwargs))
        got = _outcome(lambda: self.comp.step(*args, **kwargs))
        _assert_same_outcome(ref, got, ("step", args, kwargs))
        _assert_same_state(self.ref, self.comp, ("step", args, kwargs))
        return ref


# -- random walks ------------------------------------------------------------------------------


class _Walk:
    """Random calls near a flight: a vehicle around its reference inside the geofence, with
    ``wild`` the probability of an extreme number in any input and of an odd call."""

    def __init__(self, cfg, seed: int, wild: float):
        self.rnd = random.Random(seed)
        self.cfg = cfg
        self.wild = wild
        self.t = 0.0
        self.lo = np.asarray(cfg.safety.geofence_min_m, dtype=float)
        self.hi = np.asarray(cfg.safety.geofence_max_m, dtype=float)

    def num(self, mean: float, sd: float) -> float:
        r = self.rnd
        return r.choice(EXTREMES) if r.random() < self.wild else r.gauss(mean, sd)

    def vec(self, values):
        """As a tuple, an array, and (wild) a list, a tuple of ints or a wrong length."""
        r = self.rnd
        u = r.random()
        if u < 0.45:
            return tuple(values)
        if u < 0.9 or r.random() > self.wild * 5:
            return np.array(values, dtype=float)
        odd = r.randrange(4)
        if odd == 0:
            return list(values)
        if odd == 1:
            return tuple(values)[:-1]
        if odd == 2:
            return (*values, 0.0)
        return tuple(int(v) if math.isfinite(v) else 0 for v in values)

    def position(self):
        r = self.rnd
        z = self.cfg.formation.altitude_m
        if r.random() < 0.25:  # near the ground (take-off, touchdown)
            z = abs(r.gauss(0.0, 0.2))
        return [self.num(0.0, 2.0), self.num(0.0, 2.0), self.num(z, 0.3)]

    def quaternion(self):
        r = self.rnd
        q = np.array([1.0, r.gauss(0, 0.15), r.gauss(0, 0.15), r.gauss(0, 1.0)])
        if r.random() < 0.02:
            q = np.array([r.gauss(0, 1), r.gauss(0, 1), r.gauss(0, 1), r.gauss(0, 1)])  # any tilt
        q = q / np.linalg.norm(q)
        if r.random() < 0.01:
            q = np.array([0.0, r.choice([1.0, -1.0]), 0.0, 0.0])  # upside down
        if r.random() < 0.01:
            q = np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0])  # gimbal lock
        out = q.tolist()
        if r.random() < self.wild:
            out[r.randrange(4)] = r.choice(EXTREMES)
        return out

    def advance(self) -> float:
        r = self.rnd
        u = r.random()
        if u < 0.85:
            dt = 0.01 + r.gauss(0.0, 0.001)
        elif u < 0.9:
            dt = 0.0
        elif u < 0.93:
            dt = -0.005  # the clock of a replayed stream going back
        elif u < 0.97:
            dt = r.choice([0.19, 0.21, 0.25, 1.0, 5.0])  # tick gaps across the filters' limits
        else:
            dt = r.choice([1e-9, 0.2, 0.1999999])
        self.t += dt
        if r.random() < self.wild * 0.2:
            return r.choice([math.nan, math.inf, -math.inf, 1e300])
        return self.t

    def target(self, p):
        r = self.rnd
        u = r.random()
        if u < 0.15:
            return None
        if u < 0.25:  # within 1 cm horizontally: no bearing
            return self.vec([p[0] + r.uniform(-0.007, 0.007), p[1] + r.uniform(-0.007, 0.007), 0.0])
        return self.vec([self.num(3.0, 3.0), self.num(0.0, 3.0), self.num(0.0, 1.0)])

    def plan(self, now):
        r = self.rnd
        u = r.random()
        if u < 0.1:
            return None
        base = now if math.isfinite(now) else self.t
        age = r.choice([0.0, 0.02, 0.1, 0.25]) if u < 0.8 else r.choice([0.5, 1.0, 10.0])
        # a reference inside the fence, or past one of its walls
        p_d = [
            r.uniform(lo - 1.0, hi + 1.0) if r.random() < 0.3 else r.uniform(lo, hi)
            for lo, hi in zip(self.lo, self.hi, strict=True)
        ]
        if r.random() < self.wild:
            p_d[r.randrange(3)] = r.choice(EXTREMES)
        v_d = [self.num(0.0, 0.5), self.num(0.0, 0.5), self.num(0.0, 0.2)]
        return Plan(np.array(p_d, dtype=float), np.array(v_d, dtype=float), r.uniform(-3, 3), base - age)

    def begin_args(self, p):
        r = self.rnd
        phase = r.choice(PHASES)
        if r.random() < self.wild * 0.2:
            phase = "cruise"  # not a phase: the step refuses it
        yaw = r.uniform(-4.0, 4.0)
        if r.random() < self.wild:
            yaw = r.choice([math.nan, math.inf, -math.inf, 1e300])
        ground = r.choice([None, 0.0, r.gauss(0.0, 0.1)])
        p0 = list(p) if r.random() > self.wild else [p[0], p[1]]
        return phase, self.t, p0, yaw, ground

    def tick_args(self):
        r = self.rnd
        now = self.advance()
        p = self.position()
        v = [self.num(0.0, 0.7), self.num(0.0, 0.7), self.num(0.0, 0.5)]
        q = self.quaternion()
        fresh = r.random() < 0.85
        if r.random() < self.wild * 0.2:
            fresh = r.choice([0, 1, np.bool_(True)])
        now_arg = now if r.random() > self.wild * 0.2 else r.choice([int(self.t), np.float64(now)])
        return (now_arg, self.vec(p), self.vec(v), self.vec(q), self.target(p), fresh, self.plan(now))


@needs_compiled
@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("wild", [0.0, 0.03], ids=["flight", "wild"])
# the wild walk hands the pure step NumPy scalars that overflow or meet NaN on purpose
@pytest.mark.filterwarnings("ignore:.*encountered in scalar:RuntimeWarning")
def test_compiled_law_equals_the_pure_one_over_random_ticks(tmp_path, monkeypatch, name, wild):
    cfg = _cfg(tmp_path, name)
    pair = _Pair(cfg, monkeypatch)
    for seed in range(3):
        walk = _Walk(cfg, seed * 7919 + len(name), wild)
        pair.begin(IDLE, 0.0, [0.0, 0.0, 0.0], 0.0, 0.0)
        for _ in range(1500):
            if walk.rnd.random() < 0.015:
                pair.begin(*walk.begin_args(walk.position()))
            args = walk.tick_args()
            if walk.rnd.random() < 0.1:  # the same call by keyword
                kw = dict(zip(("target_p_m", "target_fresh", "plan"), args[4:], strict=True))
                pair.step(*args[:4], **kw)
            else:
                pair.step(*args)
    # the compiled tick did the work: the pure one only had the inputs it does not take
    if wild == 0.0:
        assert pair.fallbacks <= pair.ticks * 0.05, (pair.fallbacks, pair.ticks)
    else:
        assert 0 < pair.fallbacks < pair.ticks * 0.5, (pair.fallbacks, pair.ticks)


@needs_compiled
@pytest.mark.parametrize("name", ["px4-estimator", "ardupilot-climb-rate"])
def test_compiled_law_flies_every_phase_in_order(tmp_path, monkeypatch, name):
    """A whole mission: idle, a take-off ramp from the ground, tracking a moving plan with the
    target lost and the plan stale in between, hold, landing down to touchdown, idle again."""
    cfg = _cfg(tmp_path, name)
    pair = _Pair(cfg, monkeypatch)
    rnd = random.Random(5)
    t, z, vz = 0.0, 0.0, 0.0
    alt = cfg.formation.altitude_m
    q = (1.0, 0.0, 0.0, 0.0)

    def tick(target=(3.0, 0.0, 0.0), fresh=True, plan=None):
        nonlocal t
        t += 0.01
        p = (rnd.gauss(0.0, 0.01), rnd.gauss(0.0, 0.01), z)
        v = (rnd.gauss(0.0, 0.05), rnd.gauss(0.0, 0.05), vz)
        return pair.step(t, p, v, q, target, fresh, plan)

    pair.begin(IDLE, t, (0.0, 0.0, 0.0), 0.0, 0.0)
    for _ in range(50):
        assert tick()[1].note == "idle"
    pair.begin(TAKEOFF, t, (0.0, 0.0, 0.0), 0.0, 0.0)
    for k in range(600):
        if k > 30:  # pinned to the ground, then climbing behind the ramp
            vz = 0.4
            z = min(alt, z + 0.004)
        tick()
    pair.begin(TRACK, t, (0.0, 0.0, z), 0.0)
    vz = 0.0
    notes = set()
    for k in range(900):
        plan = Plan(
            np.array([math.sin(0.01 * k), 0.5, alt]),
            np.array([0.1, 0.0, 0.0]),
            0.0,
            t - (2.0 if 300 <= k < 400 else 0.0),
        )
        notes.add(tick(fresh=not 500 <= k < 600, plan=plan)[1].note)
    assert {"", "plan stale: holding", "target lost: holding"} <= notes
    pair.begin(HOLD, t, (0.2, 0.1, alt), 0.5)
    for _ in range(200):
        tick(target=None)
    pair.begin(LAND, t, (0.0, 0.0, z), 0.3, 0.0)
    while not pair.ref.touchdown:
        vz = -0.3
        z = max(0.0, z - 0.003)
        tick()
    assert pair.comp.touchdown
    assert tick()[1].note == "touchdown"
    assert pair.fallbacks == 0


@needs_compiled
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    name=st.sampled_from(sorted(CONFIGS)),
    phase=st.sampled_from(PHASES),
    xs=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=24, max_size=24),
    fresh=st.booleans(),
    with_target=st.booleans(),
    with_plan=st.booleans(),
)
def test_compiled_law_equals_the_pure_one_for_any_floats(
    tmp_path, monkeypatch, name, phase, xs, fresh, with_target, with_plan
):
    """Any floats at all in every input (state left by a first tick, then a second)."""
    cfg = _cfg(tmp_path, name)
    with monkeypatch.context() as m:
        pair = _Pair(cfg, m)
        pair.begin(phase, xs[0], (xs[1], xs[2], xs[3]), xs[4], xs[5])
        for k in (0, 1):
            now = xs[6] + 0.01 * k
            target = (xs[13], xs[14], 0.0) if with_target else None
            plan = Plan(np.array(xs[15:18]), np.array(xs[18:21]), 0.0, xs[21]) if with_plan else None
            pair.step(
                now,
                tuple(xs[7:10]),
                (xs[10], xs[11], xs[12]),
                (xs[22], xs[23], xs[1], xs[2]),
                target,
                fresh,
                plan,
            )
            pair.step(
                now + 0.01,
                tuple(xs[7:10]),
                (xs[10], xs[11], xs[12]),
                (1.0, 0.0, 0.0, 0.0),
                target,
                fresh,
                plan,
            )


# -- the selection -----------------------------------------------------------------------------


def test_the_environment_forces_the_pure_law(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path, "px4-estimator")
    monkeypatch.setenv(cs.PURE_LAW_ENV, "1")
    c = ControlStep(cfg)
    assert c.law == "python" and type(c) is ControlStep
    monkeypatch.delenv(cs.PURE_LAW_ENV)
    c = ControlStep(cfg)
    assert c.law == ("c" if "c" in LAWS else "python")
    assert isinstance(c, ControlStep)
    with pytest.raises(ValueError, match="law must be"):
        ControlStep(cfg, law="fortran")


@pytest.mark.skipif("c" in LAWS, reason="the compiled control law is built here")
def test_asking_for_the_compiled_law_where_it_is_not_built(tmp_path):
    with pytest.raises(ValueError, match="not built"):
        ControlStep(_cfg(tmp_path, "px4-estimator"), law="c")


@needs_compiled
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_norms_of_every_magnitude_give_the_pure_bits(tmp_path, name):
    """The force's saturation and the target's bearing take norms with math.hypot, whose
    algorithm is the interpreter's own (the C library's differs in the last bit now and then,
    and CPython's changed between versions for subnormal inputs): position errors, velocities
    and bearings of every magnitude, subnormal to overflowing, give both paths the same bits."""
    cfg = _cfg(tmp_path, name)
    c, py = ControlStep(cfg, law="c"), ControlStep(cfg, law="python")
    assert c.law == "c" and py.law == "python"
    rnd = random.Random(11)

    def wide() -> float:
        return rnd.uniform(-3.0, 3.0) * 10.0 ** rnd.randint(-325, 308)

    t = 0.0
    for phase in (HOLD, TRACK):
        for s in (c, py):
            s.begin(phase, t, (0.0, 0.0, 1.0), 0.0, 0.0)
        for _ in range(2000):
            t += 0.01
            x = wide()
            p = (x, x * rnd.uniform(0.3, 3.0) if rnd.random() < 0.5 else wide(), 1.0)
            v = (wide(), wide(), 0.0) if rnd.random() < 0.5 else (0.0, 0.0, 0.0)
            target = (p[0] + wide(), p[1] + wide(), 0.0) if rnd.random() < 0.7 else None
            plan = Plan(np.array([0.0, 0.0, 1.0]), np.array([wide(), wide(), 0.0]), 0.0, t)
            args = (t, p, v, (1.0, 0.0, 0.0, 0.0), target, True, plan)
            got, want = c.step(*args), py.step(*args)
            assert _same(_setpoint_fields(got), _setpoint_fields(want)), (phase, args)
            _assert_same_state(py, c, (phase, args))
