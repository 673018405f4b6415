"""One daemon process against the simulator (real MAVSDK, real Zenoh, real processes).

One simulator for the module and a sequence of flights:

A. start -> takes off to z_d -> tracks with |z - z_d| <= 0.1 m; state at >= 20 Hz; liveliness
   token up; ``hold`` -> holds within 0.1 m of the hold point.
B. ``flightd ctl land`` (the real CLI process) -> lands and disarms.
C. start again -> SIGTERM in flight -> lands, disarms, exits 0; the MCAP flight log is readable.
D. a daemon killed in flight (SIGKILL) and restarted with autostart comes up passive and never
   arms or takes offboard by itself; SIGTERM then exits at once with 0.
"""

from __future__ import annotations

import glob
import os
import signal
import threading
import time

import numpy as np
import pytest
import yaml

from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack

Z_D = 1.5


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("single"))
    s = Stack(
        out,
        [{"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}],
        vehicle_cfg={"formation": {"altitude_m": Z_D}, "mission": {"autostart": False}},
    )
    try:
        s.start()
        yield s
    finally:
        s.close()


def _z_samples(stack, sysid, duration_s):
    zs, xs = [], []
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        st = stack.state(sysid)
        zs.append(st.position_m[2])
        xs.append(np.array(st.position_m))
        time.sleep(0.05)
    return np.array(zs), np.array(xs)


def test_a_takeoff_track_hold(stack):
    st = stack.wait_mission(1, "ready", 60)
    assert not st.armed and st.healthy
    # liveliness token of the vehicle is visible
    alive = []
    stack.bus.subscribe_liveliness(
        "flightd/*/alive", lambda k, a: alive.append((k, a)), history=True, loop=None
    )
    stack.wait(lambda: ("flightd/1/alive", True) in alive, 10, "liveliness token of vehicle 1")
    # state rate >= 20 Hz
    n0, t0 = stack._states.received, time.monotonic()
    time.sleep(2.0)
    rate = (stack._states.received - n0) / (time.monotonic() - t0)
    assert rate >= 20.0, rate

    stack.command("start", 1)
    stack.wait_mission(1, "takeoff", 30)
    st = stack.wait_mission(1, "track", 60)
    assert st.armed and st.in_air and st.flight_mode == "OFFBOARD"
    time.sleep(2.0)  # let the take-off transient settle
    zs, _ = _z_samples(stack, 1, 5.0)
    assert np.all(np.abs(zs - Z_D) <= 0.1), (zs.min(), zs.max())
    st = stack.state(1)
    assert st.reference_m is not None and abs(st.reference_m[2] - Z_D) < 1e-6 and st.yaw_ref_rad is not None

    stack.command("hold", 1)
    st = stack.wait_mission(1, "hold", 10)
    time.sleep(3.0)
    ref = np.array(stack.state(1).reference_m)
    _, xs = _z_samples(stack, 1, 4.0)
    err = np.linalg.norm(xs - ref, axis=1)
    assert err.max() <= 0.1, err.max()


def test_b_ctl_land(stack):
    res = stack.ctl("land", 1)
    assert res.returncode == 0, res.stderr
    assert "sent land" in res.stdout
    stack.wait_mission(1, "land", 10)
    stack.wait_mission(1, ("landed", "preflight", "ready"), 60)
    stack.wait(
        lambda: (v := stack.sim_vehicle(1)) and not v["armed"] and v["landed"], 20, "sim: disarmed, landed"
    )
    assert stack.daemons[1].alive()


def test_c_sigterm_in_flight_lands_and_exits_0(stack):
    stack.wait_mission(1, "ready", 60)
    stack.command("start", 1)
    stack.wait_mission(1, "track", 90)
    t0 = time.monotonic()
    stack.daemons[1].popen.send_signal(signal.SIGTERM)
    stack.wait_mission(1, "land", 10)
    rc = stack.daemons[1].popen.wait(90)
    stack.daemons[1]._expected_exit = True
    assert rc == 0, stack.daemons[1].text()[-3000:]
    assert time.monotonic() - t0 < 60
    stack.wait(
        lambda: (v := stack.sim_vehicle(1)) and not v["armed"] and v["landed"], 20, "sim: disarmed, landed"
    )
    text = stack.daemons[1].text()
    assert "SIGTERM received: shutting down (landing first)" in text
    assert "mission disarm -> landed" in text
    # the flight log is finished and readable, with the documented topics
    from flightd.io.flightlog import read_messages

    logs = sorted(glob.glob(os.path.join(stack.out_dir, "uav1", "flight-uav1-*.mcap")))
    # one file per flight: start-up (00) plus flights A and C of this process
    assert [os.path.basename(p)[-8:] for p in logs] == ["-00.mcap", "-01.mcap", "-02.mcap"], logs
    msgs = list(read_messages(logs[-1]))
    topics = {t for t, _, _ in msgs}
    assert {"/setpoint", "/state", "/events", "/mocap/target", "/timing", "/planner"} <= topics, topics
    # the planner keeps its rate (20 Hz) on average: eq. 23 advances the circle per step, so a
    # loop that slipped would circle slow (the mean over a flight, not a timing bound per step)
    t_plan = np.array([t for topic, t, _ in msgs if topic == "/planner"], dtype=float) / 1e9
    gaps = np.diff(t_plan)
    gaps = gaps[gaps < 0.5]  # within one flying phase
    assert len(gaps) > 50
    assert float(np.mean(gaps)) == pytest.approx(0.05, rel=0.01), float(np.mean(gaps))
    # The planner gets the measured position and velocity and keeps its own reference chain
    # (the leash): fed its last reference instead, its radial trim integrates the reference's
    # error, not the vehicle's, and the collision lookahead is off (a start-up bug once did that).
    plans = [m for topic, _, m in msgs if topic == "/planner"]
    assert plans and all(m["own_from"] == "measured" for m in plans), {m["own_from"] for m in plans}
    assert all(m["own_v_m_s"] is not None and len(m["own_v_m_s"]) == 3 for m in plans)


def test_d_restart_in_air_comes_up_passive(stack):
    # autostart on from now: the restarted daemon must still not take control by itself
    path = stack.vehicle_yamls[0]
    with open(path) as f:
        cfg = yaml.safe_load(f)
    cfg["mission"]["autostart"] = True
    with open(path, "w") as f:
        yaml.safe_dump(cfg, f)
    stack.start_daemon(1)
    stack.wait_mission(1, "track", 120)
    stack.stop_daemon(1, timeout_s=5, sig=signal.SIGKILL)
    sp_before = stack.sim_vehicle(1)["counters"]["setpoints"]
    stack.start_daemon(1)
    st = stack.wait_mission(1, "passive", 60)
    assert st.in_air or st.armed
    assert "not taking control" in stack.daemons[1].text() or "passive" in st.mission_state
    # for a while: still passive, and no setpoint of ours reaches the vehicle
    time.sleep(1.0)
    sp0 = stack.sim_vehicle(1)["counters"]["setpoints"]
    time.sleep(4.0)
    assert stack.state(1).mission_state in ("passive", "landed", "preflight", "ready")
    assert stack.sim_vehicle(1)["counters"]["setpoints"] == sp0
    assert sp0 >= sp_before
    t0 = time.monotonic()
    rc = stack.stop_daemon(1, timeout_s=20)
    assert rc == 0 and time.monotonic() - t0 < 5.0


def test_e_systemd_notify_ready_status_watchdog(stack, tmp_path):
    """READY=1 once connected, STATUS= with the mission state, WATCHDOG=1 from the control loop."""
    import socket

    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.2)
    msgs: list[tuple[float, str]] = []
    stop = threading.Event()

    def drain():
        # read at once, as systemd does: the kernel queues only a few datagrams
        while not stop.is_set():
            try:
                msgs.append((time.monotonic(), sock.recv(4096).decode()))
            except TimeoutError:
                pass

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    stack.start_daemon(1, env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"})
    try:
        stack.wait(lambda: any("READY=1" in m for _, m in msgs), 60, "READY=1")
        time.sleep(3.0)
    finally:
        stop.set()
        th.join(2)
        sock.close()
    texts = [m for _, m in msgs]
    ready = [i for i, m in enumerate(texts) if "READY=1" in m]
    assert ready, texts[:10]
    st = stack.state(1).mission_state
    assert any(m.startswith(f"STATUS=vehicle 1: {st}") for m in texts[ready[0] :]), (st, texts[:8])
    t_ready = next(t for t, m in msgs if "READY=1" in m)
    dog = [t for t, m in msgs if m == "WATCHDOG=1" and t > t_ready + 0.5]
    # sent every WATCHDOG_USEC / 2 = 0.5 s; never a gap as long as the watchdog timeout (1 s),
    # measured on the receiving side (its own scheduling adds some spread)
    assert len(dog) >= 3 and max(np.diff(dog)) < 1.0, (len(dog), np.diff(dog).max() if len(dog) > 1 else None)
    assert stack.stop_daemon(1, timeout_s=20) == 0


@pytest.mark.parametrize(
    "variant, params, ap_cfg, mode",
    [
        ("climb-rate", {}, {"guided_mode": "guided_nogps", "guid_options_thrust": False}, "GUIDED_NOGPS"),
        ("thrust", {"GUID_OPTIONS": 8}, {"guided_mode": "guided", "guid_options_thrust": True}, "GUIDED"),
    ],
)
def test_f_ardupilot_guided_thrust_semantics(tmp_path, variant, params, ap_cfg, mode):
    """ArduPilot flown in GUIDED / GUIDED_NOGPS with the thrust meaning GUID_OPTIONS implies."""
    veh = {"flavour": "ardupilot", "start_enu_m": [1.5, 0.0, 0.0], **({"params": params} if params else {})}
    vc = {"mission": {"autostart": True}, "formation": {"altitude_m": Z_D}, "vehicle": {"ardupilot": ap_cfg}}
    with Stack(str(tmp_path / variant), [veh], vehicle_cfg=vc) as s:
        s.start()
        st = s.wait_mission(1, "track", 90)
        assert st.flight_mode == mode and s.sim_vehicle(1)["mode"] == mode
        time.sleep(2.0)
        zs, _ = _z_samples(s, 1, 3.0)
        assert np.all(np.abs(zs - Z_D) <= 0.1), (zs.min(), zs.max())
        s.command("land", 1)
        s.wait_mission(1, ("landed", "preflight", "ready"), 60)
        assert not s.sim_vehicle(1)["armed"]
        assert s.stop_daemon(1, timeout_s=20) == 0
