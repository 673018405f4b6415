"""Eq. (1) rigid-body model: RK4 accuracy, saturation, ground contact."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.geometry import quaternion as quat
from sim.airframe import DEFAULT_AIRFRAME as AF
from sim.airframe import Airframe
from sim.dynamics import RigidBodyState, step

G = AF.gravity_m_s2


def test_free_fall_is_exact_parabola():
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 100.0]), v_m_s=np.array([1.0, 0.0, 0.0]))
    for _ in range(1000):
        step(s, 0.0, np.zeros(3), 1e-3, AF)
    assert s.p_m[2] == pytest.approx(100.0 - 0.5 * G, abs=1e-9)
    assert s.p_m[0] == pytest.approx(1.0, abs=1e-12)
    assert s.v_m_s[2] == pytest.approx(-G, abs=1e-9)


def test_hover_thrust_holds():
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 2.0]))
    for _ in range(2000):
        step(s, AF.mass_kg * G, np.zeros(3), 1e-3, AF)
    np.testing.assert_allclose(s.p_m, [0, 0, 2.0], atol=1e-9)
    assert AF.hover_thrust_norm == pytest.approx(AF.mass_kg * G / AF.max_thrust_n)


def test_constant_body_rate_rotates_exactly_and_stays_unit():
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 50.0]), omega_rad_s=np.array([0.0, 0.0, 1.0]))
    for _ in range(1000):
        step(s, AF.mass_kg * G, np.zeros(3), 1e-3, AF)
    assert abs(np.linalg.norm(s.q) - 1.0) < 1e-12
    assert quat.angle_between(s.q, quat.from_yaw(1.0)) < 1e-9


def test_torque_free_asymmetric_body_conserves_angular_momentum():
    af = Airframe(inertia_kg_m2=np.array([0.01, 0.015, 0.02]), max_torque_nm=np.array([1.0, 1.0, 1.0]))
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 1e3]), omega_rad_s=np.array([3.0, 0.1, 2.0]))
    h0 = quat.rotate(s.q, af.inertia_kg_m2 * s.omega_rad_s)
    for _ in range(2000):
        step(s, 0.0, np.zeros(3), 1e-3, af)
    h1 = quat.rotate(s.q, af.inertia_kg_m2 * s.omega_rad_s)
    np.testing.assert_allclose(h1, h0, atol=1e-8)


def test_saturation_limits_thrust_and_torque():
    dt = 1e-6  # one tiny step: the change of state is the saturated derivative times dt
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 10.0]))
    step(s, 1e3, np.array([5.0, -5.0, 0.01]), dt, AF)
    assert s.v_m_s[2] / dt == pytest.approx(AF.max_thrust_n / AF.mass_kg - G, rel=1e-6)
    np.testing.assert_allclose(
        s.omega_rad_s / dt,
        np.array([AF.max_torque_nm[0], -AF.max_torque_nm[1], 0.01]) / AF.inertia_kg_m2,
        rtol=1e-6,
    )
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 10.0]))
    step(s, -3.0, np.zeros(3), dt, AF)  # negative thrust is no thrust: free fall
    assert s.v_m_s[2] / dt == pytest.approx(-G, rel=1e-6)


def test_ground_contact_stops_the_fall_and_reports_impact_speed():
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 0.5]))
    touchdown = None
    for _ in range(2000):
        info = step(s, 0.0, np.zeros(3), 1e-3, AF)
        if info.touchdown:
            touchdown = info.touchdown_speed_m_s
    assert s.p_m[2] == 0.0 and np.all(s.v_m_s == 0.0)
    assert touchdown == pytest.approx(math.sqrt(2 * G * 0.5), rel=0.01)
    # resting on the floor with less thrust than weight: stays put, no new touchdown
    info = step(s, 0.5 * AF.mass_kg * G, np.zeros(3), 1e-3, AF)
    assert info.on_ground and not info.touchdown and s.p_m[2] == 0.0
    # enough thrust lifts it off
    for _ in range(200):
        step(s, 1.5 * AF.mass_kg * G, np.zeros(3), 1e-3, AF)
    assert s.p_m[2] > 0.0
