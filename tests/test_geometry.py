"""Quaternion and frame conventions: properties plus hand-checked cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from flightd.geometry import frames
from flightd.geometry import quaternion as quat

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


@st.composite
def unit_quats(draw):
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0, 0, 0])
    return q / np.linalg.norm(q)


@given(unit_quats(), unit_quats(), vec3)
def test_product_composes_rotations(a, b, v):
    lhs = quat.rotate(quat.multiply(a, b), v)
    rhs = quat.rotate(a, quat.rotate(b, v))
    np.testing.assert_allclose(lhs, rhs, atol=1e-9 * (1 + np.linalg.norm(v)))


@given(unit_quats(), vec3)
def test_rotation_matrix_matches_rotate_and_inverse(q, v):
    np.testing.assert_allclose(
        quat.to_rotation_matrix(q) @ v, quat.rotate(q, v), atol=1e-9 * (1 + np.linalg.norm(v))
    )
    np.testing.assert_allclose(
        quat.rotate_inverse(q, quat.rotate(q, v)), v, atol=1e-9 * (1 + np.linalg.norm(v))
    )


@given(unit_quats())
def test_log_exp_round_trip(q):
    q = quat.positive(q)
    back = quat.exp(quat.log(q))
    assert quat.angle_between(q, back) < 1e-6


@given(angle, st.floats(-1.5, 1.5), angle)
def test_euler_zyx_round_trip(r, p, y):
    q = quat.from_euler_zyx(r, p, y)
    r2, p2, y2 = quat.to_euler_zyx(q)
    assert quat.angle_between(q, quat.from_euler_zyx(r2, p2, y2)) < 1e-6
    assert abs(p - p2) < 1e-6


def test_euler_hand_checked():
    # yaw 90 deg about z takes x onto y
    np.testing.assert_allclose(
        quat.rotate(quat.from_euler_zyx(0, 0, math.pi / 2), [1, 0, 0]), [0, 1, 0], atol=1e-12
    )
    # positive pitch about y takes x towards -z (nose down in a z-up frame)
    np.testing.assert_allclose(
        quat.rotate(quat.from_euler_zyx(0, math.pi / 2, 0), [1, 0, 0]), [0, 0, -1], atol=1e-12
    )


@given(st.tuples(finite, finite, finite).map(np.array).filter(lambda v: np.linalg.norm(v) > 1e-3))
@example(np.array([0.0, 1e-5, -89.0]))  # nearly opposite to a: 1 + a·b cancels
def test_shortest_arc_maps_a_onto_b(v):
    b = v / np.linalg.norm(v)
    a = np.array([0.0, 0.0, 1.0])
    q = quat.shortest_arc(a, b)
    np.testing.assert_allclose(quat.rotate(q, a), b, atol=1e-9)
    assert q[0] >= -1e-12
    # shortest: the angle is exactly the angle between the vectors
    assert abs(quat.angle_between(quat.IDENTITY, q) - math.acos(np.clip(b[2], -1, 1))) < 1e-6


def test_shortest_arc_antiparallel_is_half_turn():
    q = quat.shortest_arc(np.array([0.0, 0, 1]), np.array([0.0, 0, -1]))
    np.testing.assert_allclose(quat.rotate(q, [0, 0, 1]), [0, 0, -1], atol=1e-12)


def test_normalize_rejects_garbage():
    for norm in (quat.normalize, quat.normalize_wxyz):
        with pytest.raises(ValueError):
            norm(np.zeros(4))
        with pytest.raises(ValueError):
            norm(np.array([np.nan, 0, 0, 1]))
    assert not quat.is_finite_unit([1, 0, 0])
    assert not quat.is_finite_unit([np.inf, 0, 0, 0])
    assert not quat.is_finite_unit([2, 0, 0, 0])
    assert quat.is_finite_unit([1, 0, 0, 0])


# ---- frames -------------------------------------------------------------------------------


@given(vec3)
def test_position_round_trips(v):
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)


@given(vec3)
def test_the_plain_float_conversions_match_the_array_ones(v):
    for plain, arr in (
        (frames.enu_to_ned_xyz, frames.enu_to_ned),
        (frames.flu_to_frd_xyz, frames.flu_to_frd),
    ):
        for arg in (v, tuple(v.tolist())):
            got = plain(arg)
            assert all(type(x) is float for x in got)
            np.testing.assert_array_equal(got, arr(v))


@given(vec3, st.tuples(finite, finite, finite, finite))
def test_the_plain_float_exp_and_normalize_match_the_array_ones(v, q):
    for arg in (v, tuple(v.tolist())):
        assert quat.exp_wxyz(arg) == tuple(quat.exp(v).tolist())
    assert quat.exp_wxyz((1e-13, 0.0, -1e-13)) == tuple(quat.exp(np.array([1e-13, 0.0, -1e-13])).tolist())
    try:
        want = tuple(quat.normalize(np.array(q)).tolist())
    except ValueError:
        with pytest.raises(ValueError):
            quat.normalize_wxyz(q)
    else:
        assert quat.normalize_wxyz(q) == want


def test_position_hand_checked():
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    batch = frames.enu_to_ned(np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]))
    np.testing.assert_array_equal(batch, [[2.0, 1.0, -3.0], [5.0, 4.0, -6.0]])


@given(unit_quats())
def test_attitude_round_trip(q):
    back = frames.attitude_ned_frd_to_enu_flu(frames.attitude_enu_flu_to_ned_frd(q))
    assert quat.angle_between(q, back) < 1e-9


@given(unit_quats(), vec3)
def test_attitude_conversion_is_consistent_with_vector_conversion(q, v_flu):
    """Rotating a body vector then converting equals converting then rotating."""
    q_ned = frames.attitude_enu_flu_to_ned_frd(q)
    lhs = frames.enu_to_ned(quat.rotate(q, v_flu))
    rhs = quat.rotate(q_ned, frames.flu_to_frd(v_flu))
    np.testing.assert_allclose(lhs, rhs, atol=1e-9 * (1 + np.linalg.norm(v_flu)))


def test_facing_north_in_enu_is_yaw_zero_in_ned():
    q_enu = quat.from_yaw(math.pi / 2)  # body x along ENU +y = north
    roll, pitch, yaw = frames.attitude_to_euler_ned_deg(q_enu)
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9 and abs(yaw) < 1e-9
    q_east = quat.from_yaw(0.0)  # facing east: NED yaw +90
    assert abs(frames.attitude_to_euler_ned_deg(q_east)[2] - 90.0) < 1e-9
    assert abs(frames.yaw_enu_to_ned(math.pi / 2)) < 1e-12
    assert abs(frames.yaw_enu_to_ned(0.0) - math.pi / 2) < 1e-12


def test_nose_down_in_flu_is_negative_pitch_in_ned():
    """Facing north, nose down: the thrust axis tilts north; the autopilot reports pitch < 0."""
    q_north = quat.from_yaw(math.pi / 2)
    # nose down in FLU is a positive rotation about body +y (left): x goes towards -z
    q = quat.multiply(q_north, quat.from_axis_angle([0, 1, 0], math.radians(10)))
    front = quat.rotate(q, [1.0, 0, 0])
    assert front[2] < 0  # nose below the horizon in ENU
    thrust = quat.rotate(q, [0, 0, 1.0])
    assert thrust[1] > 0  # thrust leans north
    roll, pitch, yaw = frames.attitude_to_euler_ned_deg(q)
    assert pitch == pytest.approx(-10.0, abs=1e-9)
    assert roll == pytest.approx(0.0, abs=1e-9) and yaw == pytest.approx(0.0, abs=1e-9)
    # a right roll (FRD roll > 0) leans thrust east
    q_right = frames.euler_ned_deg_to_attitude(10.0, 0.0, 0.0)
    assert quat.rotate(q_right, [0, 0, 1.0])[0] > 0


@settings(max_examples=50)
@given(angle, st.floats(-1.4, 1.4), angle)
def test_euler_ned_round_trip(r, p, y):
    q = frames.euler_ned_deg_to_attitude(math.degrees(r), math.degrees(p), math.degrees(y))
    r2, p2, y2 = frames.attitude_to_euler_ned_deg(q)
    q2 = frames.euler_ned_deg_to_attitude(r2, p2, y2)
    assert quat.angle_between(q, q2) < 1e-6


@settings(derandomize=True, max_examples=100, deadline=None)
@given(st.lists(st.floats(allow_nan=False), min_size=3, max_size=4))
def test_as_floats_gives_the_same_floats_for_every_kind_of_vector(v):
    """Tuples, lists, float and int arrays: the same tuple of Python floats; text is refused."""
    want = tuple(float(x) for x in v)
    for form in (tuple(v), list(v), np.array(v)):
        got = quat.as_floats(form)
        assert got == want and all(type(x) is float for x in got)
    ints = quat.as_floats(np.array([1, 2, 3]))
    assert ints == (1.0, 2.0, 3.0) and all(type(x) is float for x in ints)
    for text in ("123", b"123", bytearray(b"123")):
        with pytest.raises(TypeError):
            quat.as_floats(text)
