"""σ, the bounded position controller (eq. 5), attitude reference (eq. 15), attitude control (eq. 16)."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from flightd.control.attitude import AttitudeController, AttitudeGains, attitude_gain_violations
from flightd.control.bounded import sigma_cyl, sigma_cyl_xyz
from flightd.control.position import (
    STANDARD_GRAVITY_M_S2,
    PositionController,
    PositionGains,
    attitude_reference,
    position_gain_violations,
    position_gain_warnings,
    target_yaw_rad,
    thrust_attitude_reference,
    thrust_norm,
)
from flightd.errors import GainConditionError
from flightd.geometry import quaternion as quat
from sim.airframe import DEFAULT_AIRFRAME as AF
from sim.dynamics import RigidBodyState, step

big = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
vec = st.tuples(big, big, big).map(np.array)
bound = st.floats(1e-3, 1e3)
G = STANDARD_GRAVITY_M_S2


@given(vec, bound, bound)
def test_sigma_inside_cylinder(a, bxy, bz):
    s = sigma_cyl(a, bxy, bz)
    assert math.hypot(s[0], s[1]) <= bxy * (1 + 1e-12)
    assert abs(s[2]) <= bz


@given(vec, bound, bound)
def test_sigma_identity_inside_and_direction_kept(a, bxy, bz):
    s = sigma_cyl(a, bxy, bz)
    if math.hypot(a[0], a[1]) < bxy:
        assert s[0] == a[0] and s[1] == a[1]
    elif math.hypot(a[0], a[1]) > 0:
        # the horizontal direction is preserved (parallel, same sense)
        cross = a[0] * s[1] - a[1] * s[0]
        assert abs(cross) <= 1e-9 * math.hypot(a[0], a[1]) * bxy
        assert a[0] * s[0] + a[1] * s[1] > 0
    if abs(a[2]) < bz:
        assert s[2] == a[2]
    else:
        assert s[2] == math.copysign(bz, a[2])


def test_sigma_continuous_at_the_boundary():
    for eps in (1e-6, 1e-9):
        inside = sigma_cyl(np.array([1 - eps, 0, 2 - eps]), 1.0, 2.0)
        outside = sigma_cyl(np.array([1 + eps, 0, 2 + eps]), 1.0, 2.0)
        assert np.max(np.abs(inside - outside)) < 3 * eps


# ---- σ over the whole float range ------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)
anyf = st.floats(allow_nan=True, allow_infinity=True)


def sigma_reference(x: float, y: float, z: float, bxy: float, bz: float) -> tuple[float, float, float]:
    """σ in exact rational arithmetic (no overflow, no rounding before the final scaling)."""
    big_x, big_y = Fraction(x), Fraction(y)
    if big_x * big_x + big_y * big_y > Fraction(bxy) ** 2:
        m = max(abs(big_x), abs(big_y))
        u, w = float(big_x / m), float(big_y / m)
        n = math.hypot(u, w)
        x, y = bxy * u / n, bxy * w / n
    return x, y, min(max(z, -bz), bz)


@given(finite, finite, finite, bound, bound)
@example(1.5e308, 1.5e308, 0.0, 1.0, 1.0)  # the norm overflows a float
@example(1.7976931348623157e308, -1e-300, 1e308, 2.0, 3.0)
def test_sigma_is_bounded_and_exact_for_every_finite_input(x, y, z, bxy, bz):
    sx, sy, sz = sigma_cyl_xyz(x, y, z, bxy, bz)
    assert all(math.isfinite(c) for c in (sx, sy, sz))
    assert math.hypot(sx, sy) <= bxy * (1 + 1e-12) and abs(sz) <= bz
    rx, ry, rz = sigma_reference(x, y, z, bxy, bz)
    assert abs(sx - rx) <= 1e-12 * bxy and abs(sy - ry) <= 1e-12 * bxy and sz == rz
    # the array form gives the same numbers
    np.testing.assert_array_equal(sigma_cyl(np.array([x, y, z]), bxy, bz), [sx, sy, sz])


@given(anyf, anyf, anyf, bound, bound)
@example(math.inf, 3.0, 0.0, 1.0, 1.0)
@example(math.inf, -math.inf, -math.inf, 1.0, 2.0)
@example(math.nan, math.inf, math.nan, 1.0, 1.0)
def test_sigma_saturates_infinite_components_and_passes_nan_on(x, y, z, bxy, bz):
    sx, sy, sz = sigma_cyl_xyz(x, y, z, bxy, bz)
    if math.isnan(x) or math.isnan(y):
        assert math.isnan(sx) and math.isnan(sy)
    elif math.isinf(x) or math.isinf(y):
        ux = math.copysign(1.0, x) if math.isinf(x) else 0.0
        uy = math.copysign(1.0, y) if math.isinf(y) else 0.0
        n = math.hypot(ux, uy)
        assert sx == pytest.approx(bxy * ux / n, abs=1e-12 * bxy)
        assert sy == pytest.approx(bxy * uy / n, abs=1e-12 * bxy)
    else:
        assert math.hypot(sx, sy) <= bxy * (1 + 1e-12)
    if math.isnan(z):
        assert math.isnan(sz)
    elif math.isinf(z):
        assert sz == math.copysign(bz, z)
    else:
        assert abs(sz) <= bz


# ---- position control --------------------------------------------------------------------

CTRL = PositionController(PositionGains(), AF.mass_kg, max_thrust_n=AF.max_thrust_n, max_tilt_deg=35.0)


@given(vec, vec, vec, vec)
def test_force_stays_in_its_cylinder_for_any_state(p, v, pd, vd):
    f = CTRL.force(p, v, pd, vd)
    fxy_max, fz_max = CTRL.force_bounds_n()
    assert np.all(np.isfinite(f))
    assert math.hypot(f[0], f[1]) <= fxy_max * (1 + 1e-12)
    assert abs(f[2] - AF.mass_kg * G) <= fz_max * (1 + 1e-12)
    assert f[2] > 0  # thrust never reverses


def force_reference(g: PositionGains, m: float, p, v, pd, vd) -> np.ndarray:
    """Eq. (5) written out in NumPy, independently of the controller's plain-float code."""

    def sigma(a, bxy, bz):
        out = np.array(a, dtype=float)
        n = np.linalg.norm(out[:2])
        if n > bxy:
            out[:2] *= bxy / n
        out[2] = np.clip(out[2], -bz, bz)
        return out

    e, de = np.subtract(p, pd), np.subtract(v, vd)
    inner = sigma(g.k_t * g.k_a * e + de, g.b_xy, g.b_z)
    outer = sigma(g.k_a * de + g.k_b * inner, g.a_xy, g.a_z)
    return -m * g.k_t * outer + np.array([0.0, 0.0, m * G])


AXES = PositionGains(k_t=[1.0, 1.0, 1.5], k_a=[2.0, 2.2, 2.5], k_b=[1.0, 0.9, 0.8])
CTRL_AXES = PositionController(AXES, 1.2)


@given(vec, vec, vec, vec)
def test_force_xyz_is_eq5(p, v, pd, vd):
    ref = force_reference(AXES, 1.2, p, v, pd, vd)
    got = CTRL_AXES.force_xyz(tuple(p), tuple(v), tuple(pd), tuple(vd))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-9)


huge3 = st.tuples(finite, finite, finite)


@given(huge3, huge3, huge3, huge3)
@example((1e308, 0.0, 0.0), (-1e308, 0.0, 0.0), (-1e308, 0.0, 0.0), (1e308, 0.0, 0.0))  # inf - inf inside
@example((0.0, 1e308, -1e308), (0.0, 1.7e308, 1e308), (0.0, -1e308, 1e308), (0.0, -1.7e308, -1e308))
def test_force_is_bounded_for_every_finite_input(p, v, pd, vd):
    """The promise of eq. (5)'s docstring: any finite state and reference, however large, gives
    a force inside the cylinder, from the tick's tuple form and from the array form."""
    for ctrl, m in ((CTRL, AF.mass_kg), (CTRL_AXES, 1.2)):
        fxy_max, fz_max = ctrl.force_bounds_n()
        f = ctrl.force_xyz(p, v, pd, vd)
        assert all(math.isfinite(c) for c in f), f
        assert math.hypot(f[0], f[1]) <= fxy_max * (1 + 1e-12)
        assert abs(f[2] - m * G) <= fz_max * (1 + 1e-12)
        np.testing.assert_array_equal(ctrl.force(np.array(p), np.array(v), np.array(pd), np.array(vd)), f)


def test_force_saturates_towards_a_huge_error():
    """An error too large for a float sum still pulls the vehicle back along its direction."""
    f = CTRL.force_xyz((1e308, 0.0, 1.0), (1.7e308, 0.0, 0.0), (-1e308, 0.0, 1.0), (-1e308, 0.0, 0.0))
    assert f[0] == pytest.approx(-AF.mass_kg * 3.0) and f[1] == 0.0


def test_force_absurd_references_are_bounded():
    f = CTRL.force([1000.0, 0, 0], [100.0, 0, 0], [0, 0, 1.0], [0, 0, 0])
    assert f[0] == pytest.approx(-AF.mass_kg * 3.0)
    f = CTRL.force([0, 0, 1000.0], [0, 0, 100.0], [0, 0, 1.0], [0, 0, 0])
    assert f[2] == pytest.approx(AF.mass_kg * (G - 4.0))


def test_force_at_reference_is_hover():
    f = CTRL.force([1, 2, 3], [0.5, 0, 0], [1, 2, 3], [0.5, 0, 0])
    np.testing.assert_allclose(f, [0, 0, AF.mass_kg * G])


@given(st.tuples(big, big, st.floats(1e-3, 1e6)).map(np.array), st.floats(-math.pi, math.pi))
def test_qt_rotates_nz_onto_nu_and_qd_keeps_thrust_direction(f, yaw):
    nu = f / np.linalg.norm(f)
    qt = thrust_attitude_reference(f)
    np.testing.assert_allclose(quat.rotate(qt, [0, 0, 1.0]), nu, atol=1e-9)
    qd = attitude_reference(f, yaw)
    # q_z only spins about body z: the thrust axis of q_d is still n_u
    np.testing.assert_allclose(quat.rotate(qd, [0, 0, 1.0]), nu, atol=1e-9)


@given(st.floats(-50, 50), st.floats(-50, 50))
def test_yaw_quaternion_points_body_x_at_target(dx, dy):
    if math.hypot(dx, dy) < 0.02:
        return
    yaw = target_yaw_rad([0.0, 0.0], [dx, dy])
    front = quat.rotate(quat.from_yaw(yaw), [1.0, 0, 0])
    chi = np.array([dx, dy, 0.0]) / math.hypot(dx, dy)
    np.testing.assert_allclose(front, chi, atol=1e-9)


def test_yaw_target_straight_behind():
    # the paper's eq. (27) is singular here; atan2 is not
    yaw = target_yaw_rad([0.0, 0.0], [-3.0, 0.0])
    np.testing.assert_allclose(quat.rotate(quat.from_yaw(yaw), [1.0, 0, 0]), [-1, 0, 0], atol=1e-12)
    assert target_yaw_rad([1.0, 1.0], [1.0, 1.0], fallback_rad=0.7) == 0.7


def test_thrust_norm_hover_and_clip():
    hover = np.array([0.0, 0.0, AF.mass_kg * G])
    assert thrust_norm(hover, AF.mass_kg, 0.49) == pytest.approx(0.49)
    assert thrust_norm(hover * 10, AF.mass_kg, 0.49) == 1.0
    assert thrust_norm(np.zeros(3), AF.mass_kg, 0.49) == 0.0


# ---- validation ---------------------------------------------------------------------------


def test_known_good_gains_pass():
    assert position_gain_violations(PositionGains(), mass_kg=1.0, max_thrust_n=20.0, max_tilt_deg=35) == []
    assert attitude_gain_violations(AttitudeGains()) == []


@pytest.mark.parametrize(
    ("gains", "kwargs", "needle"),
    [
        (PositionGains(a_xy=1.9), {}, "a_xy > 2 k_bx b_xy"),
        (PositionGains(k_b=[1.0, 2.0, 1.0], a_xy=3.0), {}, "a_xy > 2 k_by b_xy"),
        (PositionGains(a_z=1.5), {}, "a_z > 2 k_bz b_z"),
        (PositionGains(k_t=[1, 1, 3.0]), {}, "thrust could reverse"),
        (PositionGains(a_xy=9.0), {"max_tilt_deg": 35.0}, "worst-case tilt"),
        (PositionGains(), {"mass_kg": 1.0, "max_thrust_n": 12.0}, "worst-case thrust"),
        (PositionGains(k_a=[2, -1, 2]), {}, "k_a must be positive"),
        (PositionGains(b_z=float("nan")), {}, "b_z must be positive"),
    ],
)
def test_each_violated_position_condition_is_named(gains, kwargs, needle):
    bad = position_gain_violations(gains, **kwargs)
    assert any(needle in b for b in bad), bad
    with pytest.raises(GainConditionError) as exc:
        PositionController(
            gains,
            kwargs.get("mass_kg", 1.0),
            max_thrust_n=kwargs.get("max_thrust_n"),
            max_tilt_deg=kwargs.get("max_tilt_deg"),
        )
    assert needle in str(exc.value)


def test_violation_message_carries_the_numbers():
    msgs = position_gain_violations(PositionGains(a_xy=1.5))
    assert len(msgs) == 2  # x and y
    assert all("1.5 <= 2*1*1 = 2" in m for m in msgs)


def test_unequal_horizontal_kt_warns():
    assert position_gain_warnings(PositionGains(k_t=[1.0, 1.2, 1.0]))
    assert position_gain_warnings(PositionGains()) == []


@pytest.mark.parametrize(
    ("gains", "needle"),
    [
        (AttitudeGains(c_xy=1.5), "c_xy > 2 k_dx d_xy"),
        (AttitudeGains(k_d=[1, 2, 1], c_xy=3.0), "c_xy > 2 k_dy d_xy"),
        (AttitudeGains(c_z=2.0), "c_z > 2 k_dz d_z"),
        (AttitudeGains(k_r=[0, 10, 10]), "k_r must be positive"),
    ],
)
def test_each_violated_attitude_condition_is_named(gains, needle):
    with pytest.raises(GainConditionError) as exc:
        AttitudeController(gains, AF.inertia_kg_m2)
    assert needle in str(exc.value)


# ---- attitude control ---------------------------------------------------------------------

ATT = AttitudeController(AttitudeGains(), AF.inertia_kg_m2)


@given(
    st.tuples(*[st.floats(-1, 1)] * 4),
    st.tuples(*[st.floats(-1, 1)] * 4),
    st.tuples(*[st.floats(-100, 100)] * 3),
)
def test_attitude_torque_bounded(qa, qb, w):
    qa, qb = np.array(qa), np.array(qb)
    if np.linalg.norm(qa) < 1e-3 or np.linalg.norm(qb) < 1e-3:
        return
    w = np.array(w)
    tau = ATT.torque(qa / np.linalg.norm(qa), w, qb / np.linalg.norm(qb))
    j = AF.inertia_kg_m2
    control = tau - np.cross(w, j * w)
    bound = ATT.torque_bound_nm()
    scaled = control / (j * ATT.gains.k_r)
    assert math.hypot(scaled[0], scaled[1]) <= ATT.gains.c_xy * (1 + 1e-9)
    assert abs(control[2]) <= bound[2] * (1 + 1e-9)


def test_attitude_error_takes_the_short_way():
    q = quat.from_yaw(math.radians(170))
    qd = quat.from_yaw(math.radians(-170))
    err = AttitudeController.attitude_error(q, qd)
    assert err[2] == pytest.approx(math.radians(-20), abs=1e-9) or err[2] == pytest.approx(
        math.radians(20), abs=1e-9
    )
    assert abs(np.linalg.norm(err) - math.radians(20)) < 1e-9


def test_attitude_controller_tracks_reference_with_the_plant():
    s = RigidBodyState(p_m=np.array([0.0, 0, 10.0]))
    qd = quat.multiply(quat.from_axis_angle([1, 1, 0], math.radians(20)), quat.from_yaw(2.5))
    for _ in range(8000):  # 8 s at 1 kHz: yaw slews at ~k_d d_z / k_c = 0.5 rad/s
        step(s, AF.mass_kg * G, ATT.torque(s.q, s.omega_rad_s, qd), 1e-3, AF)
    assert quat.angle_between(s.q, qd) < math.radians(0.5)


# ---- closed loop, one vehicle -------------------------------------------------------------


def test_single_vehicle_reaches_reference_from_5_m_and_stays():
    """Eq. 5 at 100 Hz + eq. 16 at 1 kHz + RK4 at 1 kHz from 5 m away."""
    s = RigidBodyState(p_m=np.array([5.0, -1.0, 1.0]))
    pd = np.array([0.0, 0.0, 1.5])
    yaw = 0.8
    max_fxy = 0.0
    max_att_err_settled = 0.0
    errs = []
    f = None
    qd = None
    for k in range(25000):
        if k % 10 == 0:
            f = CTRL.force(s.p_m, s.v_m_s, pd, np.zeros(3))
            qd = attitude_reference(f, yaw)
            max_fxy = max(max_fxy, math.hypot(f[0], f[1]))
        step(s, float(np.linalg.norm(f)), ATT.torque(s.q, s.omega_rad_s, qd), 1e-3, AF)
        if k >= 18000:
            errs.append(np.linalg.norm(s.p_m - pd))
            max_att_err_settled = max(max_att_err_settled, quat.angle_between(s.q, qd))
    fxy_max, _ = CTRL.force_bounds_n()
    assert max_fxy <= fxy_max * (1 + 1e-12)
    assert max(errs) < 0.05
    assert max_att_err_settled < math.radians(1.0)
    # faces the commanded heading
    front = quat.rotate(s.q, [1.0, 0, 0])
    assert abs(math.atan2(front[1], front[0]) - yaw) < math.radians(2)


def test_limit_yaw_error_keeps_the_tilt_and_bounds_the_heading():
    from flightd.control.attitude import limit_yaw_error

    f = np.array([2.0, -1.0, 9.0])
    q = quat.from_yaw(0.2)
    q_d = attitude_reference(f, 0.2 + 3.0)  # 172 degrees of heading error
    out = limit_yaw_error(q_d, q, 0.5)
    np.testing.assert_allclose(quat.rotate(out, [0, 0, 1.0]), f / np.linalg.norm(f), atol=1e-12)
    np.testing.assert_allclose(out, attitude_reference(f, 0.7), atol=1e-12)
    # within the bound: unchanged; the other way round: clamped the other way
    small = attitude_reference(f, 0.5)
    assert limit_yaw_error(small, q, 0.5) is small
    np.testing.assert_allclose(
        limit_yaw_error(attitude_reference(f, 0.2 - 2.0), q, 0.5), attitude_reference(f, -0.3), atol=1e-12
    )


def _fly_from_2m_with_heading_error(limit: bool) -> tuple[float, float]:
    from flightd.control.attitude import limit_yaw_error

    ctrl = PositionController(PositionGains(), AF.mass_kg)
    s = RigidBodyState(p_m=np.array([2.0, 0.0, 1.5]), q=quat.from_yaw(math.radians(170)))
    worst = 0.0
    for k in range(10000):
        if k % 10 == 0:
            f = ctrl.force(s.p_m, s.v_m_s, [0, 0, 1.5], np.zeros(3))
            q_d = attitude_reference(f, 0.0)
        q_fly = limit_yaw_error(q_d, s.q, 0.5) if limit else q_d
        step(s, float(np.linalg.norm(f)), ATT.torque(s.q, s.omega_rad_s, q_fly), 1e-3, AF)
        worst = max(worst, float(np.linalg.norm(s.p_m - [0, 0, 1.5])))
    return worst, float(np.linalg.norm(s.p_m - [0, 0, 1.5]))


def test_tilt_first_stops_the_large_yaw_error_flyaway():
    """2 m from the reference with a 170 deg heading error: eq. 16 alone carries the tilt round
    with the yaw and the vehicle first flies away; with the heading limited it goes straight."""
    worst_raw, _ = _fly_from_2m_with_heading_error(False)
    worst, final = _fly_from_2m_with_heading_error(True)
    assert worst_raw > 3.0  # the failure this guards against
    assert worst <= 2.0 + 1e-6 and final < 0.01
