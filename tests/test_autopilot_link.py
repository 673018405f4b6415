"""``AutopilotLink`` against the simulator over real MAVSDK: what the daemon knows right after
discovery.

MAVSDK finds the autopilot by a heartbeat, and subscriptions made after that see only the next
one. The link asks for HEARTBEAT and EXTENDED_SYS_STATE at once (MAV_CMD_REQUEST_MESSAGE). Here
the simulated autopilot sends both every 20 s, so an answer within a few seconds can only be the
requested one.
"""

from __future__ import annotations

import asyncio
import time

import pytest

from flightd.io.autopilot import AutopilotLink
from sim.scenario.stack import Stack

pytestmark = pytest.mark.fullstack

#: s between the simulator's periodic HEARTBEAT and EXTENDED_SYS_STATE
SLOW_PERIOD_S = 20.0
#: s allowed for a requested message to come back: well below SLOW_PERIOD_S
ANSWER_DEADLINE_S = 6.0


async def _until(pred, deadline_s: float) -> bool:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if pred():
            return True
        await asyncio.sleep(0.02)
    return pred()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_state_is_known_at_once_after_discovery_and_armed_follows_the_heartbeat(tmp_path, flavour):
    slow = {"HEARTBEAT": 1.0 / SLOW_PERIOD_S, "EXTENDED_SYS_STATE": 1.0 / SLOW_PERIOD_S}
    veh = {"flavour": flavour, "start_enu_m": [1.0, 0.0, 0.0], "telemetry_hz": slow}
    with Stack(str(tmp_path / "link"), [veh]) as stack:
        stack.start(daemons=False)
        url = f"udpin://127.0.0.1:{stack.mav_ports[0]}"

        async def run():
            link = AutopilotLink(url, stack.sysids[0], flavour)
            try:
                # discovery waits for a periodic heartbeat: up to one slow period
                assert await link.connect(timeout_s=SLOW_PERIOD_S + 20.0), "no autopilot found"
                tel = link.telemetry
                answered = await _until(
                    lambda: tel.heartbeat_s is not None and tel.landed_state != "UNKNOWN", ANSWER_DEADLINE_S
                )
                assert answered, f"heartbeat {tel.heartbeat_s}, landed state {tel.landed_state}"
                assert tel.landed_state == "ON_GROUND" and not tel.in_air
                assert not tel.armed and tel.flight_mode
                # armed is read from the heartbeat's base_mode: the next heartbeat shows the arm
                await link.arm()
                link.request_message(0)
                assert await _until(lambda: tel.armed, ANSWER_DEADLINE_S), "arm not seen"
                await link.disarm()
                link.request_message(0)
                assert await _until(lambda: not tel.armed, ANSWER_DEADLINE_S), "disarm not seen"
            finally:
                await link.close()

        asyncio.run(run())
