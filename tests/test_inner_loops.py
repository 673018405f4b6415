"""The simulator's realistic plant as pure modules: PX4's and ArduPilot's inner loops
(sim/inner), the mixer and motors (sim/actuators), and the closed loop (sim/plant)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightd.geometry import quaternion as quat
from sim.actuators import MIX_FACTORS, QuadMotors, curve, curve_inverse, mix, rotor_drag_force_n
from sim.airframe import PRESETS, preset
from sim.dynamics import RigidBodyState
from sim.inner.ardupilot import (
    ARDUPILOT_INNER_DEFAULTS,
    ArduPilotAttitudeControl,
    ArduPilotRateControl,
    sqrt_controller,
)
from sim.inner.px4 import PX4_INNER_DEFAULTS, Px4AttitudeControl, Px4RateControl
from sim.plant import InnerLoopPlant

DT = 0.002


def _roll_step(loop: str, af_name: str, roll_deg: float, params=None, duration_s: float = 3.0):
    af = preset(af_name)
    pl = InnerLoopPlant(af, loop, params)
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 20.0]))
    q_d = quat.from_euler_zyx(math.radians(roll_deg), 0.0, 0.0)
    thrust = af.hover_thrust_norm / math.cos(math.radians(roll_deg))
    rolls = []
    for _ in range(int(duration_s / DT)):
        pl.step(s, q_d, thrust, DT)
        rolls.append(math.degrees(quat.to_euler_zyx(s.q)[0]))
    return np.array(rolls)


def _settle_s(x: np.ndarray, target: float, band: float) -> float:
    out = np.nonzero(np.abs(x - target) > band)[0]
    return 0.0 if len(out) == 0 else (out[-1] + 1) * DT


# ---- PX4 attitude P ------------------------------------------------------------------------
def test_px4_small_roll_error_gives_p_times_error():
    c = Px4AttitudeControl()
    e = math.radians(2.0)
    r = c.update(quat.IDENTITY, quat.from_euler_zyx(e, 0.0, 0.0))
    assert r[0] == pytest.approx(PX4_INNER_DEFAULTS["MC_ROLL_P"] * 2 * math.sin(e / 2), rel=1e-9)
    assert abs(r[1]) < 1e-12 and abs(r[2]) < 1e-12


def test_px4_pure_yaw_error_sees_mc_yaw_p_despite_the_weight():
    c = Px4AttitudeControl()
    e = math.radians(3.0)
    r = c.update(quat.IDENTITY, quat.from_yaw(e))
    # the weight scales the yaw angle, the gain is divided by it: small errors see MC_YAW_P
    assert r[2] == pytest.approx(PX4_INNER_DEFAULTS["MC_YAW_P"] * e, rel=2e-3)


def test_px4_yaw_weight_prioritises_tilt():
    q_d = quat.from_euler_zyx(math.radians(10.0), 0.0, math.radians(60.0))
    full = Px4AttitudeControl({"MC_YAW_WEIGHT": 1.0, "MC_YAW_P": 2.8}).update(quat.IDENTITY, q_d)
    weighted = Px4AttitudeControl({"MC_YAW_WEIGHT": 0.4, "MC_YAW_P": 2.8 * 0.4}).update(quat.IDENTITY, q_d)
    # same yaw gain on the error, but the weighted controller only sees 40 % of the yaw error
    assert abs(weighted[2]) < 0.6 * abs(full[2])


def test_px4_rate_limits_clamp_each_axis():
    c = Px4AttitudeControl({"MC_ROLLRATE_MAX": 50.0, "MC_YAWRATE_MAX": 30.0})
    r = c.update(quat.IDENTITY, quat.from_euler_zyx(math.radians(60.0), 0.0, 0.0))
    assert r[0] == pytest.approx(math.radians(50.0))
    r = c.update(quat.IDENTITY, quat.from_yaw(math.radians(120.0)))
    assert r[2] == pytest.approx(math.radians(30.0))


# ---- PX4 rate PID --------------------------------------------------------------------------
def test_px4_rate_integrator_limited_and_frozen():
    c = Px4RateControl({"MC_RR_INT_LIM": 0.1})
    for _ in range(20000):
        c.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), DT)
    assert c.integral[0] == pytest.approx(0.1)
    c.reset()
    for _ in range(1000):
        c.update((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), DT, landed=True)
    assert c.integral == [0.0, 0.0, 0.0]
    for _ in range(1000):
        c.update(
            (0.0, 0.0, 0.0), (1.0, -1.0, 0.0), DT, sat_pos=(True, False, False), sat_neg=(False, True, False)
        )
    assert c.integral[0] == 0.0 and c.integral[1] == 0.0


def test_px4_rate_proportional_and_gain_k():
    c = Px4RateControl({"MC_ROLLRATE_K": 2.0, "MC_ROLLRATE_I": 0.0, "MC_ROLLRATE_D": 0.0})
    u = c.update((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), DT)
    assert u[0] == pytest.approx(2.0 * PX4_INNER_DEFAULTS["MC_ROLLRATE_P"] * 0.5)


def test_px4_roll_step_settles_in_the_time_the_gain_implies():
    x = _roll_step("px4", "default-1kg", 20.0)
    # attitude P: time constant 1 / MC_ROLL_P; 5 % band after ~3 time constants plus the rate loop
    t = _settle_s(x, 20.0, 1.0)
    assert t < 3.0 / PX4_INNER_DEFAULTS["MC_ROLL_P"] + 0.2, t
    slow = _settle_s(_roll_step("px4", "default-1kg", 20.0, {"MC_ROLL_P": 3.0}), 20.0, 1.0)
    assert slow > 1.5 * t


@pytest.mark.parametrize("name", list(PRESETS))
@pytest.mark.parametrize("loop", ["px4", "ardupilot"])
def test_every_preset_holds_a_roll_step(loop, name):
    x = _roll_step(loop, name, 20.0)
    assert abs(x[-1] - 20.0) < 0.3
    assert x.max() < 26.0


# ---- ArduPilot -----------------------------------------------------------------------------
def test_sqrt_controller_linear_then_square_root():
    assert sqrt_controller(0.01, 4.5, 10.0, 0.0) == pytest.approx(0.045)
    big = sqrt_controller(1.0, 4.5, 10.0, 0.0)
    linear = 10.0 / 4.5**2
    assert big == pytest.approx(math.sqrt(2 * 10.0 * (1.0 - linear / 2)))
    assert sqrt_controller(-1.0, 4.5, 10.0, 0.0) == pytest.approx(-big)
    # never more than the error in one step
    assert sqrt_controller(0.001, 4.5, 10.0, 0.002) <= 0.001 / 0.002 + 1e-12


def test_ardupilot_input_shaping_obeys_the_acceleration_limit():
    c = ArduPilotAttitudeControl({"ATC_ACCEL_R_MAX": 36000.0})
    c.reset(quat.IDENTITY)
    q_d = quat.from_euler_zyx(math.radians(30.0), 0.0, 0.0)
    prev = 0.0
    for _ in range(200):
        c.update(quat.IDENTITY, q_d, (0.0, 0.0, 0.0), DT)
        assert abs(c.target_rate[0] - prev) <= math.radians(360.0) * DT + 1e-9
        prev = c.target_rate[0]


def test_ardupilot_rate_imax():
    c = ArduPilotRateControl({"ATC_RAT_RLL_IMAX": 0.2})
    for _ in range(50000):
        c.update((0.0, 0.0, 0.0), (2.0, 0.0, 0.0), DT)
    assert c.integral[0] == pytest.approx(0.2)


def test_ardupilot_roll_step_slower_with_lower_angle_p():
    fast = _settle_s(_roll_step("ardupilot", "default-1kg", 20.0), 20.0, 1.0)
    slow = _settle_s(_roll_step("ardupilot", "default-1kg", 20.0, {"ATC_ANG_RLL_P": 1.5}), 20.0, 1.0)
    assert fast < 1.0
    assert slow > 1.3 * fast
    assert ARDUPILOT_INNER_DEFAULTS["ATC_ANG_RLL_P"] == 4.5


# ---- actuators -----------------------------------------------------------------------------
def test_motor_lag_time_constant():
    af = preset("default-1kg", motor_time_constant_s=0.05)
    m = QuadMotors(af)
    t63 = None
    for k in range(200):
        thrust, _ = m.step([0.6] * 4, DT)
        if t63 is None and thrust >= (1 - math.exp(-1)) * af.max_thrust_n * curve(0.6, af.thrust_curve_fac):
            t63 = (k + 1) * DT
    assert t63 == pytest.approx(0.05, abs=DT)


def test_thrust_curve_and_its_inverse():
    for fac in (0.0, 0.3, 0.65, 1.0):
        for t in (0.0, 0.1, 0.49, 0.9, 1.0):
            assert curve(curve_inverse(t, fac), fac) == pytest.approx(t, abs=1e-12)
    # a mismatched linearisation delivers less thrust than asked below full throttle
    assert curve(curve_inverse(0.5, 0.0), 0.3) < 0.5


def test_mixer_torque_signs_and_saturation():
    af = preset("default-1kg", motor_time_constant_s=0.0, thrust_curve_fac=0.0)
    for axis in range(3):
        u = [0.0, 0.0, 0.0]
        u[axis] = 0.2
        f, sp, sn = mix(0.5, u, MIX_FACTORS["px4"])
        _, tau = QuadMotors(af).step(f, DT)
        assert tau[axis] > 0 and not any(sp) and not any(sn)
    f, sp, sn = mix(0.9, (1.0, 0.0, 0.0), MIX_FACTORS["px4"])
    assert max(f) <= 1.0 and min(f) >= 0.0 and sp[0] and not sn[0]
    f, sp, sn = mix(0.5, (0.0, 0.0, -2.0), MIX_FACTORS["ardupilot"])
    assert sn[2] and not sp[2]


def test_thrust_scale_and_sag():
    af = preset("default-1kg", motor_time_constant_s=0.0, thrust_scale=0.9, thrust_sag_per_min=0.1)
    m = QuadMotors(af)
    t0, _ = m.step([1.0] * 4, DT)
    assert t0 == pytest.approx(0.9 * af.max_thrust_n, rel=1e-3)
    for _ in range(int(60 / DT)):
        t1, _ = m.step([1.0] * 4, DT)
    assert t1 == pytest.approx(0.9 * 0.9 * af.max_thrust_n, rel=1e-3)
    assert af.true_hover_thrust_norm == pytest.approx(af.hover_thrust_norm / 0.9)


def test_rotor_drag_opposes_velocity():
    af = preset("default-1kg")
    f = rotor_drag_force_n(af, (1.0, 0.0, 0.0, 0.0), (2.0, 0.0, 0.0))
    assert f[0] == pytest.approx(-2.0 * af.rotor_drag_n_s_m[0]) and f[1] == 0.0
    q = quat.from_yaw(math.pi / 2).tolist()
    f = rotor_drag_force_n(af, q, (2.0, 0.0, 0.0))
    assert f[0] == pytest.approx(-2.0 * af.rotor_drag_n_s_m[1])


def test_hover_holds_altitude_with_a_matched_curve():
    af = preset("default-1kg", rotor_drag_n_s_m=np.zeros(3))
    pl = InnerLoopPlant(af, "px4")
    s = RigidBodyState(p_m=np.array([0.0, 0.0, 5.0]))
    for _ in range(int(1.0 / DT)):  # the motors spin up from rest (the vehicle sinks meanwhile)
        pl.step(s, quat.IDENTITY, af.hover_thrust_norm, DT)
    v0 = float(s.v_m_s[2])
    assert v0 < -0.05
    for _ in range(int(1.0 / DT)):
        pl.step(s, quat.IDENTITY, af.hover_thrust_norm, DT)
    assert abs(s.v_m_s[2] - v0) < 1e-6


# ---- configuration and parameters ----------------------------------------------------------
def test_config_inner_loop_and_preset():
    from flightd.errors import ConfigError
    from sim.config import parse_config

    cfg = parse_config(
        {
            "vehicles": [
                {
                    "flavour": "px4",
                    "inner_loop": "px4",
                    "airframe": {"preset": "micro-250g", "thrust_scale": 0.87},
                },
                {"flavour": "ardupilot", "inner_loop": "ardupilot", "params": {"ATC_ANG_RLL_P": 6.0}},
                {"flavour": "px4", "inner_loop": "paper"},
                {"flavour": "px4"},
                {"flavour": "ardupilot"},
                {"flavour": "ardupilot", "inner_loop": "own"},
            ]
        }
    )
    v0, v1, v2, v3, v4, v5 = cfg.vehicles
    assert v0.inner_loop == "px4" and v0.airframe.mass_kg == 0.25 and v0.airframe.thrust_scale == 0.87
    assert v1.params["ATC_ANG_RLL_P"] == 6.0
    assert v2.inner_loop == "paper" and v2.airframe.max_torque_nm.tolist() == [0.5, 0.5, 0.3]
    # without a choice a vehicle flies its flavour's own inner loop
    assert (v3.inner_loop, v4.inner_loop, v5.inner_loop) == ("px4", "ardupilot", "ardupilot")
    with pytest.raises(ConfigError) as e:
        parse_config({"vehicles": [{"flavour": "px4", "inner_loop": "ardupilot"}]})
    assert "vehicles[0].inner_loop" in str(e.value)
    with pytest.raises(ConfigError) as e:
        # the paper loop has no PX4 gains to set
        parse_config({"vehicles": [{"flavour": "px4", "inner_loop": "paper", "params": {"MC_ROLL_P": 5.0}}]})
    assert "vehicles[0].params.MC_ROLL_P" in str(e.value)
    with pytest.raises(ConfigError) as e:
        parse_config({"vehicles": [{"airframe": {"preset": "brick", "thrust_scale": 3.0}}]})
    assert "airframe.preset" in str(e.value) and "airframe.thrust_scale" in str(e.value)


def test_parameter_set_reaches_the_inner_loop():
    from sim.autopilot import make_autopilot
    from sim.vehicle import SimVehicle

    v = SimVehicle(preset("default-1kg"), [0.0, 0.0, 0.0], inner_loop="px4")
    ap = make_autopilot("px4", v, 1, lambda m: None)
    assert ap.params["MC_ROLL_P"] == 6.5 and ap.params["THR_MDL_FAC"] == pytest.approx(0.3)
    assert v.plant.inner.att.gain[0] == 6.5
    ap.params["MC_ROLL_P"] = 3.0
    ap._configure_plant()
    assert v.plant.inner.att.gain[0] == 3.0
    paper = make_autopilot("px4", SimVehicle(preset("paper"), [0.0, 0.0, 0.0]), 2, lambda m: None)
    assert "MC_ROLL_P" not in paper.PARAM_TABLE


def test_vehicle_defaults_give_every_vehicle_its_own_inner_loop():
    from flightd.errors import ConfigError
    from sim.config import parse_config

    cfg = parse_config(
        {
            "vehicle_defaults": {"inner_loop": "own", "airframe": {"preset": "default-1kg"}},
            "vehicles": [{"flavour": "px4"}, {"flavour": "ardupilot", "airframe": {"thrust_scale": 0.9}}],
        }
    )
    px4, ap = cfg.vehicles
    assert (px4.inner_loop, ap.inner_loop) == ("px4", "ardupilot")
    assert ap.airframe.thrust_scale == 0.9 and ap.airframe.max_torque_nm[0] == 1.2
    with pytest.raises(ConfigError) as e:
        parse_config({"vehicle_defaults": {"inner_loop": "betaflight"}})
    assert "vehicle_defaults.inner_loop" in str(e.value)
