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


@pytest.mark.parametrize("thrust_scale", [0.85, 1.15], ids=["true-thrust-15pc-short", "true-thrust-15pc-over"])
def test_estimator_holds_altitude_with_a_mis_set_hover_thrust(thrust_scale):
    res, err = _hover_case(thrust_scale, True)
    assert err < 0.05, (err, res.metrics["failures"])
    true_hover = 0.49 / thrust_scale
    assert res.vehicles[0].hover_thrust_norm == pytest.approx(true_hover, rel=0.03)
    assert not res.vehicles[0].failure


@pytest.mark.parametrize("thrust_scale", [0.85, 1.15], ids=["true-thrust-15pc-short", "true-thrust-15pc-over"])
def test_without_the_estimator_the_altitude_is_lost(thrust_scale):
    res, err = _hover_case(thrust_scale, False)
    assert err > 0.05, err
    # short of thrust it never lifts off far enough; over, it climbs out of the geofence
    assert res.vehicles[0].failure in ("take-off timeout",) or res.vehicles[0].failure.startswith("geofence")
