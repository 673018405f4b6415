"""The link-loss drift bound and the offboard-loss check, pure (flightd/control/link_loss.py)."""

from __future__ import annotations

import math

import pytest

from flightd.config import load_vehicle_config
from flightd.control import link_loss as ll
from flightd.vehicle import mission_exec as mx

G = ll.STANDARD_GRAVITY_M_S2
B = ll.Bounds(tilt_max_deg=35.0, speed_max_m_s=1.0, drift_max_m=5.0)


def test_drift_is_half_g_tan_tilt_t_squared_plus_v_t():
    assert ll.drift_m(1.0, 35.0, 1.0) == pytest.approx(0.5 * G * math.tan(math.radians(35.0)) + 1.0)
    # 45 deg: tan = 1, so the acceleration is g
    assert ll.drift_m(2.0, 45.0, 0.5) == pytest.approx(0.5 * G * 4.0 + 1.0)
    # level: only the speed carries it; no time: nowhere
    assert ll.drift_m(3.0, 0.0, 0.7) == pytest.approx(2.1)
    assert ll.drift_m(0.0, 35.0, 1.0) == 0.0


def test_drift_grows_with_the_square_of_the_timeout():
    d1, d2 = ll.drift_m(1.0, 30.0, 0.0), ll.drift_m(2.0, 30.0, 0.0)
    assert d2 == pytest.approx(4.0 * d1)


@pytest.mark.parametrize(
    ("args", "what"),
    [
        ((-1.0, 35.0, 1.0), "timeout_s"),
        ((math.nan, 35.0, 1.0), "timeout_s"),
        ((1.0, 90.0, 1.0), "tilt_max_deg"),
        ((1.0, math.inf, 1.0), "tilt_max_deg"),
        ((1.0, 35.0, -0.1), "speed_max_m_s"),
        ((True, 35.0, 1.0), "timeout_s"),
    ],
)
def test_drift_refuses_bad_arguments_by_name(args, what):
    with pytest.raises(ValueError, match=what):
        ll.drift_m(*args)


def test_speed_bound_is_reference_speed_plus_cruise_speed():
    assert ll.speed_bound_m_s(0.5, 0.5) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="cruise_speed_m_s"):
        ll.speed_bound_m_s(0.5, math.nan)


def test_px4_defaults_pass_with_the_daemons_defaults():
    text = ll.check_offboard_loss("px4", {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0}, B)
    assert "COM_OF_LOSS_T = 1 s" in text and "4.4 m" in text and "position mode" in text


def test_a_long_px4_timeout_is_refused_naming_parameter_value_drift_and_limit():
    with pytest.raises(ll.LinkLossUnsafe) as e:
        ll.check_offboard_loss("px4", {"COM_OF_LOSS_T": 30.0, "COM_OBL_RC_ACT": 4}, B)
    err = e.value
    assert err.param == "COM_OF_LOSS_T" and err.value == 30.0 and err.limit_m == 5.0
    assert err.drift_m == pytest.approx(ll.drift_m(30.0, 35.0, 1.0))
    msg = str(err)
    assert "COM_OF_LOSS_T = 30 s" in msg and f"{err.drift_m:.1f} m" in msg
    assert "safety.link_loss_drift_max_m = 5 m" in msg
    # the advice is a timeout that passes, and the one just above it does not
    t_max = float(msg.rsplit("<= ", 1)[1].removesuffix(" s"))
    assert ll.drift_m(t_max, 35.0, 1.0) <= 5.0 < ll.drift_m(t_max + 0.02, 35.0, 1.0)


@pytest.mark.parametrize(
    ("code", "safe"),
    [(0, True), (1, False), (2, False), (3, True), (4, True), (5, True), (6, False), (7, False), (9, False)],
)
def test_px4_loss_actions_hold_land_or_return_only(code, safe):
    values = {"COM_OF_LOSS_T": 0.5, "COM_OBL_RC_ACT": code}
    if safe:
        assert ll.check_offboard_loss("px4", values, B)
    else:
        with pytest.raises(ll.LinkLossUnsafe, match=f"COM_OBL_RC_ACT = {code} ") as e:
            ll.check_offboard_loss("px4", values, B)
        assert e.value.param == "COM_OBL_RC_ACT" and math.isnan(e.value.drift_m)


def test_ardupilot_default_timeout_is_refused_and_a_short_one_passes():
    with pytest.raises(ll.LinkLossUnsafe, match="GUID_TIMEOUT = 3 s") as e:
        ll.check_offboard_loss("ardupilot", {"GUID_TIMEOUT": 3.0}, B)
    assert e.value.drift_m > 30.0
    text = ll.check_offboard_loss("ardupilot", {"GUID_TIMEOUT": 1.0}, B)
    assert "GUID_TIMEOUT = 1 s" in text and "does not brake" in text


@pytest.mark.parametrize(
    ("autopilot", "values", "what"),
    [
        ("px4", {"COM_OF_LOSS_T": 1.0}, "COM_OBL_RC_ACT missing"),
        ("px4", {"COM_OF_LOSS_T": math.nan, "COM_OBL_RC_ACT": 4}, "COM_OF_LOSS_T"),
        ("ardupilot", {"GUID_TIMEOUT": "3"}, "GUID_TIMEOUT"),
        ("inav", {}, "unknown autopilot"),
    ],
)
def test_garbage_values_are_refused_by_name(autopilot, values, what):
    with pytest.raises(ValueError, match=what):
        ll.check_offboard_loss(autopilot, values, B)


def test_a_negative_timeout_is_unsafe():
    with pytest.raises(ll.LinkLossUnsafe, match="negative"):
        ll.check_offboard_loss("px4", {"COM_OF_LOSS_T": -1.0, "COM_OBL_RC_ACT": 4}, B)


def test_the_daemons_default_bounds_come_from_its_config(tmp_path):
    """The defaults a user gets: tilt 35 deg, speed 0.5 + 0.5 m/s, 5 m; PX4's default passes."""
    f = tmp_path / "v.yaml"
    f.write_text(
        'vehicle: {id: 1, mavlink_url: "udpin://127.0.0.1:14540"}\nzenoh: {listen: [tcp/127.0.0.1:7451]}\n'
    )
    cfg = load_vehicle_config(str(f))
    b = mx.link_loss_bounds(cfg)
    assert b == ll.Bounds(tilt_max_deg=35.0, speed_max_m_s=pytest.approx(1.0), drift_max_m=5.0)
    assert ll.check_offboard_loss("px4", {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0}, b)
