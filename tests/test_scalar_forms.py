"""The control tick's plain-float forms (``*_wxyz``, ``*_xyz``, snapshots).

The tick runs on float tuples because NumPy calls are slow on cold caches; the array functions
wrap the same code, so comparing the two would prove nothing. These tests check each plain-float
form against an independent reference (a rotation, a NumPy transcription of the equation, the
encoded values), that it takes tuples and arrays alike, and the edge cases it documents.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.config import load_vehicle_config
from flightd.control.position import (
    PositionController,
    PositionGains,
    attitude_reference_wxyz,
    thrust_norm,
)
from flightd.control.velocity import VelocityLagCompensator
from flightd.errors import DecodeError
from flightd.geometry import frames
from flightd.geometry import quaternion as quat
from flightd.io.cdr import Pose, decode_pose_values, encode_pose_stamped, encode_raw
from flightd.vehicle.control_step import ControlStep, Plan
from flightd.vehicle.safety import Geofence
from flightd.vehicle.state import MocapTrack

RNG = np.random.default_rng(7)


def unit_quats(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _left_matrix(a: np.ndarray) -> np.ndarray:
    """The Hamilton product as a matrix: ``a ⊗ b == L(a) @ b`` ([w, x, y, z])."""
    w, x, y, z = a
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def test_quaternion_forms_agree_and_take_tuples():
    for a, b in zip(unit_quats(50), unit_quats(50), strict=True):
        m = quat.multiply_wxyz(tuple(a.tolist()), tuple(b.tolist()))
        assert isinstance(m, tuple) and all(type(x) is float for x in m)
        np.testing.assert_allclose(m, _left_matrix(a) @ b, atol=1e-15)
        assert quat.multiply_wxyz(a, b) == m  # arrays in: the same floats
        # the product of unit quaternions rotates like the two rotations in turn
        v = RNG.normal(size=3)
        np.testing.assert_allclose(quat.rotate(np.array(m), v), quat.rotate(a, quat.rotate(b, v)), atol=1e-12)
        # the body z axis is the rotated e_z, from a tuple or an array
        z_axis = quat.rotate(a, np.array([0.0, 0.0, 1.0]))
        np.testing.assert_allclose(quat.body_z_wxyz(tuple(a.tolist())), z_axis, atol=1e-15)
        np.testing.assert_allclose(quat.body_z_wxyz(a), z_axis, atol=1e-15)
    assert quat.from_yaw_wxyz(math.pi) == pytest.approx((0.0, 0.0, 0.0, 1.0), abs=1e-15)
    # a yaw of 0.3 rad turns the x axis by 0.3 rad about +z
    east = quat.rotate(np.array(quat.from_yaw_wxyz(0.3)), np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(east, [math.cos(0.3), math.sin(0.3), 0.0], atol=1e-15)


@pytest.mark.parametrize(
    "a",
    [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), tuple(np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25))],
)
def test_shortest_arc_tuple_form_including_the_half_turn(a):
    for b in [*(tuple(v / np.linalg.norm(v)) for v in RNG.normal(size=(20, 3))), a, tuple(-x for x in a)]:
        q = quat.shortest_arc_wxyz(a, b)
        assert abs(math.sqrt(sum(x * x for x in q)) - 1.0) < 1e-12
        np.testing.assert_allclose(quat.rotate(np.array(q), np.array(a)), b, atol=1e-9)
        # the shortest one: it turns by exactly the angle between a and b
        angle = 2.0 * math.atan2(math.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2), abs(q[0]))
        assert angle == pytest.approx(math.acos(max(-1.0, min(1.0, float(np.dot(a, b))))), abs=1e-6)
        assert quat.shortest_arc_wxyz(np.array(a), np.array(b)) == q  # arrays in: the same floats
    # a == b: the identity exactly
    assert quat.shortest_arc_wxyz(a, a) == (1.0, 0.0, 0.0, 0.0)


def test_euler_ned_from_tuple_equals_from_array():
    for q in unit_quats(50):
        q_ned = frames.attitude_enu_flu_to_ned_frd_wxyz(tuple(q))
        assert q_ned[0] >= 0.0
        # the same rotation seen in NED/FRD: a body vector (FRD) goes where the ENU/FLU attitude
        # takes the same vector (FLU: y and z flipped), written in NED
        for v_frd in RNG.normal(size=(3, 3)):
            world_enu = quat.rotate(q, v_frd * np.array([1.0, -1.0, -1.0]))
            want_ned = np.array([world_enu[1], world_enu[0], -world_enu[2]])
            np.testing.assert_allclose(quat.rotate(np.array(q_ned), v_frd), want_ned, atol=1e-12)
        t = frames.attitude_to_euler_ned_deg(tuple(q))
        assert t == frames.attitude_to_euler_ned_deg(q)
        # and it is the autopilot's NED/FRD attitude: back through the inverse conversion
        back = frames.euler_ned_deg_to_attitude(*t)
        assert quat.angle_between(back, q) < 1e-9
    assert frames.enu_to_ned_xyz((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert frames.enu_to_ned_xyz(np.array([1.0, 2.0, 3.0])) == tuple(frames.enu_to_ned([1.0, 2.0, 3.0]))


def _sigma_numpy(a: np.ndarray, b_xy: float, b_z: float) -> np.ndarray:
    """Eqs. 3-4 written with NumPy: horizontal part scaled onto the disc, vertical clipped."""
    out = np.array(a, dtype=float)
    n = np.linalg.norm(out[:2])
    if n > b_xy:
        out[:2] *= b_xy / n
    out[2] = np.clip(out[2], -b_z, b_z)
    return out


def _eq5_numpy(g: PositionGains, m: float, grav: float, p, v, pd, vd) -> np.ndarray:
    """Eq. 5 with diagonal gain matrices: ``-m K_t σ_a(K_a ė + K_b σ_b(K_t K_a e + ė)) + m g e_z``."""
    kt, ka, kb = (np.diag(np.asarray(k, dtype=float)) for k in (g.k_t, g.k_a, g.k_b))
    e, ed = p - pd, v - vd
    inner = _sigma_numpy(kt @ ka @ e + ed, g.b_xy, g.b_z)
    return -m * kt @ _sigma_numpy(ka @ ed + kb @ inner, g.a_xy, g.a_z) + np.array([0.0, 0.0, m * grav])


def test_position_controller_force_xyz_equals_eq5_and_keeps_the_bound():
    # different gains per axis, so that a mixed-up axis shows
    gains = PositionGains(k_t=[1.0, 1.0, 1.5], k_a=[2.0, 2.0, 2.5], k_b=[1.0, 1.0, 0.8])
    pc = PositionController(gains, 1.2)
    fxy_max, fz_max = pc.force_bounds_n()
    for _ in range(200):
        p, v, pd, vd = (RNG.normal(scale=5.0, size=3) for _ in range(4))
        f = pc.force_xyz(tuple(p), tuple(v), tuple(pd), tuple(vd))
        np.testing.assert_allclose(
            f, _eq5_numpy(gains, 1.2, pc.gravity_m_s2, p, v, pd, vd), rtol=0, atol=1e-12
        )
        assert pc.force_xyz(p, v, pd, vd) == f  # arrays in: the same floats
        assert math.hypot(f[0], f[1]) <= fxy_max + 1e-9
        assert abs(f[2] - 1.2 * pc.gravity_m_s2) <= fz_max + 1e-9
        # the attitude points the thrust axis along the force, the front turned by the yaw on top
        # of the shortest tilt; the thrust is |F| / m as a fraction of hover (PX4 convention)
        q_d = np.array(attitude_reference_wxyz(f, 0.4))
        f_hat = np.array(f) / np.linalg.norm(f)
        np.testing.assert_allclose(quat.rotate(q_d, np.array([0.0, 0.0, 1.0])), f_hat, atol=1e-12)
        q_tilt = quat.shortest_arc(np.array([0.0, 0.0, 1.0]), f_hat)
        np.testing.assert_allclose(
            quat.rotate(q_d, np.array([1.0, 0.0, 0.0])),
            quat.rotate(q_tilt, np.array([math.cos(0.4), math.sin(0.4), 0.0])),
            atol=1e-12,
        )
        want = min(1.0, np.linalg.norm(f) / 1.2 * 0.5 / pc.gravity_m_s2)
        assert thrust_norm(f, 1.2, 0.5) == pytest.approx(want, abs=1e-15)
        assert thrust_norm(np.array(f), 1.2, 0.5) == thrust_norm(f, 1.2, 0.5)
    # zero force: the identity attitude (no direction to tilt to)
    assert attitude_reference_wxyz((0.0, 0.0, 0.0), 0.0) == (1.0, 0.0, 0.0, 0.0)


def test_velocity_compensator_against_its_equation():
    tau, dt = 0.04, 0.01
    a, b = VelocityLagCompensator(tau), VelocityLagCompensator(tau)
    q_tilt = quat.from_euler_zyx(0.1, -0.2, 0.3)
    # holding altitude at a tilt: a = g n_xy / n_z with n the thrust axis
    n = quat.rotate(q_tilt, np.array([0.0, 0.0, 1.0]))
    acc = a.g * n[:2] / n[2]
    for k in range(20):
        t = dt * k
        v = (0.1 * k, -0.05 * k, 0.02)
        out = a.update_xyz(t, v, tuple(q_tilt))
        # a constant tilt from the start: the low-pass sits at its steady state
        np.testing.assert_allclose(out, (v[0] + tau * acc[0], v[1] + tau * acc[1], v[2]), atol=1e-12)
        assert b.update_xyz(t, np.array(v), q_tilt) == out  # arrays in: the same floats
    assert a.acc_lp.shape == (2,)
    np.testing.assert_allclose(a.acc_lp, acc, atol=1e-12)
    # level again: the first-order low-pass decays by tau / (tau + dt) per step
    out = a.update_xyz(20 * dt, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(a.acc_lp, acc * tau / (tau + dt), atol=1e-12)
    np.testing.assert_allclose(out[:2], tau * acc * tau / (tau + dt), atol=1e-12)
    # τ = 0 passes the velocity through
    assert VelocityLagCompensator(0.0).update_xyz(0.0, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0)) == (
        1.0,
        2.0,
        3.0,
    )


def test_geofence_tuple_forms():
    fence = Geofence(np.array([-5.0, -5.0, 0.0]), np.array([5.0, 5.0, 4.0]))
    assert fence.clip_xyz((7.0, -9.0, 2.0)) == (5.0, -5.0, 2.0)
    assert fence.clip_xyz(np.array([1.0, 2.0, 3.0])) == (1.0, 2.0, 3.0)
    np.testing.assert_array_equal(fence.clip([7.0, -9.0, 2.0]), fence.clip_xyz((7.0, -9.0, 2.0)))
    assert fence.contains((5.0, -5.0, 0.0)) and not fence.contains((5.01, 0.0, 1.0))
    assert not fence.contains((math.nan, 0.0, 1.0)) and not fence.contains(np.array([0.0, math.inf, 1.0]))


def test_decode_pose_values_gives_back_the_encoded_pose():
    q_in = (math.cos(0.35), 0.0, 0.0, math.sin(0.35))  # yaw 0.7 rad
    payload = encode_pose_stamped(Pose(12.5, "world", np.array([1.0, -2.0, 0.5]), np.array(q_in)))
    stamp, fid, p, q = decode_pose_values(payload)
    assert (stamp, fid) == (12.5, "world")
    assert p == (1.0, -2.0, 0.5) and all(type(x) is float for x in (*p, *q))
    assert q == pytest.approx(q_in, abs=1e-15)
    bad = encode_raw(12, 0, "world", (1.0, 2.0, math.nan), (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(DecodeError, match="position is not finite"):
        decode_pose_values(bad)


def test_mocap_track_snapshot_is_one_tuple_and_arrays_are_copies():
    tr = MocapTrack(0.04)
    assert tr.snapshot is None and tr.position_m is None and tr.q is None
    np.testing.assert_array_equal(tr.velocity_m_s, np.zeros(3))
    assert tr.update(1.00, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), 10.00)
    assert tr.update(1.01, np.array([0.01, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]), 10.01)
    p, q, v = tr.snapshot
    assert p == (0.01, 0.0, 1.0) and q == (1.0, 0.0, 0.0, 0.0)
    assert v[0] == pytest.approx(1.0)  # the first difference starts the filter: 0.01 m in 0.01 s
    arr = tr.position_m
    arr[0] = 99.0  # a reader's array is its own
    assert tr.snapshot[0][0] == 0.01 and tr.position_m[0] == 0.01
    # refusals keep the old snapshot
    before = tr.snapshot
    assert not tr.update(1.02, (1.0, 2.0), (1.0, 0.0, 0.0, 0.0), 10.02)
    assert not tr.update(1.02, ("a", 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 10.02)
    assert not tr.update(1.02, b"abc", (1.0, 0.0, 0.0, 0.0), 10.02)  # three bytes are not a position
    assert not tr.update(1.02, (math.nan, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 10.02)
    assert tr.last_reject == "non-finite or malformed pose" and tr.snapshot is before


def test_control_step_takes_tuples_and_arrays_alike():
    cfg = load_vehicle_config("configs/vehicle-sim-1.yaml")
    a, b = ControlStep(cfg), ControlStep(cfg)
    for s in (a, b):
        s.begin("track", 0.0, (1.5, 0.0, 1.5), 0.0, 0.0)
    plan = Plan(np.array([1.4, 0.2, 1.5]), np.array([0.1, 0.2, 0.0]), 2.0, 0.0)
    q = quat.from_euler_zyx(0.05, -0.02, 0.5)
    for k in range(5):
        t = 0.01 * k
        sa = a.step(t, (1.5, 0.01 * k, 1.5), (0.0, 1.0, 0.0), tuple(q), (0.0, 0.0, 0.0), True, plan)
        sb = b.step(t, np.array([1.5, 0.01 * k, 1.5]), np.array([0.0, 1.0, 0.0]), q, np.zeros(3), True, plan)
        assert sa == sb
    assert isinstance(sa.reference_m, tuple) and isinstance(sa.force_n, tuple)
    assert sa.reference_m == pytest.approx((1.4, 0.2, 1.5)) and sa.finite()
