"""The simulated autopilot's telemetry without sockets: the stream schedule (boot presets,
SET/GET_MESSAGE_INTERVAL for every stream: off, default, a rate) and the builders of PX4's
onboard set (field ranges, ENU/FLU in and NED/FRD out as :mod:`flightd.geometry.frames` gives),
on a vehicle flown by the autopilot model itself (the same per-tick order as ``World.step``)."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from flightd.errors import ConfigError
from flightd.geometry import frames
from flightd.geometry import quaternion as quat
from sim.airframe import PRESETS
from sim.autopilot import make_autopilot, telemetry
from sim.autopilot.attitude_sensor import AttitudeSensor
from sim.autopilot.telemetry import STREAM_IDS, TelemetrySchedule
from sim.config import DEFAULT_TELEMETRY_HZ, PX4_ONBOARD_TELEMETRY_HZ, TELEMETRY_PRESETS, parse_config
from sim.vehicle import SimVehicle

DT_S = 0.001
_ENC = mav.MAVLink(None, srcSystem=1, srcComponent=1)


def _roundtrip(msg):
    """The message as a receiver decodes it (the wire's float32 and integer fields)."""
    return _ENC.decode(bytearray(msg.pack(_ENC)))


def _autopilot(flavour="px4", rates=None, inner_loop="px4"):
    v = SimVehicle(PRESETS["default-1kg"], [1.0, 2.0, 0.0], math.radians(30.0), inner_loop=inner_loop)
    sent: list = []
    ap = make_autopilot(
        flavour,
        v,
        1,
        sent.append,
        telemetry_hz=PX4_ONBOARD_TELEMETRY_HZ if rates is None else rates,
        attitude_sensor=AttitudeSensor(attitude_noise_rad=0.0, gyro_noise_rad_s=0.0),
    )
    return ap, v, sent


def _run(ap, v, t0_s: float, duration_s: float) -> float:
    t = t0_s
    for _ in range(round(duration_s / DT_S)):
        cmd = ap.control(t, DT_S)
        v.step(DT_S, *cmd)
        t += DT_S
        ap.after_step(t, DT_S)
        ap.emit_telemetry(t)
    return t


def _hovering():
    """A PX4 vehicle armed, taken off and holding (HOLD) after 6 s."""
    ap, v, sent = _autopilot()
    ok, why = ap.arm()
    assert ok, why
    ap.on_command_long(
        mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, math.nan)
    )
    t = _run(ap, v, 0.0, 6.0)
    assert not ap.landed and ap.armed, ap.status()
    return ap, v, sent, t


# ----- the schedule ---------------------------------------------------------------------------


def test_every_stream_of_the_presets_is_a_stream_of_the_schedule():
    for preset in TELEMETRY_PRESETS.values():
        assert set(preset) <= set(STREAM_IDS)
    assert set(DEFAULT_TELEMETRY_HZ) < set(PX4_ONBOARD_TELEMETRY_HZ) == set(STREAM_IDS)
    for name, msg_id in STREAM_IDS.items():
        assert mav.mavlink_map[msg_id].msgname == name


def test_the_px4_onboard_schedule_sends_each_stream_at_its_rate():
    sched = TelemetrySchedule(PX4_ONBOARD_TELEMETRY_HZ)
    counts: Counter = Counter()
    t = 0.0
    for k in range(10_000):  # 10 s at 1 kHz
        t = (k + 1) * DT_S
        counts.update(sched.due(t))
    for name, hz in PX4_ONBOARD_TELEMETRY_HZ.items():
        assert abs(counts[name] - hz * 10.0) <= 1, (name, counts[name])


@pytest.mark.parametrize("name", sorted(STREAM_IDS))
def test_set_and_get_message_interval_for_every_stream(name):
    """A rate, off, the default (the preset's, or off for a stream it does not name) and a
    too-fast rate, for each stream; HEARTBEAT cannot be turned off."""
    msg_id = STREAM_IDS[name]
    sched = TelemetrySchedule(DEFAULT_TELEMETRY_HZ)
    default_us = round(1e6 / DEFAULT_TELEMETRY_HZ[name]) if name in DEFAULT_TELEMETRY_HZ else -1
    assert sched.interval_us(msg_id) == default_us
    assert sched.set_interval(msg_id, 200_000, 1.0) == mav.MAV_RESULT_ACCEPTED
    assert sched.interval_us(msg_id) == 200_000
    got = [t for t in (1.0 + k * DT_S for k in range(1001)) if name in sched.due(t)]
    assert len(got) == 6, got  # 5 Hz over [1, 2] s, both ends
    off = sched.set_interval(msg_id, -1, 2.0)
    if name == "HEARTBEAT":
        assert off == mav.MAV_RESULT_DENIED and sched.interval_us(msg_id) == 200_000
    else:
        assert off == mav.MAV_RESULT_ACCEPTED and sched.interval_us(msg_id) == -1
        assert not any(name in sched.due(2.0 + k * DT_S) for k in range(2000))
    assert sched.set_interval(msg_id, 0, 4.0) == mav.MAV_RESULT_ACCEPTED
    assert sched.interval_us(msg_id) == default_us
    assert sched.set_interval(msg_id, 500, 4.0) == mav.MAV_RESULT_DENIED
    assert sched.interval_us(msg_id) == default_us


def test_an_unknown_message_is_unsupported():
    sched = TelemetrySchedule(PX4_ONBOARD_TELEMETRY_HZ)
    assert sched.set_interval(mav.MAVLINK_MSG_ID_GPS_RAW_INT, 100_000, 0.0) == mav.MAV_RESULT_UNSUPPORTED
    assert sched.interval_us(mav.MAVLINK_MSG_ID_GPS_RAW_INT) is None


# ----- the configuration -------------------------------------------------------------------


def test_the_preset_sets_the_boot_rates_and_telemetry_hz_overrides_single_ones():
    cfg = parse_config(
        {
            "vehicle_defaults": {"telemetry_preset": "px4-onboard"},
            "vehicles": [
                {"telemetry_hz": {"ATTITUDE": 10, "HIGHRES_IMU": 0}},
                {"telemetry_preset": "default", "telemetry_hz": {"ODOMETRY": 5}},
                {"flavour": "ardupilot"},
            ],
        }
    )
    a, b, c = cfg.vehicles
    assert a.telemetry_preset == "px4-onboard"
    assert a.telemetry_hz == {**PX4_ONBOARD_TELEMETRY_HZ, "ATTITUDE": 10.0, "HIGHRES_IMU": 0.0}
    assert b.telemetry_hz == {**DEFAULT_TELEMETRY_HZ, "ODOMETRY": 5.0}
    assert c.telemetry_hz == PX4_ONBOARD_TELEMETRY_HZ
    assert parse_config({}).vehicles[0].telemetry_hz == DEFAULT_TELEMETRY_HZ


@pytest.mark.parametrize(
    ("raw", "path", "text"),
    [
        ({"vehicles": [{"telemetry_preset": "px4"}]}, "vehicles[0].telemetry_preset", "'px4'"),
        ({"vehicles": [{"telemetry_preset": 3}]}, "vehicles[0].telemetry_preset", "px4-onboard"),
        (
            {"vehicles": [{"telemetry_preset": ["px4-onboard"]}]},
            "vehicles[0].telemetry_preset",
            "['px4-onboard']",
        ),
        (
            {"vehicle_defaults": {"telemetry_preset": {"a": 1}}},
            "vehicle_defaults.telemetry_preset",
            "{'a': 1}",
        ),
        (
            {"vehicle_defaults": {"telemetry_preset": "onboard"}},
            "vehicle_defaults.telemetry_preset",
            "'onboard'",
        ),
        ({"vehicles": [{"telemetry_hz": {"TIMESYNC": 5}}]}, "vehicles[0].telemetry_hz.TIMESYNC", "unknown"),
    ],
)
def test_a_bad_preset_is_named(raw, path, text):
    with pytest.raises(ConfigError) as e:
        parse_config(raw)
    assert path in str(e.value) and text in str(e.value), str(e.value)


# ----- the builders ------------------------------------------------------------------------


def test_on_the_ground_every_builder_gives_a_message_with_plausible_fields():
    ap, v, _ = _autopilot()
    _run(ap, v, 0.0, 0.1)
    q_ned = frames.attitude_enu_flu_to_ned_frd_wxyz(v.state.q)
    imu = _roundtrip(ap.msg_highres_imu())
    # an accelerometer at rest reads +g upwards: -g on FRD z, level
    assert imu.zacc == pytest.approx(-PRESETS["default-1kg"].gravity_m_s2, abs=1e-3)
    assert abs(imu.xacc) < 1e-3 and abs(imu.yacc) < 1e-3
    assert imu.abs_pressure == pytest.approx(telemetry.pressure_hpa(488.0), rel=1e-6)
    assert 900.0 < imu.abs_pressure < 1013.25 and imu.pressure_alt == pytest.approx(488.0)
    # heading 60° NED: the field's north component along body x and -y
    assert math.hypot(imu.xmag, imu.ymag) == pytest.approx(0.21, abs=1e-6)
    assert imu.xmag == pytest.approx(0.21 * math.cos(math.radians(60.0)), abs=1e-3)
    assert imu.ymag == pytest.approx(-0.21 * math.sin(math.radians(60.0)), abs=1e-3)
    assert imu.zmag == pytest.approx(0.43, abs=1e-6)
    odo = _roundtrip(ap.msg_odometry())
    assert (odo.frame_id, odo.child_frame_id) == (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD)
    assert (odo.x, odo.y, odo.z) == pytest.approx((2.0, 1.0, 0.0), abs=1e-6)
    assert np.allclose(odo.q, q_ned, atol=1e-6)
    alt = _roundtrip(ap.msg_altitude())
    assert alt.altitude_amsl == pytest.approx(488.0) and alt.altitude_relative == pytest.approx(0.0)
    assert math.isnan(alt.altitude_terrain) and math.isnan(alt.bottom_clearance)
    servo = _roundtrip(ap.msg_servo_output_raw())
    assert [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw] == [900] * 4
    hud = _roundtrip(ap.msg_vfr_hud())
    assert hud.heading == 60 and hud.throttle == 0 and hud.groundspeed == pytest.approx(0.0, abs=1e-6)
    assert ap.msg_position_target_local_ned() is None  # no position target on the ground
    att_t = _roundtrip(ap.msg_attitude_target())
    assert att_t.thrust == 0.0 and np.allclose(att_t.q, q_ned, atol=1e-6)
    est = _roundtrip(ap.msg_estimator_status())
    assert est.flags & mav.ESTIMATOR_POS_HORIZ_ABS and est.flags & mav.ESTIMATOR_ATTITUDE
    utm = _roundtrip(ap.msg_utm_global_position())
    assert utm.flight_state == mav.UTM_FLIGHT_STATE_GROUND and utm.relative_alt == 0
    gpi = _roundtrip(ap.msg_global_position_int())
    assert (utm.lat, utm.lon, utm.alt) == (gpi.lat, gpi.lon, gpi.alt)
    bat = _roundtrip(ap.msg_battery_status())
    assert sum(bat.voltages[:4]) == 16200 and bat.voltages[4] == 65535 and bat.battery_remaining == 100
    st = _roundtrip(ap.msg_system_time())
    assert st.time_unix_usec > 1_600_000_000 * 10**6 and st.time_boot_ms == 100
    wind = _roundtrip(ap.msg_wind_cov())
    assert (wind.wind_x, wind.wind_y, wind.wind_z) == (0.0, 0.0, 0.0)


def test_hovering_the_builders_report_the_plant_in_ned_frd():
    ap, v, sent, _t = _hovering()
    s = v.state
    af = v.af
    imu = _roundtrip(ap.msg_highres_imu())
    # hovering: the thrust carries the weight, so the specific force is about g along -z FRD
    assert imu.zacc == pytest.approx(-v.thrust_n / af.mass_kg, rel=1e-5)
    assert -11.0 < imu.zacc < -8.5, imu
    omega_frd = frames.flu_to_frd_xyz(s.omega_rad_s)
    assert (imu.xgyro, imu.ygyro, imu.zgyro) == pytest.approx(omega_frd, abs=1e-6)
    odo = _roundtrip(ap.msg_odometry())
    assert (odo.x, odo.y, odo.z) == pytest.approx(frames.enu_to_ned_xyz(s.p_m), abs=1e-5)
    v_body = frames.flu_to_frd_xyz(quat.rotate_inverse(s.q, s.v_m_s))
    assert (odo.vx, odo.vy, odo.vz) == pytest.approx(v_body, abs=1e-5)
    alt = _roundtrip(ap.msg_altitude())
    assert alt.altitude_local == pytest.approx(s.p_m[2], abs=1e-4) and alt.altitude_local > 2.0
    assert alt.altitude_amsl == pytest.approx(488.0 + s.p_m[2], abs=1e-3)
    # HOLD: the hold point is the position target, in local NED, the yaw in NED
    pt = _roundtrip(ap.msg_position_target_local_ned())
    assert pt.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
    assert (pt.x, pt.y, pt.z) == pytest.approx(frames.enu_to_ned_xyz(ap._hold_p_m), abs=1e-5)
    assert pt.yaw == pytest.approx(math.radians(60.0), abs=1e-3)
    assert pt.type_mask & telemetry._PT_IGNORE_VELOCITY == telemetry._PT_IGNORE_VELOCITY
    # the motors: about the hover thrust each, 1000-2000 us, their mean the collective
    servo = _roundtrip(ap.msg_servo_output_raw())
    pwm = [servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw]
    assert all(1000 < p < 2000 for p in pwm), pwm
    collective = v.thrust_n / af.max_thrust_n
    assert sum(pwm) / 4 == pytest.approx(1000 + 1000 * collective, abs=3)
    hud = _roundtrip(ap.msg_vfr_hud())
    assert hud.throttle == round(100 * collective) and hud.alt == pytest.approx(488.0 + s.p_m[2], abs=1e-3)
    att_t = _roundtrip(ap.msg_attitude_target())
    assert 0.0 < att_t.thrust < 1.0 and att_t.thrust == pytest.approx(ap.last_command[1] / af.max_thrust_n)
    q_d = ap.last_command[0]
    assert np.allclose(att_t.q, frames.attitude_enu_flu_to_ned_frd_wxyz(q_d), atol=1e-6)
    utm = _roundtrip(ap.msg_utm_global_position())
    assert utm.flight_state == mav.UTM_FLIGHT_STATE_AIRBORNE
    assert utm.relative_alt == pytest.approx(1000 * s.p_m[2], abs=2)
    # every stream of the preset was sent while flying
    names = Counter(m.get_type() for m in sent)
    assert set(PX4_ONBOARD_TELEMETRY_HZ) <= set(names), names


def test_an_offboard_position_setpoint_is_the_position_target():
    ap, v, _, t = _hovering()
    p_ned = (3.0, -1.0, -2.5)
    m = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b0000_1001_1111_1000, *p_ned, 0, 0, 0, 0, 0, 0, 0.5, 0
    )
    for _ in range(5):
        ap.on_set_position_target_local_ned(m)
        t = _run(ap, v, t, 0.05)
    ok, why = ap.set_mode("OFFBOARD")
    assert ok, why
    _run(ap, v, t, 0.05)
    pt = _roundtrip(ap.msg_position_target_local_ned())
    assert (pt.x, pt.y, pt.z) == pytest.approx(p_ned, abs=1e-5)
    assert pt.yaw == pytest.approx(0.5, abs=1e-6)


def test_the_motor_mix_turns_the_vehicle_the_way_the_torque_asks():
    """PX4's quad-X order (1 front right, 2 rear left, 3 front left, 4 rear right; 1 and 2 spin
    counter-clockwise): roll right raises the left motors, pitch up the front ones, yaw right
    (FRD z) the counter-clockwise ones, each about the collective."""
    c = 0.5
    assert telemetry.motor_commands(c, (0.0, 0.0, 0.0)) == (c, c, c, c)
    m1, m2, m3, m4 = telemetry.motor_commands(c, (0.4, 0.0, 0.0))
    assert m2 > c and m3 > c and m1 < c and m4 < c
    m1, m2, m3, m4 = telemetry.motor_commands(c, (0.0, 0.4, 0.0))
    assert m1 > c and m3 > c and m2 < c and m4 < c
    m1, m2, m3, m4 = telemetry.motor_commands(c, (0.0, 0.0, 0.4))
    assert m1 > c and m2 > c and m3 < c and m4 < c
    for torque in [(0.3, -0.2, 0.1), (-1.0, 1.0, -1.0)]:
        assert sum(telemetry.motor_commands(c, torque)) == pytest.approx(4 * c)


def test_the_builders_convert_random_states_as_the_frames_module_does():
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = quat.normalize(rng.normal(size=4))
        p = rng.normal(size=3) * 10
        vel = rng.normal(size=3) * 3
        omega_frd = list(rng.normal(size=3))
        q_ned = list(frames.attitude_enu_flu_to_ned_frd_wxyz(q))
        odo = telemetry.odometry(1.0, p, vel, q, q_ned, omega_frd)
        assert np.allclose((odo.x, odo.y, odo.z), frames.enu_to_ned(p))
        assert np.allclose((odo.vx, odo.vy, odo.vz), frames.flu_to_frd(quat.rotate_inverse(q, vel)))
        f_flu = rng.normal(size=3)
        imu = telemetry.highres_imu(1.0, f_flu, omega_frd, q, 500.0)
        assert np.allclose((imu.xacc, imu.yacc, imu.zacc), frames.flu_to_frd(f_flu))
        mag_ned = frames.enu_to_ned(telemetry.MAG_ENU_GAUSS)
        # the body field rotated back by the NED/FRD attitude is the NED field
        body = np.array((imu.xmag, imu.ymag, imu.zmag))
        assert np.allclose(quat.rotate(np.array(q_ned), body), mag_ned, atol=1e-12)
        pt = telemetry.position_target_local_ned(1.0, p, vel, 0.3)
        assert np.allclose((pt.x, pt.y, pt.z), frames.enu_to_ned(p))
        assert np.allclose((pt.vx, pt.vy, pt.vz), frames.enu_to_ned(vel))
        assert pt.yaw == pytest.approx(frames.yaw_enu_to_ned(0.3))
        hud = telemetry.vfr_hud(p, vel, 0.3, 0.5, 500.0)
        assert hud.climb == vel[2] and hud.groundspeed == pytest.approx(math.hypot(vel[0], vel[1]))
        assert 0 <= hud.heading < 360
