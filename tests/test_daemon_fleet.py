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

import glob
import math
import os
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


def _flight_log_gaps_s(log_dir: str, t_kill_ns: int) -> dict[str, tuple[float, float]]:
    """topic -> (s from its last message to the kill, its median spacing in s) in the newest
    flight log of ``log_dir``, for every topic with at least 10 messages, read with the mcap
    library's stream reader up to the cut."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    path = max(glob.glob(os.path.join(log_dir, "*.mcap")), key=os.path.getmtime)
    topics, times = {}, {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    times.setdefault(topics[rec.channel_id], []).append(rec.log_time)
        except Exception:  # the cut: no footer (docs/flight-log.md)
            pass
    out = {}
    for topic, ts in times.items():
        if len(ts) >= 10:
            period = float(np.median(np.diff(sorted(ts)))) / 1e9
            out[topic] = ((t_kill_ns - max(ts)) / 1e9, period)
    return out


def test_lost_peer_is_dropped_and_the_rest_lands(fleet):
    """Peer 2's daemon SIGKILLed in the air: vehicle 1 notices within 2 s (the liveliness lease,
    ``flightd.vehicle.daemon.PEER_LEASE_MS``), flies the formation alone and keeps the safety
    distance; vehicle 2's autopilot runs its offboard-loss failsafe. Restarted as systemd
    would, daemon 2 reconnects, finds its vehicle in the air and stays passive."""
    # both flying the formation (whether or not the test before ran)
    fleet.wait_mission(1, "track", 120)
    fleet.wait_mission(2, "track", 120)
    st = fleet.wait(
        lambda: (s := fleet.state(1)) and s.peers_active == (2,) and s,
        15,
        "vehicle 1 flying in formation with peer 2",
    )
    assert st.peers_avoided == ()
    t_kill, t_kill_ns = time.monotonic(), time.time_ns()
    fleet.stop_daemon(2, timeout_s=5, sig=signal.SIGKILL)
    st = fleet.wait(
        lambda: (s := fleet.state(1)) and "peer 2 lost" in s.last_error and s,
        15,
        "vehicle 1 reports peer 2 lost",
    )
    # the state is published at 20 Hz: its arrival adds at most a period to the notice
    assert time.monotonic() - t_kill < 2.0 + 0.1, time.monotonic() - t_kill
    assert st.mission_state in ("track", "hold")
    fleet.wait(lambda: fleet.state(1).formation_slot == 0, 5, "vehicle 1 alone in the formation")
    # the state says so too: 2 no longer in the formation, its last position still avoided (it
    # was killed in the air and has not been seen on the ground)
    st = fleet.state(1)
    assert st.peers_active == () and st.peers_avoided == (2,), (st.peers_active, st.peers_avoided)
    # no data lost: the killed daemon's flight log holds every periodic topic up to at most 1 s
    # before the kill (plus the topic's own period), read with the mcap stream reader
    gaps = _flight_log_gaps_s(os.path.join(fleet.out_dir, "uav2"), t_kill_ns)
    assert {"/state", "/setpoint", "/timing"} <= set(gaps), gaps
    for topic, (gap_s, period_s) in gaps.items():
        assert gap_s <= 1.0 + period_s, (topic, gap_s, period_s)
    # vehicle 2's autopilot: no setpoint for COM_OF_LOSS_T, it leaves offboard on its own
    fleet.wait(lambda: fleet.sim_vehicle(2)["mode"] != "OFFBOARD", 10, "vehicle 2's offboard-loss failsafe")
    v2 = fleet.sim_vehicle(2)
    assert v2["armed"] and v2["counters"]["failsafes"] >= 1, v2
    # the survivor keeps its distance from the vehicle left hovering there
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        p1, p2 = fleet.sim_vehicle(1)["p_enu_m"], fleet.sim_vehicle(2)["p_enu_m"]
        assert math.dist(p1, p2) >= SAFETY, (p1, p2)
        time.sleep(0.1)
    # systemd restarts daemon 2: it reconnects, finds its vehicle in the air, stays passive
    fleet.daemons[2]._expected_exit = False
    fleet.start_daemon(2)
    st2 = fleet.wait_mission(2, "passive", 60)
    assert st2.armed and st2.in_air, st2
    assert "already armed or in the air" in fleet.daemons[2].text()
    fleet.wait_setpoints_quiet(2, quiet_s=1.0, within_s=3.0)
    assert fleet.state(2).mission_state == "passive"
    fleet.command("land", "all")
    fleet.wait_mission(1, ("landed", "preflight", "ready"), 60)
    assert fleet.state(2).mission_state == "passive"  # a passive daemon does not take over
    fleet.sim_command(2, {"set_mode": "LAND"})  # the pilot lands vehicle 2
    fleet.wait_mission(2, ("landed", "preflight", "ready"), 60)
    rc = fleet.stop_daemon(1, timeout_s=20)
    assert rc == 0
