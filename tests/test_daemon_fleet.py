"""Two daemon processes around a static target reach the formation, in full stack.

Simulator with two PX4 vehicles started at unequal bearings; both daemons autostart (a fleet
launched together). Pass criteria are the scenario metrics' own thresholds
(:class:`sim.scenario.metrics.Criteria`): every target distance within
``settle_distance_tol_m`` of d_iT and the spacing within ``settle_spacing_tol_deg`` of the
symmetric 180 deg, held for 5 s; the two never closer than the safety distance. Then one daemon
is killed: the other drops it from the planner (visible in its published state), and a
``land`` to ``all`` lands the rest.
"""

from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest

from sim.scenario.metrics import Criteria
from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack

R = 1.5
SAFETY = 1.0


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("fleet"))
    s = Stack(
        out,
        [
            {"flavour": "px4", "start_enu_m": [2.0, 0.0, 0.0]},
            {"flavour": "px4", "start_enu_m": [-0.5, 1.8, 0.0]},
        ],
        vehicle_cfg={
            "formation": {"target_distance_m": R, "altitude_m": 1.5},
            "planner": {"safety_distance_m": SAFETY},
            "mission": {"autostart": True},
        },
    )
    try:
        s.start()
        yield s
    finally:
        s.close()


def _snapshot(fleet):
    a, b = fleet.state(1), fleet.state(2)
    pa, pb = np.array(a.position_m), np.array(b.position_m)
    return a, b, pa, pb


def test_two_daemons_reach_the_formation(fleet):
    crit = Criteria()
    fleet.wait_mission(1, "track", 120)
    fleet.wait_mission(2, "track", 120)
    min_sep = math.inf
    good_since = None
    deadline = time.monotonic() + 120
    bearings = []
    while time.monotonic() < deadline:
        _a, _b, pa, pb = _snapshot(fleet)
        min_sep = min(min_sep, float(np.linalg.norm(pa - pb)))
        da, db = float(np.linalg.norm(pa[:2])), float(np.linalg.norm(pb[:2]))
        ang = abs(math.degrees(math.atan2(pa[1], pa[0]) - math.atan2(pb[1], pb[0]))) % 360
        spacing_err = abs(min(ang, 360 - ang) - 180.0)
        ok = (
            abs(da - R) <= crit.settle_distance_tol_m
            and abs(db - R) <= crit.settle_distance_tol_m
            and spacing_err <= crit.settle_spacing_tol_deg
        )
        if ok:
            good_since = good_since or time.monotonic()
            bearings.append((time.monotonic(), math.atan2(pa[1], pa[0])))
            if time.monotonic() - good_since >= 5.0:
                break
        else:
            good_since = None
            bearings = []
        time.sleep(0.1)
    assert good_since is not None and time.monotonic() - good_since >= 5.0, (
        f"formation not reached: d1={da:.2f} d2={db:.2f} spacing error {spacing_err:.1f} deg"
    )
    assert min_sep >= SAFETY, min_sep
    # it circles counter-clockwise (the configured direction)
    t = np.array([x[0] for x in bearings])
    th = np.unwrap(np.array([x[1] for x in bearings]))
    rate = np.polyfit(t - t[0], th, 1)[0]
    assert rate > 0.05, rate
    # both publish their formation slot for the 2-vehicle formation
    assert {fleet.state(1).formation_slot, fleet.state(2).formation_slot} == {0, 1}


def test_lost_peer_is_dropped_and_the_rest_lands(fleet):
    # both flying the formation (whether or not the test before ran)
    fleet.wait_mission(1, "track", 120)
    fleet.wait_mission(2, "track", 120)
    st = fleet.wait(
        lambda: (s := fleet.state(1)) and s.peers_active == (2,) and s,
        15,
        "vehicle 1 flying in formation with peer 2",
    )
    assert st.peers_avoided == ()
    fleet.stop_daemon(2, timeout_s=5, sig=signal.SIGKILL)
    st = fleet.wait(
        lambda: (s := fleet.state(1)) and "peer 2 lost" in s.last_error and s,
        15,
        "vehicle 1 reports peer 2 lost",
    )
    assert st.mission_state in ("track", "hold")
    fleet.wait(lambda: fleet.state(1).formation_slot == 0, 5, "vehicle 1 alone in the formation")
    # the state says so too: 2 no longer in the formation, its last position still avoided (it
    # was killed in the air and has not been seen on the ground)
    st = fleet.state(1)
    assert st.peers_active == () and st.peers_avoided == (2,), (st.peers_active, st.peers_avoided)
    fleet.command("land", "all")
    fleet.wait_mission(1, ("landed", "preflight", "ready"), 60)
    rc = fleet.stop_daemon(1, timeout_s=20)
    assert rc == 0
