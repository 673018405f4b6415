"""A hover thrust mis-set by 15 %, in lockstep (sim/daemon_lockstep.py: flightd's ControlStep and
planner step against PX4's own inner loop, motors and drag on the 1 kg airframe).

With the hover-thrust estimate, 20 s after the take-off ramp the altitude error is under 5 cm;
without it the same vehicle either never leaves the ground (true thrust 15 % short) or climbs
through z_d (15 % over), so the error is not.
"""

from __future__ import annotations

import copy
import os

import numpy as np
import pytest

from sim.daemon_lockstep import WARMUP_S, run_mission
from sim.scenario.scenario import load_scenario

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HOVER_S = 20.0


def _hover_case(thrust_scale: float, enabled: bool):
    sc = copy.deepcopy(load_scenario(os.path.join(REPO, "configs", "hover-mismatch.yaml")))
    sc.vehicles = sc.vehicles[:1]  # one vehicle hovering by a static target
    sc.sim["vehicle_defaults"]["airframe"]["thrust_scale"] = thrust_scale
    over = {"control": {"hover_thrust_estimator": {"enabled": enabled}}}
    res = run_mission(sc, daemon_overrides=over, duration_s=HOVER_S + 5.0, max_time_s=60.0)
    z_d = 1.5
    t_hover = WARMUP_S + z_d / 0.5 + HOVER_S  # the take-off ramp ends, then 20 s
    sel = (res.t_s >= t_hover) & (res.t_s <= t_hover + 3.0)
    z = res.p_m[1][sel, 2]
    # a flight that ended before (failsafe) has lost its altitude for good
    return res, float(np.max(np.abs(z - z_d))) if z.size else float("inf")


@pytest.mark.parametrize(
    "thrust_scale", [0.85, 1.15], ids=["true-thrust-15pc-short", "true-thrust-15pc-over"]
)
def test_estimator_holds_altitude_with_a_mis_set_hover_thrust(thrust_scale):
    res, err = _hover_case(thrust_scale, True)
    assert err < 0.05, (err, res.metrics["failures"])
    true_hover = 0.49 / thrust_scale
    assert res.vehicles[0].hover_thrust_norm == pytest.approx(true_hover, rel=0.03)
    assert not res.vehicles[0].failure


@pytest.mark.parametrize(
    "thrust_scale", [0.85, 1.15], ids=["true-thrust-15pc-short", "true-thrust-15pc-over"]
)
def test_without_the_estimator_the_altitude_is_lost(thrust_scale):
    res, err = _hover_case(thrust_scale, False)
    assert err > 0.05, err
    # short of thrust it never lifts off far enough; over, it climbs out of the geofence
    assert res.vehicles[0].failure in ("take-off timeout",) or res.vehicles[0].failure.startswith("geofence")


# ---- the control step's use of the estimate (pure) ---------------------------------------------


def _step_cfg(tmp_path, **extra):
    import yaml

    from flightd.config import load_vehicle_config

    data = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
        "log": {"flight_log": False},
    }
    for k, v in extra.items():
        data.setdefault(k, {}).update(v)
    path = tmp_path / "v.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_vehicle_config(str(path))


LEVEL = (1.0, 0.0, 0.0, 0.0)


def test_the_estimate_learns_only_airborne_and_restarts_at_take_off(tmp_path):
    from flightd.vehicle.control_step import IDLE, TAKEOFF, TRACK, ControlStep, Plan

    c = ControlStep(_step_cfg(tmp_path))
    assert c.hover_estimator is not None
    c.begin(IDLE, 0.0, (0.0, 0.0, 0.0), 0.0, ground_z_m=0.0)
    for k in range(200):  # on the ground, idle: nothing learnt
        c.step(0.01 * k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), LEVEL)
    assert c.hover_thrust_norm == 0.49
    # airborne, sinking at a steady 0.5 m/s² while the map uses 0.49: the hover thrust is higher
    c.begin(TRACK, 2.0, (0.0, 0.0, 1.5), 0.0, ground_z_m=0.0)
    plan = Plan(np.array([0.0, 0.0, 1.5]), np.zeros(3), 0.0, 2.0)
    t, vz = 2.0, 0.0
    for _ in range(300):
        t += 0.01
        vz -= 0.5 * 0.01
        plan = Plan(plan.p_d_m, plan.v_d_m_s, 0.0, t)
        sp = c.step(t, (0.0, 0.0, 1.5), (0.0, 0.0, vz), LEVEL, (2.0, 0.0, 0.0), True, plan)
    assert c.hover_thrust_norm > 0.5
    assert sp.hover_thrust_norm == c.hover_thrust_norm
    c.begin(TAKEOFF, t, (0.0, 0.0, 0.0), 0.0, ground_z_m=0.0)
    assert c.hover_thrust_norm == 0.49


def test_lift_off_ramp_on_the_ground_and_off_switch(tmp_path):
    from flightd.vehicle.control_step import TAKEOFF, ControlStep

    c = ControlStep(_step_cfg(tmp_path))
    c.begin(TAKEOFF, 0.0, (0.0, 0.0, 0.0), 0.0, ground_z_m=0.0)
    for k in range(1, 201):  # 2 s pinned to the ground while the ramp climbs away
        c.step(0.01 * k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), LEVEL)
    # the ramp passes ground_altitude_m (0.15 m) at 0.3 s; 0.1 / s from then on
    assert c.hover_thrust_norm == pytest.approx(0.49 + 0.1 * 1.7, abs=0.02)
    off = ControlStep(_step_cfg(tmp_path, control={"hover_thrust_estimator": {"enabled": False}}))
    assert off.hover_estimator is None
    off.begin(TAKEOFF, 0.0, (0.0, 0.0, 0.0), 0.0, ground_z_m=0.0)
    for k in range(1, 201):
        off.step(0.01 * k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), LEVEL)
    assert off.hover_thrust_norm == 0.49
    climb = ControlStep(
        _step_cfg(tmp_path, vehicle={"autopilot": "ardupilot", "ardupilot": {"guid_options_thrust": False}})
    )
    assert climb.hover_estimator is None  # the thrust field is a climb rate there


def test_estimate_bounds_must_hold_the_configured_value(tmp_path):
    import yaml

    from flightd.config import validate

    data = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
        "control": {"hover_thrust_estimator": {"max_norm": 0.4}},
    }
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg, problems = validate(str(path))
    assert cfg is None
    assert any(p[1] == "control.hover_thrust_estimator" and "max_norm" in p[2] for p in problems)
