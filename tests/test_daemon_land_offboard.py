"""A ``land`` while the autopilot's offboard mode is being confirmed, against the simulator.

The pure tables (tests/test_supervisor.py) show the decision; this shows it on the real stack:
the daemon stops and disarms at once (the old ladder latched the command, took off anyway, and
the stale latch aborted the next flight's warm-up), the vehicle never leaves the ground, and
the next ``start`` flies a normal take-off.
"""

from __future__ import annotations

import pytest

from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack


def test_land_during_the_offboard_confirmation_stops_on_the_ground(tmp_path):
    veh = {"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}
    with Stack(str(tmp_path / "land-offboard"), [veh], vehicle_cfg={"mission": {"autostart": False}}) as s:
        s.start()
        s.wait_mission(1, "ready", 90)
        s.wait(lambda: (v := s.sim_vehicle(1)) and not v["armed"] and v["landed"], 30, "sim: on the ground")
        s.command("start", 1)
        # the first published state in `offboard` (the state comes at >= 20 Hz, the window
        # lasts until the heartbeat shows the mode)
        s.wait_mission(1, "offboard", 30)
        s.command("land", 1)
        s.wait_mission(1, ("disarm", "landed", "preflight", "ready"), 10)
        text = s.daemons[1].text()
        assert "mission offboard -> disarm (land command during offboard start)" in text, text[-3000:]
        assert "-> takeoff" not in text
        s.wait_mission(1, "ready", 30)
        v = s.sim_vehicle(1)
        assert not v["armed"] and v["landed"]
        assert s.state(1).position_m[2] < 0.2  # it never left the ground
        # the next flight is not aborted by anything left of this one
        s.command("start", 1)
        s.wait_mission(1, "track", 90)
        assert "mission offboard -> takeoff" in s.daemons[1].text()
        s.command("land", 1)
        s.wait_mission(1, ("landed", "preflight", "ready"), 60)
        assert s.stop_daemon(1, timeout_s=20) == 0
