"""Closed loop in lockstep: planner (20 Hz) + eq. 5 (100 Hz) + eq. 16 and RK4 dynamics (1 kHz).

Also checks that the vectorised inner loop (sim/batch.py) agrees with the single-vehicle
reference modules. Each simulated run is a module-scoped fixture shared by several tests.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flightd.control.attitude import AttitudeController, AttitudeGains
from flightd.geometry import quaternion as quat
from flightd.planning.surround import PlannerParams
from sim.airframe import DEFAULT_AIRFRAME
from sim.batch import (
    COMPILED_INNER,
    BatchAttitudeController,
    BatchDynamics,
    CompiledInnerLoop,
    ScalarInnerLoop,
    pack_states,
    unpack_state,
)
from sim.disturbances import DisturbanceSchedule, Gust, Push
from sim.dynamics import RigidBodyState, step
from sim.lockstep import LockstepConfig, run_lockstep
from sim.target import WaypointTarget

P = PlannerParams()
C_M = P.safety_distance_m
RATE = P.circling_rate_rad_s

# ---- batch inner loop == reference ---------------------------------------------------------------


def _random_states(rng, n, ground_frac=0.0):
    states = []
    for _ in range(n):
        p = rng.normal(size=3) + np.array([0.0, 0.0, 2.0])
        if rng.random() < ground_frac:
            p[2] = rng.uniform(0.0, 0.002)  # at or just above the ground
        states.append(
            RigidBodyState(
                p, rng.normal(size=3) * 2, quat.normalize(rng.normal(size=4)), rng.normal(size=3) * 4
            )
        )
    return states


@pytest.mark.parametrize("seed", range(5))
def test_batch_dynamics_matches_reference(seed):
    rng = np.random.default_rng(seed)
    af = DEFAULT_AIRFRAME
    n = 7
    states = _random_states(rng, n, ground_frac=0.4)
    thrust = rng.uniform(-5.0, 30.0, n)  # includes values the saturation clips
    torque = rng.normal(size=(3, n)) * 0.6
    x = pack_states(states)
    dyn = BatchDynamics(af, n)
    on_ground, touchdown, speed = dyn.step(x, thrust, torque, 0.001)
    for i in range(n):
        ref = states[i].copy()
        info = step(ref, float(thrust[i]), torque[:, i], 0.001, af)
        assert np.abs(ref.as_vector() - x[:, i]).max() < 1e-9
        assert bool(on_ground[i]) == info.on_ground
        assert bool(touchdown[i]) == info.touchdown
        assert speed[i] == pytest.approx(info.touchdown_speed_m_s, abs=1e-12)
    # many steps in a row stay together too (the lockstep's own state array)
    x2 = pack_states(states)
    dyn.x[...] = x2
    refs = [s.copy() for s in states]
    for _ in range(200):
        dyn.step(dyn.x, thrust, torque, 0.001)
        for i in range(n):
            step(refs[i], float(thrust[i]), torque[:, i], 0.001, af)
    for i in range(n):
        assert np.abs(refs[i].as_vector() - unpack_state(dyn.x, i).as_vector()).max() < 1e-9


def test_batch_dynamics_external_force():
    af = DEFAULT_AIRFRAME
    x = pack_states([RigidBodyState(np.array([0.0, 0.0, 5.0]))] * 2)
    dyn = BatchDynamics(af, 2)
    hover = af.mass_kg * af.gravity_m_s2
    f = np.array([[2.0, 0.0], [0.0, 0.0], [0.0, 0.0]])  # 2 N east on vehicle 0 only
    for _ in range(1000):
        dyn.step(x, np.full(2, hover), np.zeros((3, 2)), 0.001, f)
    assert x[3, 0] == pytest.approx(2.0 / af.mass_kg, rel=1e-6)  # Δv = F t / m
    assert x[3, 1] == pytest.approx(0.0, abs=1e-12)
    assert x[2] == pytest.approx([5.0, 5.0], abs=1e-9)  # hover thrust holds altitude


@pytest.mark.parametrize("seed", range(5))
def test_batch_attitude_matches_reference(seed):
    rng = np.random.default_rng(100 + seed)
    n = 9
    gains = AttitudeGains()
    ref = AttitudeController(gains, DEFAULT_AIRFRAME.inertia_kg_m2)
    batch = BatchAttitudeController(gains, DEFAULT_AIRFRAME.inertia_kg_m2, n)
    q = np.array([quat.normalize(rng.normal(size=4)) for _ in range(n)]).T
    q_d = np.array([quat.normalize(rng.normal(size=4)) for _ in range(n)]).T
    q_d[:, 0] = q[:, 0]  # zero error: the log's limit case
    q_d[:, 1] = -q[:, 1]  # the same rotation with the other sign: the short way round
    q_d[:, 2] = quat.multiply(q[:, 2], quat.from_axis_angle(np.array([0, 0, 1.0]), 1e-13))
    w = rng.normal(size=(3, n)) * rng.choice([0.01, 1.0, 10.0], size=n)
    batch.set_reference(q_d)
    tau = batch.torque(q, w)
    err = batch.attitude_error(q)
    for i in range(n):
        assert np.abs(ref.torque(q[:, i], w[:, i], q_d[:, i]) - tau[:, i]).max() < 1e-9
        assert np.abs(ref.attitude_error(q[:, i], q_d[:, i]) - err[:, i]).max() < 1e-9


@pytest.mark.parametrize("seed", range(3))
def test_scalar_inner_loop_matches_reference(seed):
    rng = np.random.default_rng(200 + seed)
    af = DEFAULT_AIRFRAME
    n = 6
    gains = AttitudeGains()
    ref_att = AttitudeController(gains, af.inertia_kg_m2)
    inner = ScalarInnerLoop(gains, af, n)
    states = _random_states(rng, n, ground_frac=0.4)
    q_d = np.array([quat.normalize(rng.normal(size=4)) for _ in range(n)]).T
    q_d[:, 0] = states[0].q  # zero attitude error
    inner.set_reference(q_d)
    thrust = rng.uniform(-5.0, 30.0, n)
    x = pack_states(states)
    tau = inner.step(x, thrust, 0.001)
    for i in range(n):
        t_ref = ref_att.torque(states[i].q, states[i].omega_rad_s, q_d[:, i])
        assert np.abs(t_ref - tau[:, i]).max() < 1e-9
        ref = states[i].copy()
        step(ref, float(thrust[i]), t_ref, 0.001, af)
        assert np.abs(ref.as_vector() - x[:, i]).max() < 1e-9


def test_scalar_vector_and_compiled_lockstep_agree():
    # the inner loops give the same closed-loop run, pushes and gusts included
    sched = DisturbanceSchedule(
        [
            Push(1.0, 1, displacement_m=(0.4, 0.0, 0.0)),
            Push(1.5, 2, impulse_n_s=(0.0, 0.5, 0.0)),
            Gust(2.0, 0.5, (0.5, 0, 0)),
        ]
    )
    runs = [
        run_lockstep(
            LockstepConfig(
                start_p_m=np.array([[2.0, 0.5], [-1.0, -1.5]]),
                duration_s=3.0,
                disturbances=sched,
                inner_loop=m,
            )
        )
        for m in ("vector", "scalar") + (("compiled",) if COMPILED_INNER else ())
    ]
    for other in runs[1:]:
        for name in ("p_m", "v_m_s", "q", "p_d_m", "force_n", "torque_nm"):
            assert np.abs(getattr(runs[0], name) - getattr(other, name)).max() < 1e-9, name
    with pytest.raises(ValueError, match="inner_loop"):
        run_lockstep(LockstepConfig(start_p_m=np.zeros((1, 2)), duration_s=1.0, inner_loop="gpu"))
    if not COMPILED_INNER:
        for own in ("px4", "ardupilot"):
            with pytest.raises(ValueError, match="not built"):
                run_lockstep(LockstepConfig(start_p_m=np.zeros((1, 2)), duration_s=1.0, inner_loop=own))


@pytest.mark.skipif(not COMPILED_INNER, reason="the compiled inner step was not built (no C compiler)")
@pytest.mark.parametrize("seed", range(3))
def test_compiled_inner_loop_matches_scalar(seed):
    # several steps from random states (some on the ground), thrusts beyond the limits, a force
    rng = np.random.default_rng(300 + seed)
    af = DEFAULT_AIRFRAME
    n = 6
    gains = AttitudeGains()
    scalar = ScalarInnerLoop(gains, af, n)
    comp = CompiledInnerLoop(gains, af, n)
    states = _random_states(rng, n, ground_frac=0.4)
    q_d = np.array([quat.normalize(rng.normal(size=4)) for _ in range(n)]).T
    scalar.set_reference(q_d)
    comp.set_reference(q_d)
    thrust = rng.uniform(-5.0, 30.0, n)
    ext = rng.normal(size=(3, n))
    x = pack_states(states)
    comp.xs[...] = x.T
    comp.ext[...] = ext.T
    for _ in range(7):
        tau = scalar.step(x, thrust, 0.001, ext)
    comp.run(thrust, 7, 0.001)
    assert np.abs(comp.xs.T - x).max() < 1e-12
    assert np.abs(comp.tau.T - tau).max() < 1e-12


# ---- helpers -------------------------------------------------------------------------------------


def _spread_starts(seed, n, lim=4.0, min_sep=1.4):
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.uniform(-lim, lim, 2)
        if np.hypot(*p) > 0.5 and all(np.hypot(*(p - q)) >= min_sep for q in pts):
            pts.append(p)
    return np.array(pts)


def _gap_error_deg(res, sl):
    n = res.p_m.shape[1]
    return np.degrees(np.abs(res.angular_gaps_rad()[sl] - 2 * np.pi / n)).max()


def _assert_never_closer_than_c_again(res):
    """For every pair: after their first sample farther apart than c, never closer than c."""
    d = res.pair_distances_m(horizontal=True)
    n = d.shape[1]
    for i in range(n):
        for j in range(i):
            sep = d[:, i, j]
            above = np.nonzero(sep > C_M)[0]
            assert above.size, f"vehicles {i}, {j} never apart"
            after = sep[above[0] :]
            assert after.min() >= C_M, f"vehicles {i}, {j} came within {after.min():.3f} m"


def _assert_settled_formation(res, t0_s, rate=RATE):
    sl = res.window(t0_s)
    assert np.abs(res.target_distance_m()[sl] - P.target_distance_m).max() <= 0.1
    assert _gap_error_deg(res, sl) <= 10.0
    measured = res.circling_rate_rad_s(t0_s, res.t_s[-1])
    assert measured == pytest.approx(np.full(len(measured), rate), rel=0.1)
    assert np.degrees(res.facing_error_rad()[sl]).max() <= 10.0


# ---- static target -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_static():
    # start off the circle, not facing the target (yaw 0): the yaw priority handles it
    return run_lockstep(LockstepConfig(start_p_m=np.array([[2.5, 0.5], [-1.0, -2.0]]), duration_s=30.0))


def test_two_vehicles_settle_opposite_and_circle_ccw(two_static):
    _assert_settled_formation(two_static, 20.0)
    # the radial trim removes eq. 5's outward lag on the circle (about 6 cm without it)
    sl = two_static.window(25.0)
    assert np.abs(two_static.target_distance_m()[sl] - P.target_distance_m).max() < 0.02
    assert np.all(two_static.circling_rate_rad_s(20.0, 30.0) > 0)  # counter-clockwise
    # the altitude is held
    sl = two_static.window(20.0)
    assert np.abs(two_static.p_m[sl][:, :, 2] - P.altitude_m).max() < 0.05
    # separation is the paper's 3 m (Fig. 13)
    assert np.abs(two_static.min_separation_m()[sl] - 2 * P.target_distance_m).max() < 0.2


@pytest.mark.skipif(not COMPILED_INNER, reason="the compiled inner step was not built (no C compiler)")
@pytest.mark.parametrize("own", ["px4", "ardupilot"])
def test_two_vehicles_settle_on_an_autopilots_own_inner_loop(own):
    # the same start as two_static, flown by PX4's / ArduCopter's inner loop, mixer, lagging
    # motors and drag of the 1 kg preset instead of eq. 16
    from sim.airframe import PRESETS

    res = run_lockstep(
        LockstepConfig(
            start_p_m=np.array([[2.5, 0.5], [-1.0, -2.0]]),
            duration_s=30.0,
            airframe=PRESETS["default-1kg"],
            inner_loop=own,
        )
    )
    assert np.abs(res.torque_nm).max() > 0.0  # torque_nm records the motors' torque
    _assert_settled_formation(res, 20.0)
    sl = res.window(20.0)
    assert np.abs(res.p_m[sl][:, :, 2] - P.altitude_m).max() < 0.05
    assert np.abs(res.min_separation_m()[sl] - 2 * P.target_distance_m).max() < 0.2


def test_two_vehicles_controller_bounds_hold(two_static):
    # eq. 5's cylinder: |F_xy| <= m k_t a_xy, |F_z - m g| <= m k_tz a_z
    f = two_static.force_n
    m, g = DEFAULT_AIRFRAME.mass_kg, DEFAULT_AIRFRAME.gravity_m_s2
    assert np.hypot(f[..., 0], f[..., 1]).max() <= m * 3.0 + 1e-9
    assert np.abs(f[..., 2] - m * g).max() <= m * 4.0 + 1e-9
    assert np.allclose(two_static.thrust_n, np.linalg.norm(f, axis=-1))


def test_two_vehicles_never_collide(two_static):
    _assert_never_closer_than_c_again(two_static)


@pytest.fixture(scope="module")
def two_static_cw():
    prm = dataclasses.replace(P, circling_rate_rad_s=-RATE)
    st = np.array([[0.0, 2.0], [0.5, -2.5]])
    return run_lockstep(
        LockstepConfig(
            start_p_m=st, duration_s=25.0, planner=prm, start_yaw_rad=np.arctan2(-st[:, 1], -st[:, 0])
        )
    )


def test_two_vehicles_circle_clockwise_when_configured(two_static_cw):
    _assert_settled_formation(two_static_cw, 15.0, rate=-RATE)
    assert np.all(two_static_cw.circling_rate_rad_s(15.0, 25.0) < 0)


@pytest.fixture(
    scope="module", params=[(3, 21), (3, 22), (4, 23), (4, 24)], ids=lambda p: f"n{p[0]}-seed{p[1]}"
)
def random_start_run(request):
    n, seed = request.param
    st = _spread_starts(seed, n)
    yaw = np.random.default_rng(seed).uniform(-np.pi, np.pi, n)
    return run_lockstep(LockstepConfig(start_p_m=st, duration_s=40.0, start_yaw_rad=yaw))


def test_symmetric_spacing_from_random_starts(random_start_run):
    _assert_settled_formation(random_start_run, 30.0)


def test_no_pair_collides_from_random_starts(random_start_run):
    _assert_never_closer_than_c_again(random_start_run)


# ---- moving target ---------------------------------------------------------------------------------

T_MOVE, T_STOP = 15.0, 30.0  # the target waits, drives 4.5 m at 0.3 m/s, then stops


@pytest.fixture(scope="module", params=[2, 3])
def moving_run(request):
    n = request.param
    angles = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + 0.4
    st = np.column_stack([1.5 * np.cos(angles), 1.5 * np.sin(angles)])
    target = WaypointTarget([[0.0, 0.0], [0.3 * (T_STOP - T_MOVE), 0.0]], 0.3, start_time_s=T_MOVE)
    return run_lockstep(
        LockstepConfig(
            start_p_m=st,
            duration_s=45.0,
            target=target,
            start_yaw_rad=np.arctan2(-st[:, 1], -st[:, 0]),
        )
    )


def test_formation_follows_moving_target(moving_run):
    res = moving_run
    moving = res.window(T_MOVE + 2.0, T_STOP)
    err = res.target_distance_m()[moving] - P.target_distance_m
    assert math.sqrt(float(np.mean(err**2))) <= 0.15
    assert _gap_error_deg(res, res.window(10.0)) <= 10.0
    # the target did move 4.5 m and the vehicles came along
    assert res.target_p_m[-1, 0] == pytest.approx(4.5)
    assert np.abs(res.p_m[-1, :, 0].mean() - 4.5) < 0.5


def test_circling_pauses_while_moving_and_resumes(moving_run):
    res = moving_run
    during = res.circling_rate_rad_s(T_MOVE + 2.0, T_STOP)
    after = res.circling_rate_rad_s(T_STOP + 5.0, res.t_s[-1])
    assert np.all(np.abs(during) < 0.5 * RATE)
    assert after == pytest.approx(np.full(len(after), RATE), rel=0.1)
    _assert_settled_formation(res, T_STOP + 5.0)


# ---- collisions -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def head_on_run():
    # same bearing: one inside the circle near the target, one outside; both head for the same
    # point on the circle (their straight paths meet head-on) and must then part to opposite sides
    st = np.array([[0.3, 0.0], [3.6, 0.05]])
    return run_lockstep(LockstepConfig(start_p_m=st, duration_s=30.0, start_yaw_rad=[0.0, np.pi]))


def test_head_on_paths_do_not_collide(head_on_run):
    _assert_never_closer_than_c_again(head_on_run)
    # and the formation still forms
    _assert_settled_formation(head_on_run, 20.0)


T_PUSH = 12.0


@pytest.fixture(scope="module")
def push_run():
    """Paper 6.3: one vehicle of a circling pair is pushed 1.5 m towards its neighbour."""
    st = np.array([[1.5, 0.0], [-1.5, 0.0]])
    theta = RATE * T_PUSH  # bearing of vehicle 1 at the push, circling from t = 0
    towards_peer = -np.array([math.cos(theta), math.sin(theta), 0.0])
    sched = DisturbanceSchedule([Push(T_PUSH, 1, displacement_m=1.5 * towards_peer)])
    return run_lockstep(
        LockstepConfig(start_p_m=st, duration_s=35.0, disturbances=sched, start_yaw_rad=[np.pi, 0.0])
    )


def test_push_towards_neighbour(push_run):
    res = push_run
    sep = res.min_separation_m()
    k = int(np.searchsorted(res.t_s, T_PUSH))
    assert sep[k - 1] == pytest.approx(3.0, abs=0.2)  # settled before the push
    assert sep[k + 1] < 2.0  # the push did bring them closer
    _assert_never_closer_than_c_again(res)
    # recovers the 3 m separation and the formation
    assert np.abs(sep[res.window(T_PUSH + 15.0)] - 3.0).max() < 0.2
    _assert_settled_formation(res, T_PUSH + 15.0)


@pytest.fixture(scope="module")
def gust_run():
    """A 1.1 N gust on one vehicle of a circling pair for 3 s."""
    st = np.array([[1.5, 0.0], [-1.5, 0.0]])
    sched = DisturbanceSchedule([Gust(10.0, 3.0, (1.0, 0.5, 0.0), vehicle_id=1)])
    return run_lockstep(
        LockstepConfig(start_p_m=st, duration_s=25.0, disturbances=sched, start_yaw_rad=[np.pi, 0.0])
    )


def test_gust_is_felt_and_rejected(gust_run):
    res = gust_run
    err = np.abs(res.target_distance_m() - P.target_distance_m)
    during = res.window(10.0, 13.0)
    assert err[during][:, 0].max() > 0.1  # the gust does move vehicle 1
    assert err[during][:, 0].max() < 0.5  # bounded: eq. 5 holds against 1.1 N
    assert err[during][:, 1].max() < 0.05  # the other vehicle is not disturbed
    _assert_never_closer_than_c_again(res)
    _assert_settled_formation(res, 18.0)


#: parameter sets of the ArduPilot parity test: Copter's defaults, other gains and filters with
#: rate limits, input shaping off, no acceleration limits with a rate feed-forward
_AP_PARAM_SETS = {
    "defaults": {},
    "gains-limits": {
        "ATC_ANG_RLL_P": 7.0,
        "ATC_ANG_YAW_P": 2.0,
        "ATC_RATE_R_MAX": 120.0,
        "ATC_RATE_P_MAX": 90.0,
        "ATC_RATE_Y_MAX": 45.0,
        "ATC_INPUT_TC": 0.3,
        "ATC_RAT_RLL_FLTE": 15.0,
        "ATC_RAT_PIT_FLTT": 0.0,
        "ATC_RAT_YAW_FLTD": 5.0,
        "ATC_RAT_YAW_D": 0.002,
        "ATC_RAT_PIT_IMAX": 0.1,
    },
    "no-shaping": {"ATC_RATE_FF_ENAB": 0.0, "ATC_RAT_PIT_I": 0.5},
    "no-accel-limits": {
        "ATC_ACCEL_R_MAX": 0.0,
        "ATC_ACCEL_P_MAX": 0.0,
        "ATC_ACCEL_Y_MAX": 0.0,
        "ATC_RAT_RLL_FF": 0.05,
        "ATC_RAT_YAW_FF": 0.02,
    },
}


@pytest.mark.skipif(not COMPILED_INNER, reason="the compiled inner step was not built (no C compiler)")
@pytest.mark.parametrize("preset", ["default-1kg", "micro-250g"])
@pytest.mark.parametrize("pset", sorted(_AP_PARAM_SETS))
def test_compiled_ardupilot_plant_matches_the_reference_plant(pset, preset):
    # ArduCopter's chain in InnerLoopPlant as SimVehicle steps it, against the compiled plant:
    # 1200 steps of random attitude commands (tilts past the 30 and 60 deg yaw fade-out), thrusts
    # beyond 0..1 (mixer saturation, anti-windup), external forces, some vehicles on the ground
    from sim.airframe import PRESETS
    from sim.batch import CompiledArduPilotPlant
    from sim.plant import InnerLoopPlant

    params = _AP_PARAM_SETS[pset]
    rng = np.random.default_rng(500 + 10 * sorted(_AP_PARAM_SETS).index(pset) + len(preset))
    af = PRESETS[preset]
    n = 4
    comp = CompiledArduPilotPlant(af, n, params)
    plants = [InnerLoopPlant(af, "ardupilot", params) for _ in range(n)]
    states = _random_states(rng, n, ground_frac=0.3)
    on_ground = [bool(s.p_m[2] <= 0.0) for s in states]
    comp.x[:, :13] = pack_states(states).T
    comp.x[:, comp.ground_column] = on_ground
    dt = 0.001
    moved = 0.0
    for block in range(48):
        if block % 3 == 0:  # now and then a small step from the current attitude, else a big one
            q_d = np.array([quat.normalize(s.q + rng.normal(size=4) * 0.05) for s in states]).T
        else:
            q_d = np.array([quat.normalize(rng.normal(size=4) * [3, 1, 1, 1]) for _ in range(n)]).T
        thrust = rng.uniform(-0.1, 1.1, n)
        ext = rng.normal(size=(n, 3))
        comp.set_reference(q_d)
        comp.ext[...] = ext
        comp.run(thrust, 25, dt)
        moved = max(moved, np.abs(comp.x[:, 3:6]).max())
        for i in range(n):
            for _ in range(25):
                e = (0.0, 0.0, 0.0) if on_ground[i] else tuple(ext[i])
                info = plants[i].step(states[i], q_d[:, i], float(thrust[i]), dt, e, on_ground[i])
                on_ground[i] = info.on_ground
        x = pack_states(states)
        assert np.abs(comp.x[:, :13].T - x).max() < 1e-9, block
        assert np.abs(comp.tau - np.array([p.torque_nm for p in plants])).max() < 1e-9, block
        assert comp.on_ground.tolist() == on_ground, block
    # the inner loops' own states agree too (the attitude target and the rate integrators)
    ref_tq = np.array([p.inner.att.target_q for p in plants])
    ref_int = np.array([p.inner.rate.integral for p in plants])
    tq = comp.x[:, 26:30]
    assert np.abs(np.where((tq * ref_tq).sum(axis=1, keepdims=True) < 0, -tq, tq) - ref_tq).max() < 1e-9
    assert np.abs(comp.x[:, 33:36] - ref_int).max() < 1e-9
    assert moved > 0.01  # the vehicles do fly (not all resting on the ground)


@pytest.mark.skipif(not COMPILED_INNER, reason="the compiled inner step was not built (no C compiler)")
@pytest.mark.parametrize("seed", range(3))
def test_compiled_px4_plant_matches_the_reference_plant(seed):
    # InnerLoopPlant stepped as SimVehicle steps it (thrust as a fraction, no external force on
    # the ground), against the compiled plant, over steps with changing commands and a force
    from sim.airframe import PRESETS
    from sim.batch import CompiledPx4Plant
    from sim.plant import InnerLoopPlant

    rng = np.random.default_rng(400 + seed)
    af = PRESETS["default-1kg"]
    n = 4
    comp = CompiledPx4Plant(af, n)
    plants = [InnerLoopPlant(af, "px4") for _ in range(n)]
    states = _random_states(rng, n, ground_frac=0.3)
    on_ground = [bool(s.p_m[2] <= 0.0) for s in states]
    comp.x[:, :13] = pack_states(states).T
    comp.x[:, 34] = on_ground
    dt = 0.002
    for block in range(6):
        q_d = np.array([quat.normalize(rng.normal(size=4) * [4, 1, 1, 1]) for _ in range(n)]).T
        thrust = rng.uniform(-0.1, 1.1, n)
        ext = rng.normal(size=(n, 3))
        comp.set_reference(q_d)
        comp.ext[...] = ext
        comp.run(thrust, 25, dt)
        moved = np.abs(comp.x[:, 3:6]).max()
        for i in range(n):
            for _ in range(25):
                e = (0.0, 0.0, 0.0) if on_ground[i] else tuple(ext[i])
                info = plants[i].step(states[i], q_d[:, i], float(thrust[i]), dt, e, on_ground[i])
                on_ground[i] = info.on_ground
        x = pack_states(states)
        assert np.abs(comp.x[:, :13].T - x).max() < 1e-9, block
        assert np.abs(comp.tau - np.array([p.torque_nm for p in plants])).max() < 1e-9
        assert comp.on_ground.tolist() == on_ground
        assert moved > 0.01  # the vehicles do fly (not all resting on the ground)
