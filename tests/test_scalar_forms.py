"""The control tick's plain-float forms (``*_wxyz``, ``*_xyz``, snapshots) against the array forms.

The tick runs on float tuples because NumPy calls are slow on cold caches; the array functions
wrap the same code. These tests pin that both forms take tuples and arrays alike and give the
same numbers, including the edge cases each function documents.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.config import load_vehicle_config
from flightd.control.position import (
    PositionController,
    PositionGains,
    attitude_reference,
    attitude_reference_wxyz,
    thrust_norm,
)
from flightd.control.velocity import VelocityLagCompensator
from flightd.errors import DecodeError
from flightd.geometry import frames
from flightd.geometry import quaternion as quat
from flightd.io.cdr import Pose, decode_pose_stamped, decode_pose_values, encode_pose_stamped, encode_raw
from flightd.vehicle.control_step import ControlStep, Plan
from flightd.vehicle.safety import Geofence
from flightd.vehicle.state import MocapTrack

RNG = np.random.default_rng(7)


def unit_quats(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quaternion_forms_agree_and_take_tuples():
    for a, b in zip(unit_quats(50), unit_quats(50), strict=True):
        m = quat.multiply_wxyz(tuple(a.tolist()), tuple(b.tolist()))
        assert isinstance(m, tuple) and all(type(x) is float for x in m)
        np.testing.assert_allclose(m, quat.multiply(a, b), atol=1e-15)
        # the product of unit quaternions rotates like the two rotations in turn
        v = RNG.normal(size=3)
        np.testing.assert_allclose(quat.rotate(np.array(m), v), quat.rotate(a, quat.rotate(b, v)), atol=1e-12)
        # the body z axis is the rotated e_z, from a tuple or an array
        z_axis = quat.rotate(a, np.array([0.0, 0.0, 1.0]))
        np.testing.assert_allclose(quat.body_z_wxyz(tuple(a.tolist())), z_axis, atol=1e-15)
        np.testing.assert_allclose(quat.body_z_wxyz(a), z_axis, atol=1e-15)
    assert quat.from_yaw_wxyz(math.pi) == pytest.approx((0.0, 0.0, 0.0, 1.0), abs=1e-15)
    np.testing.assert_array_equal(quat.from_yaw(0.3), quat.from_yaw_wxyz(0.3))


@pytest.mark.parametrize(
    "a",
    [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), tuple(np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25))],
)
def test_shortest_arc_tuple_form_including_the_half_turn(a):
    for b in [*(tuple(v / np.linalg.norm(v)) for v in RNG.normal(size=(20, 3))), a, tuple(-x for x in a)]:
        q = quat.shortest_arc_wxyz(a, b)
        assert abs(math.sqrt(sum(x * x for x in q)) - 1.0) < 1e-12
        np.testing.assert_allclose(quat.rotate(np.array(q), np.array(a)), b, atol=1e-9)
        np.testing.assert_array_equal(quat.shortest_arc(np.array(a), np.array(b)), q)
    # a == b: the identity exactly
    assert quat.shortest_arc_wxyz(a, a) == (1.0, 0.0, 0.0, 0.0)


def test_euler_ned_from_tuple_equals_from_array():
    for q in unit_quats(50):
        assert frames.attitude_enu_flu_to_ned_frd_wxyz(tuple(q)) == tuple(
            frames.attitude_enu_flu_to_ned_frd(q)
        )
        assert frames.attitude_enu_flu_to_ned_frd_wxyz(tuple(q))[0] >= 0.0
        t = frames.attitude_to_euler_ned_deg(tuple(q))
        assert t == frames.attitude_to_euler_ned_deg(q)
        # and it is the autopilot's NED/FRD attitude: back through the inverse conversion
        back = frames.euler_ned_deg_to_attitude(*t)
        assert quat.angle_between(back, q) < 1e-9
    assert frames.enu_to_ned_xyz((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert frames.enu_to_ned_xyz(np.array([1.0, 2.0, 3.0])) == tuple(frames.enu_to_ned([1.0, 2.0, 3.0]))


def test_position_controller_force_xyz_equals_force_and_keeps_the_bound():
    # different gains per axis, so that a mixed-up axis shows
    gains = PositionGains(k_t=[1.0, 1.0, 1.5], k_a=[2.0, 2.0, 2.5], k_b=[1.0, 1.0, 0.8])
    pc = PositionController(gains, 1.2)
    fxy_max, fz_max = pc.force_bounds_n()
    for _ in range(200):
        p, v, pd, vd = (RNG.normal(scale=5.0, size=3) for _ in range(4))
        f = pc.force_xyz(tuple(p), tuple(v), tuple(pd), tuple(vd))
        np.testing.assert_allclose(f, pc.force(p, v, pd, vd), rtol=0, atol=1e-12)
        assert math.hypot(f[0], f[1]) <= fxy_max + 1e-9
        assert abs(f[2] - 1.2 * pc.gravity_m_s2) <= fz_max + 1e-9
        # attitude and thrust from the tuple force: the same as from the array
        np.testing.assert_allclose(
            attitude_reference_wxyz(f, 0.4), attitude_reference(np.array(f), 0.4), atol=1e-15
        )
        assert thrust_norm(f, 1.2, 0.5) == thrust_norm(np.array(f), 1.2, 0.5)
    # zero force: the identity attitude (no direction to tilt to)
    assert attitude_reference_wxyz((0.0, 0.0, 0.0), 0.0) == (1.0, 0.0, 0.0, 0.0)


def test_velocity_compensator_forms_agree():
    a, b = VelocityLagCompensator(0.04), VelocityLagCompensator(0.04)
    q_tilt = quat.from_euler_zyx(0.1, -0.2, 0.3)
    for k in range(20):
        t = 0.01 * k
        v = (0.1 * k, -0.05 * k, 0.02)
        out = a.update_xyz(t, v, tuple(q_tilt))
        np.testing.assert_allclose(out, b.update(t, np.array(v), q_tilt), atol=1e-15)
    np.testing.assert_array_equal(a.acc_lp, b.acc_lp)
    assert a.acc_lp.shape == (2,) and np.linalg.norm(a.acc_lp) > 0.5  # a tilted vehicle accelerates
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


def test_decode_pose_values_matches_decode_pose_stamped():
    pose = Pose(12.5, "world", np.array([1.0, -2.0, 0.5]), quat.from_yaw(0.7))
    payload = encode_pose_stamped(pose)
    stamp, fid, p, q = decode_pose_values(payload)
    full = decode_pose_stamped(payload)
    assert (stamp, fid) == (full.stamp_s, full.frame_id) == (12.5, "world")
    assert p == tuple(full.position_m) and q == tuple(full.q)
    # the same refusals, by the same messages
    bad = encode_raw(12, 0, "world", (1.0, 2.0, math.nan), (0.0, 0.0, 0.0, 1.0))
    for fn in (decode_pose_values, decode_pose_stamped):
        with pytest.raises(DecodeError, match="position is not finite"):
            fn(bad)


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
