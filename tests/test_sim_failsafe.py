"""Failsafes as the real autopilots run them, driven by a raw pymavlink client that streams
SET_ATTITUDE_TARGET and then stops (MAVSDK would keep re-sending): PX4 offboard loss runs
COM_OBL_RC_ACT after COM_OF_LOSS_T (land → descends and disarms; hold → holds), a hard
touchdown is a crash that keeps the vehicle down, and ArduPilot's GUID_TIMEOUT levels it."""

from __future__ import annotations

import math
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from sim.cli import SimProcess
from tests.helpers import free_tcp_port, free_udp_port
from tests.test_sim_pymavlink import PX4_HOLD, PX4_OFFBOARD, MavClient

pytestmark = pytest.mark.fullstack

LAND_V, HOLD_V, CRASH_V, AP_V = range(4)
PX4_LAND = (4 << 16) | (6 << 24)
LEVEL_NORTH = [1.0, 0.0, 0.0, 0.0]  # NED/FRD: level, nose north


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    remote = [free_udp_port() for _ in range(4)]
    local = [free_udp_port() for _ in range(4)]
    vehicles = [
        {"flavour": "px4", "params": {"COM_OBL_RC_ACT": 4}},
        {"flavour": "px4"},
        {"flavour": "px4"},
        {"flavour": "ardupilot"},
    ]
    for i, v in enumerate(vehicles):
        v.update(start_enu_m=[4.0 * i, 0.0, 0.0], mavlink_port=remote[i], mavlink_local_port=local[i])
    cfg = {
        "vehicles": vehicles,
        "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]},
        "mocap": {"enabled": False},
    }
    p = SimProcess(cfg, tmp_path_factory.mktemp("sim_failsafe")).start()
    p.remote_ports = remote
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


@pytest.fixture
def client(sim):
    made = []

    def make(i: int) -> MavClient:
        c = MavClient(f"udpin:127.0.0.1:{sim.remote_ports[i]}", target=i + 1)
        c.wait_msg("LOCAL_POSITION_NED", 5.0)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def up_m(c: MavClient) -> float:
    return -c.latest["LOCAL_POSITION_NED"].z


def stream(c: MavClient, duration_s: float, thrust, q=LEVEL_NORTH) -> None:
    """Stream attitude setpoints at 25 Hz; ``thrust`` is a number or a function of the client."""
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        c.attitude_target(q, thrust(c) if callable(thrust) else thrust)
        c.pump(0.04)


def altitude_pd(target_up_m: float, hover: float):
    def thrust(c: MavClient) -> float:
        lp = c.latest["LOCAL_POSITION_NED"]
        return min(0.75, max(0.3, hover + 0.08 * (target_up_m + lp.z) + 0.12 * lp.vz))

    return thrust


def px4_offboard_climb(c: MavClient, target_up_m: float) -> None:
    """Stream, enter OFFBOARD, arm, and fly to ``target_up_m`` with the test's own altitude loop."""
    stream(c, 0.5, 0.0)
    c.attitude_target(LEVEL_NORTH, 0.0)
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 6) == mav.MAV_RESULT_ACCEPTED
    c.attitude_target(LEVEL_NORTH, 0.0)
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    end = time.monotonic() + 3.0
    while not (c.mode() == PX4_OFFBOARD and c.armed()) and time.monotonic() < end:
        stream(c, 0.1, 0.0)  # the next heartbeat shows the mode (1 Hz)
    assert c.mode() == PX4_OFFBOARD and c.armed()
    end = time.monotonic() + 30.0
    pd = altitude_pd(target_up_m, 0.49)
    while abs(up_m(c) - target_up_m) > 0.1 and time.monotonic() < end:
        stream(c, 0.2, pd)
    assert abs(up_m(c) - target_up_m) <= 0.1, f"did not reach {target_up_m} m: {up_m(c):.2f}"
    stream(c, 1.5, pd)


def test_px4_offboard_loss_lands_and_disarms(client):
    c = client(LAND_V)
    px4_offboard_climb(c, 2.0)
    t_stop = time.monotonic()
    c.pump(0.7)
    assert c.mode() == PX4_OFFBOARD, "failsafe fired before COM_OF_LOSS_T (1 s)"
    c.wait(lambda m: m.mode() == PX4_LAND, 2.0, "LAND after offboard loss")
    assert time.monotonic() - t_stop > 0.9
    assert any(sev == mav.MAV_SEVERITY_CRITICAL for sev, _ in c.text_with("Offboard lost: failsafe LAND"))
    z0 = up_m(c)
    c.wait(lambda m: up_m(m) < z0 - 0.5, 3.0, "descent")
    c.wait(lambda m: not m.armed(), 20.0, "disarm after the landing")
    assert up_m(c) < 0.05
    assert c.latest["EXTENDED_SYS_STATE"].landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    assert c.text_with("Disarmed after landing")


def _int_bits(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


def test_px4_offboard_loss_holds_when_configured(client):
    c = client(HOLD_V)
    c.m.mav.param_set_send(HOLD_V + 1, 1, b"COM_OBL_RC_ACT", _int_bits(5), mav.MAV_PARAM_TYPE_INT32)
    assert c.wait_msg("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OBL_RC_ACT").param_value == _int_bits(
        5
    )
    c.m.mav.param_set_send(HOLD_V + 1, 1, b"COM_OF_LOSS_T", 0.5, mav.MAV_PARAM_TYPE_REAL32)
    assert c.wait_msg("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T").param_value == 0.5
    px4_offboard_climb(c, 2.0)
    t_stop = time.monotonic()
    c.wait(lambda m: m.mode() == PX4_HOLD, 1.5, "HOLD after offboard loss")
    assert time.monotonic() - t_stop > 0.4
    z0 = up_m(c)
    worst = 0.0
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        c.pump(0.1)
        worst = max(worst, abs(up_m(c) - z0))
    assert worst < 0.3, f"HOLD wandered {worst:.2f} m"
    assert c.armed()
    assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    c.wait(lambda m: not m.armed(), 20.0, "disarm after LAND")


def test_hard_touchdown_is_a_crash_and_the_vehicle_stays_down(client):
    c = client(CRASH_V)
    px4_offboard_climb(c, 3.0)
    end = time.monotonic() + 5.0
    while not c.text_with("Crash detected") and time.monotonic() < end:
        stream(c, 0.1, 0.0)  # motors to zero thrust: free fall from 3 m, ~7.7 m/s at the ground
    crash = c.text_with("Crash detected")
    assert crash and crash[0][0] == mav.MAV_SEVERITY_CRITICAL, c.texts
    c.wait(lambda m: not m.armed(), 2.0, "motors off after the crash")
    hb = c.wait_msg("HEARTBEAT", 2.0)
    assert hb.system_status == mav.MAV_STATE_EMERGENCY
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_DENIED
    c.wait(lambda m: m.text_with("Arming denied: crash"), 2.0, "crash refusal text")
    ss = c.wait_msg("SYS_STATUS", 2.0)
    assert not ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK


def test_ardupilot_guid_timeout_levels_and_holds_altitude(client):
    c = client(AP_V)
    c.m.mav.param_set_send(AP_V + 1, 1, b"GUID_TIMEOUT", 1.0, mav.MAV_PARAM_TYPE_REAL32)
    assert c.wait_msg("PARAM_VALUE", 2.0, lambda m: m.param_id == "GUID_TIMEOUT").param_value == 1.0
    assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED  # GUIDED
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    end = time.monotonic() + 10.0
    while up_m(c) < 2.0 and time.monotonic() < end:
        stream(c, 0.1, 0.8)  # climb-rate semantics: 0.8 climbs
    roll = math.radians(10.0)
    q_roll = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]
    stream(c, 1.0, 0.5, q_roll)
    assert math.degrees(c.wait_msg("ATTITUDE", 1.0).roll) == pytest.approx(10.0, abs=1.5)
    t_stop = time.monotonic()
    z_stop = up_m(c)
    c.pump(0.6)
    assert math.degrees(c.latest["ATTITUDE"].roll) == pytest.approx(10.0, abs=1.5), (
        "levelled before GUID_TIMEOUT"
    )
    c.wait(lambda m: abs(math.degrees(m.latest["ATTITUDE"].roll)) < 2.0, 2.5, "level after GUID_TIMEOUT")
    assert time.monotonic() - t_stop > 0.9
    worst = 0.0
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        c.pump(0.1)
        worst = max(worst, abs(up_m(c) - z_stop))
    assert worst < 0.3, f"altitude not held after GUID_TIMEOUT: {worst:.2f} m"
    assert c.mode() == 4  # still GUIDED
    assert c.command(mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
    c.wait(lambda m: m.mode() == 9, 2.0, "LAND")
    c.wait(lambda m: not m.armed(), 20.0, "disarm after LAND")


def test_body_rate_setpoints_turn_the_vehicle():
    """type_mask 128 (attitude ignored): body rates in rad/s (FRD), here a yaw rate in offboard."""
    from sim.config import parse_config
    from sim.world import World

    w = World(parse_config({"zenoh": {"enabled": False}}), network=False)
    ap = w.vehicles[0].autopilot
    enc = mav.MAVLink(None, srcSystem=245, srcComponent=190)
    parser = mav.MAVLink(None)

    def send(msg) -> None:
        for m in parser.parse_buffer(msg.pack(enc)):  # through the real wire encoding
            ap.handle(m)

    def run(seconds: float, msg) -> None:
        for k in range(int(seconds * 500)):
            if k % 10 == 0:
                send(msg)  # 50 Hz
            w.step()

    level = mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, LEVEL_NORTH, 0, 0, 0, 0.6)
    run(0.5, level)
    assert ap.set_mode("OFFBOARD")[0] and ap.arm()[0]
    run(2.0, level)
    hover = 0.49
    yaw_rate = mav.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0, 0.5, hover)
    run(1.0, yaw_rate)
    yaw0 = ap.msg_attitude().yaw
    run(2.0, yaw_rate)
    att = ap.msg_attitude()
    turned = (att.yaw - yaw0 + math.pi) % (2 * math.pi) - math.pi
    assert att.yawspeed == pytest.approx(0.5, abs=0.1)  # FRD yaw rate: clockwise seen from above
    assert turned == pytest.approx(1.0, abs=0.15)
    assert abs(att.roll) < 0.05 and abs(att.pitch) < 0.05
    assert ap.counters["setpoints"] > 100 and ap.mode == "OFFBOARD"
