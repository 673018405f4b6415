"""One daemon process against the simulator (real MAVSDK, real Zenoh, real processes).

Each test starts its own simulator and daemon:

A. start -> takes off to z_d -> tracks with |z - z_d| <= 0.1 m; state at >= 20 Hz; liveliness
   token up; ``hold`` -> holds within 0.1 m of the hold point; ``flightd ctl land`` (the real
   CLI process) -> lands and disarms.
C. start -> SIGTERM in flight -> lands, disarms, exits 0; the MCAP flight log is readable.
D. a daemon killed in flight (SIGKILL) and restarted with autostart comes up passive and never
   arms or takes offboard by itself; SIGTERM then exits at once with 0.
E. systemd notify: READY, STATUS and the watchdog.
F. ArduPilot in GUIDED / GUIDED_NOGPS.
"""

from __future__ import annotations

import glob
import os
import signal
import threading
import time

import numpy as np
import pytest

from sim.scenario.stack import Stack, deep_update

pytestmark = pytest.mark.fullstack

Z_D = 1.5


def _stack(tmp_path, name: str, **vehicle_cfg) -> Stack:
    vc = {"formation": {"altitude_m": Z_D}, "mission": {"autostart": False}}
    return Stack(
        str(tmp_path / name),
        [{"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}],
        vehicle_cfg=deep_update(vc, vehicle_cfg),
    )


def _wait_settled(stack, sysid, at_reference=False, timeout_s=20.0):
    """Wait until the take-off (or hold) transient is over: within 0.05 m of z_d and with a
    vertical speed under 0.05 m/s (circling goes on), or with ``at_reference`` within 0.05 m of
    the published reference and slower than 0.05 m/s."""

    def settled():
        st = stack.state(sysid)
        p, v = np.array(st.position_m), np.array(st.velocity_m_s)
        if at_reference:
            return float(np.linalg.norm(p - np.array(st.reference_m))) <= 0.05 and np.linalg.norm(v) < 0.05
        return abs(p[2] - Z_D) <= 0.05 and abs(v[2]) < 0.05

    stack.wait(settled, timeout_s, "settled at the reference" if at_reference else "settled at z_d")


def _z_samples(stack, sysid, duration_s):
    """The published position over a measurement window of ``duration_s``."""
    zs, xs = [], []
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        st = stack.state(sysid)
        zs.append(st.position_m[2])
        xs.append(np.array(st.position_m))
        time.sleep(0.05)
    return np.array(zs), np.array(xs)


def test_a_takeoff_track_hold_then_ctl_land(tmp_path):
    with _stack(tmp_path, "a") as stack:
        stack.start()
        st = stack.wait_mission(1, "ready", 60)
        assert not st.armed and st.healthy
        # liveliness token of the vehicle is visible
        alive = []
        stack.bus.subscribe_liveliness(
            "flightd/*/alive", lambda k, a: alive.append((k, a)), history=True, loop=None
        )
        stack.wait(lambda: ("flightd/1/alive", True) in alive, 10, "liveliness token of vehicle 1")
        # state rate >= 20 Hz, counted over a 2 s window
        n0, t0 = stack._states.received, time.monotonic()
        time.sleep(2.0)
        rate = (stack._states.received - n0) / (time.monotonic() - t0)
        assert rate >= 20.0, rate

        stack.command("start", 1)
        stack.wait_mission(1, "takeoff", 30)
        st = stack.wait_mission(1, "track", 60)
        assert st.armed and st.in_air and st.flight_mode == "OFFBOARD"
        _wait_settled(stack, 1)
        zs, _ = _z_samples(stack, 1, 5.0)
        assert np.all(np.abs(zs - Z_D) <= 0.1), (zs.min(), zs.max())
        st = stack.state(1)
        assert st.reference_m is not None and abs(st.reference_m[2] - Z_D) < 1e-6
        assert st.yaw_ref_rad is not None

        stack.command("hold", 1)
        stack.wait_mission(1, "hold", 10)
        _wait_settled(stack, 1, at_reference=True)
        ref = np.array(stack.state(1).reference_m)
        _, xs = _z_samples(stack, 1, 4.0)
        err = np.linalg.norm(xs - ref, axis=1)
        assert err.max() <= 0.1, err.max()
        # the hold point stands still
        assert np.linalg.norm(np.array(stack.state(1).reference_m) - ref) < 1e-6

        res = stack.ctl("land", 1)
        assert res.returncode == 0, res.stderr
        assert "sent land" in res.stdout
        stack.wait_mission(1, "land", 10)
        stack.wait_mission(1, ("landed", "preflight", "ready"), 60)
        stack.wait(
            lambda: (v := stack.sim_vehicle(1)) and not v["armed"] and v["landed"],
            20,
            "sim: disarmed, landed",
        )
        assert stack.daemons[1].alive()


def test_c_sigterm_in_flight_lands_and_exits_0(tmp_path):
    with _stack(tmp_path, "c") as stack:
        stack.start()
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
            lambda: (v := stack.sim_vehicle(1)) and not v["armed"] and v["landed"],
            20,
            "sim: disarmed, landed",
        )
        text = stack.daemons[1].text()
        out_dir = stack.out_dir
    assert "SIGTERM received: shutting down (landing first)" in text
    assert "mission disarm -> landed" in text
    # the flight log is finished and readable, with the documented topics
    from flightd.io.flightlog import read_messages

    logs = sorted(glob.glob(os.path.join(out_dir, "uav1", "flight-uav1-*.mcap")))
    # one file per flight: start-up (00) plus the one flight of this process
    assert [os.path.basename(p)[-8:] for p in logs] == ["-00.mcap", "-01.mcap"], logs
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


def test_d_restart_in_air_comes_up_passive(tmp_path):
    # autostart on: the restarted daemon must still not take control by itself
    with _stack(tmp_path, "d", mission={"autostart": True}) as stack:
        stack.start()
        stack.wait_mission(1, "track", 120)
        stack.stop_daemon(1, timeout_s=5, sig=signal.SIGKILL)
        sp_before = stack.sim_vehicle(1)["counters"]["setpoints"]
        stack.start_daemon(1)
        st = stack.wait_mission(1, "passive", 60)
        assert st.in_air or st.armed
        stack.wait(
            lambda: "already armed or in the air at start-up: not taking control" in stack.daemons[1].text(),
            10,
            "the daemon's log saying why it is passive",
        )
        # no setpoint of ours reaches the vehicle: a 4 s quiet spell from (almost) the start
        sp0 = stack.wait_setpoints_quiet(1, quiet_s=4.0, within_s=1.0)
        assert stack.state(1).mission_state in ("passive", "landed", "preflight", "ready")
        assert sp0 >= sp_before
        t0 = time.monotonic()
        rc = stack.stop_daemon(1, timeout_s=20)
        assert rc == 0 and time.monotonic() - t0 < 5.0


def test_e_systemd_notify_ready_status_watchdog(tmp_path):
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

    def after_ready(t_ready_s: float) -> list[float]:
        return [t for t, m in list(msgs) if m == "WATCHDOG=1" and t > t_ready_s + 0.5]

    def status_of_current_state() -> bool:
        st = stack.state(1)
        return st is not None and any(
            m.startswith(f"STATUS=vehicle 1: {st.mission_state}") for _, m in list(msgs)
        )

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    with _stack(tmp_path, "e") as stack:
        stack.start(daemons=False)
        stack.start_daemon(1, env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"})
        try:
            stack.wait(lambda: any("READY=1" in m for _, m in list(msgs)), 60, "READY=1")
            t_ready = next(t for t, m in list(msgs) if "READY=1" in m)
            # four pings after the first half second past READY, and the current state's STATUS
            stack.wait(
                lambda: len(after_ready(t_ready)) >= 4 and status_of_current_state(),
                15,
                "watchdog pings and the STATUS line of the current state",
            )
        finally:
            stop.set()
            th.join(2)
            sock.close()
        assert stack.stop_daemon(1, timeout_s=20) == 0
    dog = after_ready(t_ready)
    # sent every WATCHDOG_USEC / 2 = 0.5 s; never a gap as long as the watchdog timeout (1 s),
    # measured on the receiving side (its own scheduling adds some spread)
    assert len(dog) >= 4 and max(np.diff(dog)) < 1.0, (len(dog), np.diff(dog).max())
    texts = [m for _, m in msgs]
    ready = [i for i, m in enumerate(texts) if "READY=1" in m]
    assert any(m.startswith("STATUS=vehicle 1: ") for m in texts[ready[0] :]), texts[:8]


@pytest.mark.parametrize(
    "variant, params, ap_cfg, mode",
    [
        # GUID_TIMEOUT 1 s: ArduPilot's 3 s fails the pre-flight offboard-loss check
        (
            "climb-rate",
            {"GUID_TIMEOUT": 1.0},
            {"guided_mode": "guided_nogps", "guid_options_thrust": False},
            "GUIDED_NOGPS",
        ),
        (
            "thrust",
            {"GUID_OPTIONS": 8, "GUID_TIMEOUT": 1.0},
            {"guided_mode": "guided", "guid_options_thrust": True},
            "GUIDED",
        ),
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
        _wait_settled(s, 1)
        zs, _ = _z_samples(s, 1, 3.0)
        assert np.all(np.abs(zs - Z_D) <= 0.1), (zs.min(), zs.max())
        s.command("land", 1)
        s.wait_mission(1, ("landed", "preflight", "ready"), 60)
        assert not s.sim_vehicle(1)["armed"]
        assert s.stop_daemon(1, timeout_s=20) == 0
