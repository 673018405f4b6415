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

from flightd.io.autopilot import AutopilotLink, _DirectCalls, _WrapperCalls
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


@pytest.mark.parametrize("kind", ["direct", "wrappers"])
def test_setpoints_and_poses_arrive_with_their_values_through_the_direct_calls(tmp_path, kind):
    """The setpoint path's own calls into libmavsdk (``_DirectCalls``; with ``wrappers`` the
    fallback through MAVSDK's public wrappers, ``_WrapperCalls``): every forwarded pose
    reaches the simulated autopilot as a vision position it accepts, and an attitude setpoint
    arrives with its values: in offboard the vehicle leaves the ground on the thrust sent and
    tilts by the roll sent. After the offboard plugin is replaced (``release_offboard``) the
    setpoints go on through the new one."""
    from flightd.geometry import quaternion as quat

    roll_deg, thrust = 12.0, 0.62
    with Stack(str(tmp_path / kind), [{"flavour": "px4", "start_enu_m": [0.0, 0.0, 0.0]}]) as stack:
        stack.start(daemons=False)
        url = f"udpin://127.0.0.1:{stack.mav_ports[0]}"
        sysid = stack.sysids[0]

        def sim():
            return stack.wait(lambda: stack.sim_vehicle(sysid), 10.0, "simulator status")

        async def run():
            link = AutopilotLink(url, sysid, "px4")
            try:
                assert await link.connect(timeout_s=30.0), "no autopilot found"
                assert isinstance(link._calls, _DirectCalls)  # this MAVSDK is built as they expect
                if kind == "wrappers":
                    link._calls_kind, link._calls = _WrapperCalls, None
                tel = link.telemetry
                assert await _until(lambda: tel.heartbeat_s is not None, ANSWER_DEADLINE_S)
                vision0 = sim()["counters"]["vision"]
                q = quat.from_yaw_wxyz(0.3)
                for _ in range(20):
                    link.forward_mocap(time.time(), (0.0, 0.0, 0.0), q)
                    await asyncio.sleep(0.02)
                assert link.mocap_forwarded == 20
                assert await _until(lambda: sim()["counters"]["vision"] >= vision0 + 15, ANSWER_DEADLINE_S), (
                    sim()
                )
                assert sim()["counters"]["vision_rejected"] == 0

                link.send_attitude(0.0, 0.0, 0.0, 0.0)  # idle on the ground: a setpoint before offboard
                await link.arm()
                await link.start_offboard()
                assert await _until(lambda: sim()["mode"] == "OFFBOARD", ANSWER_DEADLINE_S), sim()
                sent0 = sim()["counters"]["setpoints"]

                def airborne_and_tilted() -> bool:
                    v = sim()
                    return v["p_enu_m"][2] > 0.2 and abs(v["tilt_deg"] - roll_deg) < 2.0

                end = time.monotonic() + 10.0
                while time.monotonic() < end and not airborne_and_tilted():
                    link.send_attitude(roll_deg, 0.0, 0.0, thrust)
                    await asyncio.sleep(0.02)
                v = sim()
                assert airborne_and_tilted(), v
                assert v["counters"]["setpoints"] > sent0 and link.setpoints_sent > 0

                link.release_offboard()  # a new plugin: the calls follow it
                before = sim()["counters"]["setpoints"]
                for _ in range(10):
                    link.send_attitude(0.0, 0.0, 0.0, 0.5)
                    await asyncio.sleep(0.02)
                assert await _until(lambda: sim()["counters"]["setpoints"] > before, ANSWER_DEADLINE_S)
                assert type(link._calls) is {"direct": _DirectCalls, "wrappers": _WrapperCalls}[kind]
                link.failsafe_sync("land")
            finally:
                await link.close()

        asyncio.run(run())
