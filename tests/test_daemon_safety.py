"""Safety of the daemon.

Pure rules first (state fusion, peer table, geofence, watchdog, verdicts, the control step), then
full-stack tests against the simulator: own mocap stops -> failsafe within timeout + 0.5 s; the
control loop stalled on purpose -> offboard stopped within the budget; the pilot switches mode
-> the daemon stops sending.
"""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.config import load_vehicle_config
from flightd.geometry import quaternion as quat
from flightd.vehicle import mission as ms
from flightd.vehicle.control_step import HOLD, IDLE, LAND, TAKEOFF, TRACK, ControlStep, Plan
from flightd.vehicle.safety import Geofence, LoopWatchdog, evaluate, setpoint_problem
from flightd.vehicle.state import MocapTrack, PeerTable, formation_slot
from sim.scenario.stack import Stack

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@pytest.fixture
def cfg(tmp_path):
    data = {
        "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541", "hover_thrust_norm": 0.49},
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
        "safety": {"geofence_min_m": [-5, -5, -0.5], "geofence_max_m": [5, 5, 4]},
    }
    p = tmp_path / "v.yaml"
    p.write_text(yaml.safe_dump(data))
    return load_vehicle_config(str(p))


# ---------------------------------------------------------------------------------------------
# state fusion


def test_velocity_filter_converges_and_frozen_samples_are_stale():
    tr = MocapTrack(velocity_tau_s=0.04)
    v_true = np.array([0.5, -0.2, 0.1])
    q = quat.IDENTITY
    for k in range(120):
        t = k / 120
        assert tr.update(t, v_true * t, q, now_s=10 + t)
    np.testing.assert_allclose(tr.velocity_m_s, v_true, atol=1e-6)
    # a frozen stream repeats the stamp: not new, does not refresh the age
    before = tr.received_s
    assert not tr.update(tr.stamp_s, tr.position_m, q, now_s=20.0)
    assert tr.received_s == before and tr.repeats == 1
    assert tr.age_s(20.0) == pytest.approx(20.0 - before)
    # non-finite data is refused
    assert not tr.update(5.0, [math.nan, 0, 0], q, now_s=21.0)
    assert not tr.update(math.inf, [0, 0, 0], q, now_s=21.0)


def test_track_refuses_future_stamps_and_jumps_and_resyncs():
    tr = MocapTrack()
    q = quat.IDENTITY
    for k in range(10):
        assert tr.update(100 + k * 0.01, [0, 0, 1], q, now_s=k * 0.01)
    # a stamp 1000 s ahead would lock out every later sample: refused
    assert not tr.update(1100.0, [0, 0, 1], q, now_s=0.1) and "ahead" in tr.last_reject
    # a 5 m jump in 10 ms is not a real motion
    assert not tr.update(100.1, [5, 0, 1], q, now_s=0.1) and "jump" in tr.last_reject
    assert tr.update(100.1, [0.01, 0, 1], q, now_s=0.1)
    # a stream that restarts with older stamps is refused at first, then taken after RESYNC_AFTER
    results = [tr.update(50 + k * 0.01, [0, 0, 1], q, now_s=0.2 + k * 0.01) for k in range(40)]
    assert not any(results[:29]) and all(results[30:])
    assert tr.stamp_s == pytest.approx(50.39)


def test_velocity_filter_restarts_after_gap():
    tr = MocapTrack(velocity_tau_s=0.04)
    tr.update(0.0, [0, 0, 0], quat.IDENTITY, 0.0)
    tr.update(0.01, [0.01, 0, 0], quat.IDENTITY, 0.01)
    # 2 s gap with a 1 m jump: no 0.5 m/s spike; the filter restarts
    tr.update(2.01, [1.01, 0, 0], quat.IDENTITY, 2.01)
    assert np.linalg.norm(tr.velocity_m_s) == 0.0


def test_peer_table_lost_rules():
    pt = PeerTable([2, 3], timeout_s=1.0, forget_s=10.0)
    pt.set_alive(2, True, 0.0)
    pt.update_state(2, [1, 0, 1.5], True, "track", 0.0)
    pt.update_state(3, [-1, 0, 1.5], True, "track", 0.0)
    pt.refresh(0.0)
    assert set(pt.active(0.5)) == {2, 3}
    assert formation_slot(1, pt.active(0.5)) == 0 and formation_slot(3, [1, 2]) == 2
    # 2's token disappears: out of the planner at once, still avoided
    pt.set_alive(2, False, 0.6)
    pt.update_state(3, [-1, 0, 1.5], True, "track", 0.6)
    events = pt.refresh(0.6)
    assert any("peer 2 lost (liveliness gone)" in e for e in events)
    assert set(pt.active(0.6)) == {3}
    np.testing.assert_allclose(pt.avoided(0.6)[2], [1, 0, 1.5])
    # 3's state goes stale: dropped and avoided too
    pt.refresh(1.7)
    assert pt.active(1.7) == {} and set(pt.avoided(1.7)) == {2, 3}
    # 3 reports it is on the ground: no longer avoided
    pt.update_state(3, [-1, 0, 0.0], False, "landed", 2.0)
    pt.refresh(2.0)
    assert set(pt.avoided(2.0)) == {2}
    # 2 is forgotten after forget_s
    assert pt.avoided(0.6 + 10.5) == {}
    # state of a vehicle that is not our peer is ignored
    assert not pt.update_state(9, [0, 0, 0], True, "track", 3.0)


def test_peer_on_the_ground_is_not_lost():
    pt = PeerTable([2], timeout_s=1.0, forget_s=10.0)
    pt.update_state(2, [1, 0, 0], False, "ready", 0.0)
    assert pt.refresh(5.0) == [] and pt.avoided(5.0) == {} and pt.active(5.0) == {}


# ---------------------------------------------------------------------------------------------
# geofence, watchdog, verdict


@settings(max_examples=200, deadline=None)
@given(st.tuples(finite, finite, finite))
def test_geofence_clip_property(p):
    fence = Geofence(np.array([-5.0, -5.0, 0.0]), np.array([5.0, 5.0, 4.0]))
    c = fence.clip(p)
    assert fence.contains(c)
    if fence.contains(p):
        np.testing.assert_array_equal(c, p)
    else:
        assert fence.violation(p) != ""


def test_watchdog_and_verdicts():
    wd = LoopWatchdog(0.1)
    assert not wd.stalled(100.0)  # never beaten: not stalled (not started)
    wd.beat(0.0)
    wd.beat(0.01)
    assert not wd.stalled(0.1) and wd.stalled(0.12)
    fence = Geofence(np.array([-5.0, -5.0, -0.5]), np.array([5.0, 5.0, 4.0]))
    kw = dict(mocap_timeout_s=0.3, target_timeout_s=0.5, fence=fence)
    assert evaluate(self_age_s=0.01, target_age_s=0.01, position_m=[0, 0, 1], **kw).failsafe == ""
    v = evaluate(self_age_s=0.31, target_age_s=0.01, position_m=[0, 0, 1], **kw)
    assert "mocap of self stale" in v.failsafe
    assert "mocap" in evaluate(self_age_s=math.inf, target_age_s=0, position_m=[0, 0, 1], **kw).failsafe
    assert "mocap" in evaluate(self_age_s=math.nan, target_age_s=0, position_m=[0, 0, 1], **kw).failsafe
    v = evaluate(self_age_s=0.0, target_age_s=0.0, position_m=[6, 0, 1], **kw)
    assert "geofence" in v.failsafe and "x=6.00 > 5" in v.failsafe
    v = evaluate(self_age_s=0.0, target_age_s=0.6, position_m=[0, 0, 1], **kw)
    assert v.failsafe == "" and v.target_lost


def test_setpoint_gate():
    assert setpoint_problem(1, 2, 3, 0.5, 35) == ""
    assert "non-finite" in setpoint_problem(math.nan, 0, 0, 0.5, 35)
    assert "non-finite" in setpoint_problem(0, 0, math.inf, 0.5, 35)
    assert "thrust" in setpoint_problem(0, 0, 0, 1.5, 35)
    assert "tilt" in setpoint_problem(40, 0, 0, 0.5, 35)


def test_mission_table():
    m = ms.Mission(1)
    m.to(ms.WAIT_MOCAP, "connected")
    with pytest.raises(ms.IllegalTransition):
        m.to(ms.TRACK)
    assert m.history[-1].new == ms.WAIT_MOCAP and m.state == ms.WAIT_MOCAP
    for s in ms.STATES:  # every state can reach shutdown except shutdown itself
        assert s == ms.SHUTDOWN or ms.SHUTDOWN in ms.ALLOWED[s]
    assert ms.FAILSAFE in ms.ALLOWED[ms.TRACK] and ms.PASSIVE in ms.ALLOWED[ms.LAND]


# ---------------------------------------------------------------------------------------------
# the control step


def test_hover_at_reference_is_level_with_hover_thrust(cfg):
    c = ControlStep(cfg)
    c.begin(HOLD, 0.0, [1.0, 2.0, 1.5], 0.0)
    sp = c.step(0.1, [1.0, 2.0, 1.5], [0, 0, 0], quat.IDENTITY, target_p_m=None)
    assert abs(sp.roll_deg) < 1e-9 and abs(sp.pitch_deg) < 1e-9
    assert sp.thrust_norm == pytest.approx(0.49, abs=1e-9)
    assert sp.yaw_deg == pytest.approx(90.0)  # facing east in ENU is yaw 90 deg in NED


def test_takeoff_ramps_reference_at_rate(cfg):
    c = ControlStep(cfg)
    c.begin(TAKEOFF, 10.0, [0.0, 0.0, 0.0], 0.0, ground_z_m=0.0)
    sp1 = c.step(11.0, [0, 0, 0.2], [0, 0, 0.5], quat.IDENTITY)
    assert sp1.reference_m[2] == pytest.approx(cfg.control.takeoff_rate_m_s * 1.0)
    assert sp1.velocity_ref_m_s[2] == pytest.approx(cfg.control.takeoff_rate_m_s)
    sp2 = c.step(30.0, [0, 0, 1.5], [0, 0, 0], quat.IDENTITY)
    assert sp2.reference_m[2] == pytest.approx(cfg.formation.altitude_m) and sp2.velocity_ref_m_s[2] == 0
    assert c.takeoff_done([0, 0, 1.45]) and not c.takeoff_done([0, 0, 1.3])
    # below the reference the controller asks for more than hover thrust
    assert sp1.thrust_norm > 0.49


def test_reference_outside_geofence_is_clipped(cfg):
    c = ControlStep(cfg)
    c.begin(TRACK, 0.0, [4.5, 0, 1.5], 0.0)
    plan = Plan(np.array([9.0, 0.0, 1.5]), np.array([1.0, 0.0, 0.0]), 0.0, t_s=0.0)
    sp = c.step(0.01, [4.5, 0, 1.5], [0, 0, 0], quat.IDENTITY, [0, 0, 0], True, plan)
    assert sp.reference_m[0] == pytest.approx(5.0) and sp.velocity_ref_m_s[0] == 0.0
    assert "clipped" in sp.note


def test_target_lost_holds_and_faces_last_target_position(cfg):
    c = ControlStep(cfg)
    c.begin(TRACK, 0.0, [1.0, 1.0, 1.5], 0.0)
    plan = Plan(np.array([2.0, 1.0, 1.5]), np.zeros(3), 0.0, t_s=0.0)
    target = np.array([1.0, 3.0, 0.0])  # due north of us
    sp = c.step(0.01, [1.0, 1.0, 1.5], [0, 0, 0], quat.IDENTITY, target, False, plan)
    np.testing.assert_allclose(sp.reference_m, [1.0, 1.0, 1.5])
    assert sp.yaw_ref_rad == pytest.approx(math.pi / 2) and "target lost" in sp.note
    assert sp.yaw_deg == pytest.approx(0.0, abs=1e-9)  # north is yaw 0 in NED
    # the hold point stays where the loss began even as the vehicle drifts
    sp = c.step(0.5, [1.2, 1.0, 1.5], [0, 0, 0], quat.IDENTITY, target, False, plan)
    np.testing.assert_allclose(sp.reference_m, [1.0, 1.0, 1.5])
    # stale plan (planner stopped) also holds
    sp = c.step(5.0, [1.0, 1.0, 1.5], [0, 0, 0], quat.IDENTITY, target, True, plan)
    assert "plan stale" in sp.note


def test_land_descends_then_idles_at_touchdown(cfg):
    c = ControlStep(cfg)
    c.begin(LAND, 0.0, [0, 0, 1.5], 0.0, ground_z_m=0.0)
    sp = c.step(1.0, [0, 0, 1.5], [0, 0, 0], quat.IDENTITY)
    assert sp.reference_m[2] == pytest.approx(1.5 - cfg.control.landing_rate_m_s)
    assert sp.thrust_norm < 0.49  # above the reference: less than hover
    sp = c.step(5.0, [0, 0, 0.05], [0, 0, -0.1], quat.IDENTITY)
    assert c.touchdown and sp.thrust_norm == cfg.control.idle_thrust_norm and sp.roll_deg == 0.0


def test_idle_is_level_at_idle_thrust(cfg):
    c = ControlStep(cfg)
    c.begin(IDLE, 0.0, [0, 0, 0], 0.3)
    sp = c.step(0.0, [0, 0, 0], [0, 0, 0], quat.from_yaw(0.3))
    assert sp.thrust_norm == cfg.control.idle_thrust_norm and abs(sp.roll_deg) < 1e-9


def test_ardupilot_climb_rate_semantics(tmp_path):
    data = {
        "vehicle": {
            "id": 1,
            "autopilot": "ardupilot",
            "mavlink_url": "udpin://127.0.0.1:14541",
            "ardupilot": {"guid_options_thrust": False, "climb_rate_max_m_s": 2.0},
        },
        "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
    }
    p = tmp_path / "a.yaml"
    p.write_text(yaml.safe_dump(data))
    c = ControlStep(load_vehicle_config(str(p)))
    c.begin(HOLD, 0.0, [0, 0, 1.5], 0.0)
    assert c.step(0.0, [0, 0, 1.5], [0, 0, 0], quat.IDENTITY).thrust_norm == pytest.approx(0.5)
    # 1 m low: climb at b_z = 1 m/s -> 0.5 + 0.5 * 1/2
    assert c.step(0.0, [0, 0, 0.5], [0, 0, 0], quat.IDENTITY).thrust_norm == pytest.approx(0.75)
    assert c.step(0.0, [0, 0, 3.0], [0, 0, 0], quat.IDENTITY).thrust_norm == pytest.approx(0.25)


@settings(max_examples=150, deadline=None)
@given(
    p=st.tuples(finite, finite, finite),
    v=st.tuples(finite, finite, finite),
    tgt=st.tuples(finite, finite, finite),
    yaw=st.floats(-10, 10),
)
def test_control_step_output_always_finite_and_within_tilt(p, v, tgt, yaw):
    """Property: for any finite state the setpoint passes the gate (finite, 0..1, tilt bound)."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = f"{d}/v.yaml"
        with open(path, "w") as f:
            yaml.safe_dump(
                {
                    "vehicle": {"id": 1, "mavlink_url": "udpin://127.0.0.1:14541"},
                    "zenoh": {"listen": ["tcp/127.0.0.1:7451"]},
                },
                f,
            )
        cfg = load_vehicle_config(path)
    c = ControlStep(cfg)
    c.begin(TRACK, 0.0, p, yaw)
    plan = Plan(np.array(tgt), np.zeros(3), yaw, 0.0)
    sp = c.step(0.01, p, v, quat.from_yaw(yaw), np.array(tgt), True, plan)
    assert (
        setpoint_problem(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust_norm, cfg.safety.max_tilt_deg) == ""
    )


# ---------------------------------------------------------------------------------------------
# full stack: one simulator, one daemon, one flight per safety case


RELAY_KEY = "relay/uav1/pose"
TARGET_RELAY_KEY = "relay/target/pose"
MOCAP_TIMEOUT_S = 0.3
LOOP_BUDGET_S = 0.1


class Relay:
    """Forwards the simulator's mocap of ``body`` to the key the daemon listens on, until stopped."""

    def __init__(self, stack, body="uav1", key=RELAY_KEY):
        self.on = True
        self.last_s = 0.0
        self.lock = threading.Lock()
        self.pub = stack.bus.publisher(key, realtime=True)
        self.sub = stack.bus.session.declare_subscriber(f"mocap/{body}/pose", self._fwd)

    def _fwd(self, sample):
        with self.lock:
            if self.on:
                self.pub.put(sample.payload.to_bytes())
                self.last_s = time.monotonic()

    def stop(self) -> float:
        with self.lock:
            self.on = False
            return self.last_s

    def start(self):
        with self.lock:
            self.on = True


@pytest.fixture(scope="module")
def fstack(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("safety"))
    s = Stack(
        out,
        [{"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}],
        vehicle_cfg={
            "mocap": {"self_key": RELAY_KEY, "target_key": TARGET_RELAY_KEY},
            "safety": {
                "mocap_timeout_s": MOCAP_TIMEOUT_S,
                "loop_budget_s": LOOP_BUDGET_S,
                "failsafe": "land",
                "geofence_min_m": [-3.0, -3.0, -0.5],
                "geofence_max_m": [3.0, 3.0, 3.0],
            },
            "debug": {"allow_stall": True},
        },
    )
    try:
        s.start(daemons=False)
        s.relay = Relay(s)
        s.target_relay = Relay(s, "target", TARGET_RELAY_KEY)
        s.start_daemon(1)
        yield s
    finally:
        s.close()


def _fly(s):
    s.wait_mission(1, "ready", 120)
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "sim: on the ground")
    s.command("start", 1)
    s.wait_mission(1, "track", 90)
    s.wait(lambda: s.sim_vehicle(1)["mode"] == "OFFBOARD", 10, "sim in OFFBOARD")


def _time_until_mode_leaves_offboard(s, t0, timeout_s=10.0):
    """Monotonic seconds from t0 until the simulator reports a mode other than OFFBOARD."""
    s.wait(lambda: s.sim_vehicle(1)["mode"] != "OFFBOARD", timeout_s, "sim leaves OFFBOARD", step_s=0.01)
    return time.monotonic() - t0


@pytest.mark.fullstack
def test_fs1_mocap_of_self_stops_failsafe_within_timeout(fstack):
    s = fstack
    _fly(s)
    t_last = s.relay.stop()
    st = s.wait_mission(1, "failsafe", MOCAP_TIMEOUT_S + 3.0)
    dt_state = time.monotonic() - t_last
    dt_mode = _time_until_mode_leaves_offboard(s, t_last)
    # the simulator's status comes at 10 Hz, the state at 25 Hz: both bounds include that sampling
    assert dt_mode <= MOCAP_TIMEOUT_S + 0.5 + 0.1, dt_mode
    assert dt_state <= MOCAP_TIMEOUT_S + 0.5 + 0.04, dt_state
    assert "mocap of self stale" in st.last_error
    s.wait(lambda: s.sim_vehicle(1)["mode"] == "LAND", 5, "autopilot commanded to land")
    s.relay.start()
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "landed and disarmed")


@pytest.mark.fullstack
def test_fs2_stalled_control_loop_stops_offboard_within_budget(fstack):
    s = fstack
    _fly(s)
    t0 = time.monotonic()
    s.put("flightd/1/debug", json.dumps({"command": "debug_stall", "seconds": 2.0}).encode())
    st = s.wait_mission(1, "failsafe", 5)
    dt_mode = _time_until_mode_leaves_offboard(s, t0)
    # budget + one control period of tick phase + Zenoh delivery + the 10 Hz status sampling
    assert dt_mode <= LOOP_BUDGET_S + 0.01 + 0.1 + 0.15, dt_mode
    assert "control loop stalled" in st.last_error
    text = s.daemons[1].text()
    assert "debug_stall: control loop sleeping" in text
    # after the stall (2 s from t0) ends the daemon sends nothing more (and MAVSDK stopped
    # re-sending): a quiet spell that begins at the latest just after the stall and lasts 1.5 s beyond it
    stall_left_s = max(0.0, t0 + 2.0 - time.monotonic())
    s.wait_setpoints_quiet(1, quiet_s=stall_left_s + 1.5, within_s=stall_left_s + 0.5)
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "landed and disarmed")


@pytest.mark.fullstack
def test_fs3_pilot_takeover_daemon_stops_sending(fstack):
    s = fstack
    _fly(s)
    s.sim_command(1, {"set_mode": "POSCTL"})
    st = s.wait_mission(1, "passive", 5)
    assert "left offboard" in st.last_error
    # no setpoint after the pilot took over: a 3 s quiet spell that begins within 1 s
    s.wait_setpoints_quiet(1, quiet_s=3.0, within_s=1.0)
    assert s.sim_vehicle(1)["mode"] == "POSCTL"  # the daemon did not switch it back or away
    s.sim_command(1, {"set_mode": "LAND"})
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "landed and disarmed")
    s.wait_mission(1, ("landed", "preflight", "ready"), 20)


@pytest.mark.fullstack
def test_fs4a_target_lost_holds_facing_its_last_position(fstack):
    s = fstack
    _fly(s)
    s.wait(lambda: not s.state(1).target_lost and s.state(1).reference_m is not None, 10, "target tracked")
    s.target_relay.stop()
    # target_timeout_s is 0.5 s; its bound is the daemon's business, this only waits for it
    s.wait(lambda: s.state(1).target_lost, 5, "target lost")
    n0 = s._states.received
    s.wait(lambda: s._states.received >= n0 + 2, 2, "a state sample after the one that said so")
    refs, yaws = [], []
    for _ in range(20):
        st = s.state(1)
        assert st.mission_state == "track" and s.sim_vehicle(1)["mode"] == "OFFBOARD", st.last_error
        refs.append(np.array(st.reference_m))
        yaws.append(st.yaw_ref_rad)
        time.sleep(0.1)
    # holding: the reference stands still (the planner would move it ~0.45 m/s around the target)
    assert max(np.linalg.norm(r - refs[0]) for r in refs) < 1e-6
    # facing the target's last position (the origin) from where it holds
    p = np.array(s.state(1).position_m)
    want = math.atan2(-p[1], -p[0])
    assert abs(math.remainder(yaws[-1] - want, 2 * math.pi)) < math.radians(10)
    s.target_relay.start()
    s.wait(lambda: np.linalg.norm(np.array(s.state(1).reference_m) - refs[0]) > 0.1, 10, "tracking again")
    assert not s.state(1).target_lost
    s.command("land", 1)
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "landed and disarmed")


@pytest.mark.fullstack
def test_fs4b_ctl_abort_lands_now_through_the_autopilot(fstack):
    s = fstack
    _fly(s)
    res = s.ctl("abort", 1)
    assert res.returncode == 0, res.stderr
    st = s.wait_mission(1, "failsafe", 5)
    assert "abort command" in st.last_error
    s.wait(lambda: s.sim_vehicle(1)["mode"] == "LAND", 5, "autopilot commanded to land")
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "landed and disarmed")


@pytest.mark.fullstack
def test_fs4_vehicle_outside_geofence_failsafe(fstack):
    s = fstack
    _fly(s)
    s.sim_command(1, {"push": {"displacement_m": [3.0, 0.0, 0.0]}})
    st = s.wait_mission(1, "failsafe", 3)
    assert "outside the geofence" in st.last_error
    s.wait(lambda: s.sim_vehicle(1)["mode"] == "LAND", 5, "autopilot commanded to land")
    s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 60, "landed and disarmed")
    rc = s.stop_daemon(1, timeout_s=20)
    assert rc == 0


def test_control_thread_death_on_the_ground_stops_the_daemon_with_status_1(cfg):
    """A bug outside the guarded tick (the loop's own bookkeeping) must not leave a daemon that
    looks alive but can never fly: it exits with 1 (systemd restarts it, passive)."""
    from flightd.vehicle.daemon import Daemon

    d = Daemon(cfg)

    def broken_loop():
        raise ZeroDivisionError("schedule arithmetic")

    d.control_loop._loop = broken_loop
    t = threading.Thread(target=d.control_loop.run)
    t.start()
    t.join(5)
    assert not t.is_alive()
    assert d.control_died and d.exit_code == 1 and d.stop_event.is_set()
    assert "control thread died: ZeroDivisionError" in d.last_error
    assert not d.gate.tripped  # nothing was commanded: nothing to hand over


def test_control_thread_death_in_flight_trips_the_failsafe(cfg):
    from flightd.vehicle.daemon import Daemon

    d = Daemon(cfg)
    assert d.gate.start()

    def broken_loop():
        raise RuntimeError("boom")

    d.control_loop._loop = broken_loop
    d.control_loop.run()
    assert d.gate.tripped and not d.gate.commanding and d.exit_code == 1
    reason, action, _ = d.gate.failsafe_queue.get_nowait()
    assert "control thread died" in reason and action == cfg.safety.failsafe
