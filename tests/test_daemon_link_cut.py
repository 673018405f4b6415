"""The MAVLink link between daemon and autopilot cut for 1 s and for 10 s, in full stack.

A UDP relay in this test stands between the simulator's vehicle and the daemon's MAVSDK port
and can drop everything in both directions. The autopilot is configured with a 1.5 s offboard-loss
timeout and the land action (``COM_OF_LOSS_T``, ``COM_OBL_RC_ACT = 4``).

Until that timeout runs out the autopilot flies the last attitude setpoint that reached it, as
PX4 does: the vehicle accelerates at the tilt it was commanded at the moment of the cut. Each cut
is therefore made once the vehicle flies steadily in the formation (slow, and nearly level for a
second), which is the case the bound below is about; what a cut during a manoeuvre costs, and
why, is in docs/fault-tests.md.

- 1 s: the daemon reports the loss (``last_error``, the published state unhealthy, setpoints not
  counted as sent), then the link back; the autopilot stayed in offboard and the flight goes on.
- 10 s: the autopilot's own offboard-loss failsafe has landed it meanwhile; once the link is
  back the daemon sees the mode and goes passive (never re-taking control), and after the
  landing it is ``ready`` again. The vehicle never leaves the spot it was cut at.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import threading
import time

import pytest
import yaml

from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack

#: the autopilot's offboard-loss timeout [s]: above the 1 s cut with margin, and below PX4's
#: default plus a second (the drift while the last setpoint is flown grows with its square)
OF_LOSS_S = 1.5
#: steady: slower than this [m/s] (the formation circles at under 0.5 m/s) ...
STEADY_SPEED_M_S = 0.6
#: ... and tilted less than this [deg] (the circle needs well under 1 deg) ...
STEADY_TILT_DEG = 2.0
#: ... continuously for this long [s]
STEADY_FOR_S = 1.0
#: the long cut: how far [m] the vehicle may get from the spot it was cut at, in the air or
#: landed (it lands where it stopped braking, not back at that spot)
MAX_DRIFT_M = 1.5


class Relay:
    """Forward UDP between the simulator (which sends to ``port``) and the daemon's MAVSDK port
    ``daemon_port``; while ``paused``, drop every datagram both ways."""

    def __init__(self, daemon_port: int):
        self.daemon_addr = ("127.0.0.1", daemon_port)
        self.sim_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sim_side.bind(("127.0.0.1", 0))
        self.port = self.sim_side.getsockname()[1]
        self.daemon_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.daemon_side.bind(("127.0.0.1", 0))
        self.sim_addr = None
        self.paused = False
        self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="relay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        socks = [self.sim_side, self.daemon_side]
        while not self._stop.is_set():
            ready, _, _ = select.select(socks, [], [], 0.05)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                if self.paused:
                    self.dropped += 1
                    continue
                with contextlib.suppress(OSError):
                    if s is self.sim_side:
                        self.sim_addr = addr
                        self.daemon_side.sendto(data, self.daemon_addr)
                    elif self.sim_addr is not None:
                        self.sim_side.sendto(data, self.sim_addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sim_side.close()
        self.daemon_side.close()


@pytest.fixture
def cut_stack(tmp_path):
    veh = {
        "flavour": "px4",
        "start_enu_m": [1.5, 0.0, 0.0],
        "params": {"COM_OF_LOSS_T": OF_LOSS_S, "COM_OBL_RC_ACT": 4},
    }
    # a timeout longer than the 1 s cut lets the worst case reach 9.2 m (35 deg, 1 m/s): the
    # pre-flight offboard-loss check is told to allow it, as a user choosing this timeout would
    vc = {"mission": {"autostart": False}, "safety": {"link_loss_drift_max_m": 10.0}}
    s = Stack(str(tmp_path / "cut"), [veh], vehicle_cfg=vc)
    relay = Relay(s.mav_ports[0])
    with open(s.sim_yaml) as f:
        sim = yaml.safe_load(f)
    sim["vehicles"][0]["mavlink_port"] = relay.port  # the simulator talks to the relay
    with open(s.sim_yaml, "w") as f:
        yaml.safe_dump(sim, f, sort_keys=False)
    try:
        s.start()
        yield s, relay
    finally:
        s.close()
        relay.close()


def _cut(s: Stack, relay: Relay, seconds: float, origin) -> dict:
    """Drop the link for ``seconds``; returns what was seen meanwhile: the daemon's reports,
    its health, the autopilot's modes and the vehicle's largest distance from ``origin``."""
    seen = {"lost_reported": False, "unhealthy": False, "modes": set(), "max_dist_m": 0.0}
    relay.paused = True
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        st, v = s.state(1), s.sim_vehicle(1)
        if st is not None:
            seen["lost_reported"] |= "autopilot link lost" in st.last_error
            seen["unhealthy"] |= not st.healthy
        if v is not None:
            seen["modes"].add(v["mode"])
            seen["max_dist_m"] = max(seen["max_dist_m"], math.dist(v["p_enu_m"][:2], origin[:2]))
        time.sleep(0.05)
    relay.paused = False
    return seen


def _wait_steady(s: Stack, timeout_s: float, what: str) -> dict:
    """Wait until the vehicle tracks, slower than STEADY_SPEED_M_S and tilted less than
    STEADY_TILT_DEG, continuously for STEADY_FOR_S; returns the simulator's vehicle then.

    Slow alone is not steady: the speed passes through zero where the vehicle turns round, the
    moment the daemon commands its largest tilt (and the start of ``track`` is such a moment).
    The simulator's tilt is the vehicle's true one, which follows the commanded tilt closely."""
    deadline = time.monotonic() + timeout_s
    since = None
    while time.monotonic() < deadline:
        st, v = s.state(1), s.sim_vehicle(1)
        ok = (
            st is not None
            and v is not None
            and st.mission_state == "track"
            and math.hypot(*st.velocity_m_s[:2]) < STEADY_SPEED_M_S
            and v["tilt_deg"] < STEADY_TILT_DEG
        )
        now = time.monotonic()
        if not ok:
            since = None
        elif since is None:
            since = now
        elif now - since >= STEADY_FOR_S:
            return v
        time.sleep(0.05)
    raise AssertionError(f"not {what} within {timeout_s:g} s: state {s.state(1)}, vehicle {s.sim_vehicle(1)}")


def test_link_cut_for_1_s_then_for_10_s(cut_stack):
    s, relay = cut_stack
    s.wait_mission(1, "ready", 90)
    s.command("start", 1)
    s.wait_mission(1, "track", 60)
    v = _wait_steady(s, 30, "steady in the formation")
    failsafes = v["counters"]["failsafes"]

    # 1 s: inside the autopilot's offboard-loss timeout
    seen = _cut(s, relay, 1.0, v["p_enu_m"])
    assert seen["lost_reported"] and seen["unhealthy"], seen
    assert seen["modes"] == {"OFFBOARD"}, seen
    s.wait(lambda: "autopilot link back" in s.state(1).last_error, 10, "link back reported")
    s.wait(lambda: s.state(1).healthy, 10, "healthy again")
    assert s.state(1).mission_state == "track"
    v = s.sim_vehicle(1)
    assert v["mode"] == "OFFBOARD" and v["counters"]["failsafes"] == failsafes
    assert seen["max_dist_m"] < 1.0, seen

    # 10 s: the autopilot's offboard-loss failsafe lands it; the daemon must not take it back
    origin = _wait_steady(s, 30, "steady again before the long cut")["p_enu_m"]
    seen = _cut(s, relay, 10.0, origin)
    assert seen["lost_reported"] and seen["unhealthy"], seen
    assert "LAND" in seen["modes"], seen
    assert seen["max_dist_m"] < MAX_DRIFT_M, seen
    assert s.sim_vehicle(1)["counters"]["failsafes"] > failsafes
    s.wait_mission(1, "passive", 10)
    text = s.daemons[1].text()
    assert "autopilot left offboard" in text, text[-3000:]
    # passive: nothing of ours reaches the autopilot any more
    s.wait_setpoints_quiet(1, quiet_s=1.0, within_s=5.0)
    s.wait_mission(1, ("landed", "preflight", "ready"), 60)
    v = s.sim_vehicle(1)
    assert not v["armed"] and v["landed"] and not v["crashed"]
    assert math.dist(v["p_enu_m"][:2], origin[:2]) < MAX_DRIFT_M, (v, origin)
    assert s.sim_vehicle(1)["mode"] != "OFFBOARD"
