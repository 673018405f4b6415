"""The pre-flight offboard-loss check in full stack (docs/fault-tests.md#checked-before-flight).

Simulator + one ``flightd run`` (PX4 flavour), real MAVSDK. The daemon with the default
configuration passes the check against PX4's default ``COM_OF_LOSS_T`` (1 s) and is ``ready``.
Then a second MAVLink client (pymavlink, on the simulator's own port, as a ground station would
be) sets ``COM_OF_LOSS_T`` to 30 s: the daemon's next read of the parameters refuses, its
published state and its log and flight log name the parameter, its value and the drift against
``safety.link_loss_drift_max_m``, ``start`` is refused and nothing is armed. Set back to 1 s, the
next read passes and the vehicle is ``ready`` again.
"""

from __future__ import annotations

import glob
import os
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from flightd.vehicle import supervisor as sv
from sim.scenario.stack import Stack
from tests.test_sim_pymavlink import MavClient

pytestmark = pytest.mark.fullstack

RECHECK_S = sv.SupervisorParams().link_loss_recheck_s


def _set_param(c: MavClient, name: str, value: float) -> None:
    """PARAM_SET a REAL32 parameter and wait for the autopilot's echo with the new value."""
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        c.m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        c.m.mav.param_set_send(1, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            m = c.m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
            if m is not None and m.param_id == name and m.param_value == pytest.approx(value):
                return
    raise AssertionError(f"{name} = {value} not echoed by the simulator")


def test_a_long_offboard_loss_timeout_keeps_the_vehicle_on_the_ground(tmp_path):
    veh = {"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}
    with Stack(str(tmp_path / "oflt"), [veh], vehicle_cfg={"mission": {"autostart": False}}) as s:
        s.start()
        # the defaults pass: PX4's 1 s against the daemon's 35 deg, 1 m/s and 5 m
        s.wait_mission(1, "ready", 90)
        c = MavClient(f"udpout:127.0.0.1:{s.mav_local[0]}", sysid=245, target=1)
        try:
            _set_param(c, "COM_OF_LOSS_T", 30.0)
            st = s.wait(
                lambda: (st := s.state(1)) and "COM_OF_LOSS_T = 30 s" in st.last_error and st,
                RECHECK_S + 30,
                "the refusal in the published state",
            )
            assert st.mission_state == "preflight", st
            assert "safety.link_loss_drift_max_m = 5 m" in st.last_error, st.last_error
            assert "drift up to" in st.last_error, st.last_error
            s.command("start", 1)
            s.wait(
                lambda: (st := s.state(1)) and "start ignored in state preflight" in st.last_error,
                10,
                "start refused",
            )
            v = s.sim_vehicle(1)
            assert not v["armed"] and v["counters"]["arm_requests"] == 0, v
            assert s.state(1).mission_state == "preflight"
            # fixed on the autopilot: the next read passes, no restart
            _set_param(c, "COM_OF_LOSS_T", 1.0)
            s.wait_mission(1, "ready", RECHECK_S + 30)
        finally:
            c.close()
        text = s.daemons[1].text()
        assert s.stop_daemon(1, timeout_s=20) == 0
        out_dir = s.out_dir
    assert "pre-flight: offboard-loss check: COM_OF_LOSS_T = 30 s" in text, text[-3000:]
    assert "offboard-loss check passed: COM_OF_LOSS_T = 1 s" in text, text[-3000:]
    from flightd.io.flightlog import read_messages

    logs = sorted(glob.glob(os.path.join(out_dir, "uav1", "flight-uav1-*.mcap")))
    events = [m for path in logs for topic, _, m in read_messages(path) if topic == "/events"]
    errors = [e["text"] for e in events if e.get("event") == "error"]
    assert any("offboard-loss check: COM_OF_LOSS_T = 30 s" in t for t in errors), errors
    moves = [(e["from"], e["to"]) for e in events if e.get("event") == "transition"]
    assert ("ready", "preflight") in moves and ("preflight", "arm") not in moves, moves
