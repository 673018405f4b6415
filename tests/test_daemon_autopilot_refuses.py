"""The autopilot refuses arming or offboard, or never answers, in full stack.

The simulator's ``refuse`` command makes its autopilot deny every arm request, deny entering
the offboard mode, or leave arm / mode commands unanswered (``sim/world.py``). Each time the
daemon reports the refusal in its published state and its log, asks again at most the
supervisor's number of attempts (``arm_attempts``, ``offboard_attempts``; the MAVSDK
retransmissions of an unanswered command on top), waits its back-off between attempts, and
returns to ``ready`` on the ground, disarmed; the commands the simulator received are counted
and stay counted (no retry storm).
"""

from __future__ import annotations

import itertools
import re
import time
from datetime import datetime

import pytest

from flightd.vehicle import supervisor as sv
from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack

PARAMS = sv.SupervisorParams()
#: MAVSDK sends an unanswered COMMAND_LONG this many times in all before it gives up
MAVSDK_TRANSMISSIONS = 4


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    veh = {"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}
    s = Stack(str(tmp_path_factory.mktemp("refuses")), [veh], vehicle_cfg={"mission": {"autostart": False}})
    try:
        s.start()
        s.wait_mission(1, "ready", 90)
        yield s
    finally:
        s.close()


def _refuse(s: Stack, arm: bool = False, offboard: bool = False, silent: bool = False) -> None:
    """Set every refusal (none left over from another test), and wait for the daemon in ``ready``."""
    what = {"arm": arm, "offboard": offboard, "silent": silent}
    s.sim_command(1, {"refuse": what})
    s.wait(lambda: all(s.sim_vehicle(1)["refuse"][k] == v for k, v in what.items()), 10, f"sim refuse {what}")
    s.wait_mission(1, "ready", 60)


def _counter(s: Stack, name: str) -> int:
    return s.sim_vehicle(1)["counters"][name]


def _quiet(s: Stack, name: str, quiet_s: float = 2.0) -> int:
    """The counter once it has not moved for ``quiet_s`` (the daemon sits in ``ready``)."""
    n, since = _counter(s, name), time.monotonic()
    deadline = since + 30
    while time.monotonic() - since < quiet_s:
        assert time.monotonic() < deadline, f"{name} keeps growing"
        time.sleep(0.1)
        assert s.state(1).mission_state == "ready"
        if (c := _counter(s, name)) != n:
            n, since = c, time.monotonic()
    return n


def _log_times(s: Stack, pattern: str, since_char: int) -> list[float]:
    """Wall times (s) of the daemon's log lines from ``since_char`` on matching ``pattern``
    (asctime, ms resolution)."""
    out = []
    for line in s.daemons[1].text()[since_char:].splitlines():
        if re.search(pattern, line):
            stamp = datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
            out.append(stamp.timestamp())
    return out


def test_refused_arming_is_reported_retried_with_back_off_and_bounded(stack):
    s = stack
    _refuse(s, arm=True)
    before = _counter(s, "arm_requests")
    log_at = len(s.daemons[1].text())
    s.command("start", 1)
    st = s.wait(
        lambda: (st := s.state(1)) and "arming failed" in st.last_error and st, 30, "arming failed reported"
    )
    assert f"after {PARAMS.arm_attempts} attempts" in st.last_error
    assert "refused" in st.last_error.lower() or "denied" in st.last_error.lower(), st.last_error
    s.wait_mission(1, "ready", 30)
    assert not s.sim_vehicle(1)["armed"]
    sent = _quiet(s, "arm_requests") - before
    assert sent == PARAMS.arm_attempts  # denied at once: MAVSDK does not resend
    times = _log_times(s, r"vehicle 1: arm failed", log_at)
    assert len(times) == PARAMS.arm_attempts, s.daemons[1].text()[-3000:]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert min(gaps) >= PARAMS.arm_retry_backoff_s - 0.01, gaps
    _refuse(s)


def test_refused_offboard_is_reported_and_disarms_on_the_ground(stack):
    s = stack
    _refuse(s, offboard=True)
    modes_before = _counter(s, "mode_requests")
    s.command("start", 1)
    s.wait(
        lambda: (st := s.state(1)) and "offboard refused" in st.last_error, 30, "offboard refusal reported"
    )
    s.wait_mission(1, "ready", 30)
    v = s.sim_vehicle(1)
    assert not v["armed"] and v["landed"] and v["mode"] != "OFFBOARD"
    assert s.state(1).position_m[2] < 0.2
    text = s.daemons[1].text()
    assert "mission offboard -> disarm (offboard refused)" in text, text[-3000:]
    # the offboard starts asked for, plus at most one offboard stop on the ground
    modes = _quiet(s, "mode_requests") - modes_before
    assert PARAMS.offboard_attempts <= modes <= PARAMS.offboard_attempts + 1, modes
    _refuse(s)


def test_an_autopilot_that_never_answers_is_reported_and_bounded(stack):
    s = stack
    _refuse(s, silent=True)
    before = _counter(s, "arm_requests")
    s.command("start", 1)
    st = s.wait(
        lambda: (st := s.state(1)) and "arming failed" in st.last_error and st, 60, "unanswered arm reported"
    )
    assert "timeout" in st.last_error.lower() or "no answer" in st.last_error, st.last_error
    s.wait_mission(1, "ready", 60)
    assert not s.sim_vehicle(1)["armed"]
    sent = _quiet(s, "arm_requests") - before
    assert PARAMS.arm_attempts <= sent <= PARAMS.arm_attempts * MAVSDK_TRANSMISSIONS, sent
    assert _counter(s, "commands_unanswered") >= sent
    _refuse(s)
    # and the next start flies: nothing of the refusals is left
    s.command("start", 1)
    s.wait_mission(1, "takeoff", 30)
    s.command("land", 1)
    s.wait_mission(1, ("landed", "preflight", "ready"), 60)
