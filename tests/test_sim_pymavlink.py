"""Plain pymavlink clients against the simulator (a child process): heartbeats and identity,
a second independent client that arms and reads telemetry, message intervals, REQUEST_MESSAGE,
the PARAM protocol (PX4 bytewise and ArduPilot C-cast), offboard entry rules, the vision
estimate, and pilot takeover (DO_SET_MODE from another client, Zenoh command key)."""

from __future__ import annotations

import itertools
import json
import math
import os
import struct
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from sim.cli import SimProcess
from tests.helpers import free_tcp_port, free_udp_port, zenoh_peer_config

pytestmark = pytest.mark.fullstack

PX4_HOLD = (4 << 16) | (3 << 24)
PX4_POSCTL = 3 << 16
PX4_OFFBOARD = 6 << 16


class MavClient:
    """A pymavlink connection that keeps every STATUSTEXT and the latest message of each type."""

    def __init__(self, url: str, sysid: int = 246, target: int = 1):
        # pymavlink picks MAVLink 2 from the environment when the connection is made; restore it
        # afterwards so other tests in this process keep their own choice
        saved = os.environ.get("MAVLINK20")
        os.environ["MAVLINK20"] = "1"
        try:
            self.m = mavutil.mavlink_connection(
                url, source_system=sysid, source_component=190, dialect="common"
            )
        finally:
            if saved is None:
                del os.environ["MAVLINK20"]
            else:
                os.environ["MAVLINK20"] = saved
        self.target = target
        self.texts: list[tuple[int, str]] = []
        self.latest: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def close(self) -> None:
        self.m.close()

    def pump(self, duration_s: float = 0.0):
        """Read everything that arrives for ``duration_s`` (at least one non-blocking pass)."""
        end = time.monotonic() + duration_s
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(0.0, min(0.05, end - time.monotonic())))
            if msg is not None:
                self._note(msg)
            elif time.monotonic() >= end:
                return

    def _note(self, msg) -> None:
        t = msg.get_type()
        if msg.get_srcSystem() != self.target and t != "BAD_DATA":
            return
        self.latest[t] = msg
        self.counts[t] = self.counts.get(t, 0) + 1
        if t == "STATUSTEXT":
            self.texts.append((msg.severity, msg.text))

    def wait(self, pred, timeout_s: float, what: str):
        """Pump until ``pred(self)`` is truthy; returns its value."""
        deadline = time.monotonic() + timeout_s
        while True:
            v = pred(self)
            if v:
                return v
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
            msg = self.m.recv_match(blocking=True, timeout=0.05)
            if msg is not None:
                self._note(msg)

    def wait_msg(self, mtype: str, timeout_s: float = 3.0, cond=None):
        """The next ``mtype`` message (after this call) that satisfies ``cond``."""
        before = self.counts.get(mtype, 0)

        def got(c):
            m = c.latest.get(mtype)
            return m if c.counts.get(mtype, 0) > before and (cond is None or cond(m)) else None

        return self.wait(got, timeout_s, mtype)

    def heartbeat(self) -> None:
        self.m.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def command(self, cmd: int, *params: float, timeout_s: float = 3.0) -> int:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(self.target, 1, cmd, 0, *p)
        ack = self.wait_msg("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)
        return ack.result

    def text_with(self, word: str) -> list[tuple[int, str]]:
        return [(s, t) for s, t in self.texts if word.lower() in t.lower()]

    def rate_hz(self, mtype: str, duration_s: float = 2.0) -> float:
        before = self.counts.get(mtype, 0)
        t0 = time.monotonic()
        self.pump(duration_s)
        return (self.counts.get(mtype, 0) - before) / (time.monotonic() - t0)

    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return bool(hb and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def mode(self) -> int | None:
        hb = self.latest.get("HEARTBEAT")
        return None if hb is None else hb.custom_mode

    def attitude_target(self, q, thrust: float, type_mask: int = 7, rates=(0.0, 0.0, 0.0)) -> None:
        self.m.mav.set_attitude_target_send(0, self.target, 1, type_mask, list(q), *rates, thrust)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    remote = [free_udp_port() for _ in range(3)]
    local = [free_udp_port() for _ in range(3)]
    zport = free_tcp_port()
    vehicles = [
        {"flavour": "px4", "start_enu_m": [0.0, 0.0, 0.0]},
        {"flavour": "px4", "start_enu_m": [3.0, 0.0, 0.0], "estimate": "vision"},
        {"flavour": "ardupilot", "start_enu_m": [6.0, 0.0, 0.0]},
    ]
    for i, v in enumerate(vehicles):
        v["mavlink_port"] = remote[i]
        v["mavlink_local_port"] = local[i]
    cfg = {"vehicles": vehicles, "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]}, "mocap": {"enabled": False}}
    p = SimProcess(cfg, tmp_path_factory.mktemp("sim_pymavlink")).start()
    p.remote_ports, p.local_ports, p.zenoh_port = remote, local, zport
    yield p
    rc = p.stop()
    assert rc == 0, p.output()


@pytest.fixture
def primary(sim):
    """A client where MAVSDK would be: listening on the port the vehicle sends to."""
    clients = []

    def make(i: int) -> MavClient:
        c = MavClient(f"udpin:127.0.0.1:{sim.remote_ports[i]}", target=i + 1)
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


@pytest.fixture
def second(sim):
    """An independent client that talks to the vehicle's local port (as a ground station would)."""
    clients = []

    def make(i: int, sysid: int = 247) -> MavClient:
        c = MavClient(f"udpout:127.0.0.1:{sim.local_ports[i]}", sysid=sysid, target=i + 1)
        c.heartbeat()
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


def test_heartbeats_identify_px4_and_ardupilot(primary):
    px4 = primary(0)
    hb = px4.wait_msg("HEARTBEAT", 3.0)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == PX4_HOLD
    assert hb.system_status == mav.MAV_STATE_STANDBY
    rate = px4.rate_hz("HEARTBEAT", 3.5)
    assert 0.6 < rate < 1.5, rate
    ap = primary(2)
    hb = ap.wait_msg("HEARTBEAT", 3.0)
    assert hb.get_srcSystem() == 3 and hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == 0  # STABILIZE


def test_second_client_arms_and_reads_telemetry(primary, second):
    a = primary(0)
    b = second(0)
    lp = b.wait_msg("LOCAL_POSITION_NED", 3.0)
    assert (lp.x, lp.y, lp.z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    aq = b.wait_msg("ATTITUDE_QUATERNION", 3.0)
    assert math.sqrt(aq.q1**2 + aq.q2**2 + aq.q3**2 + aq.q4**2) == pytest.approx(1.0, abs=1e-6)
    att = b.wait_msg("ATTITUDE", 3.0)
    # facing north, level; the AHRS noise is a small fraction of a degree
    assert abs(att.roll) < 0.01 and abs(att.pitch) < 0.01 and abs(att.yaw) < 0.01
    ess = b.wait_msg("EXTENDED_SYS_STATE", 3.0)
    assert ess.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    ss = b.wait_msg("SYS_STATUS", 3.0)
    assert ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    gp = b.wait_msg("GLOBAL_POSITION_INT", 3.0)
    assert gp.relative_alt == 0 and gp.lat != 0
    assert b.rate_hz("LOCAL_POSITION_NED", 2.0) == pytest.approx(30.0, rel=0.2)
    assert b.rate_hz("ATTITUDE_QUATERNION", 2.0) == pytest.approx(50.0, rel=0.2)

    assert b.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    a.wait(lambda c: c.armed(), 3.0, "armed in the heartbeat seen by the other client")
    assert b.wait(lambda c: c.armed(), 3.0, "armed")
    assert b.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    a.wait(lambda c: not c.armed(), 3.0, "disarmed")


def test_attitude_telemetry_of_a_vehicle_at_rest_is_never_bit_identical(second):
    """A real IMU never holds still to the last bit: consecutive ATTITUDE_QUATERNION messages of
    a vehicle standing on the ground differ, by noise a small fraction of a degree."""
    b = second(0)
    samples = []
    for _ in range(30):
        m = b.wait_msg("ATTITUDE_QUATERNION", 3.0)
        samples.append((m.q1, m.q2, m.q3, m.q4, m.rollspeed, m.pitchspeed, m.yawspeed))
    assert all(x != y for x, y in itertools.pairwise(samples)), "two messages bit-identical"
    tilt_rad = [2.0 * math.hypot(s[1], s[2]) for s in samples]
    rates = [abs(r) for s in samples for r in s[4:]]
    assert max(tilt_rad) < math.radians(0.5) and max(rates) < 0.05
    assert max(tilt_rad) > 0.0 and max(rates) > 0.0


def test_message_intervals_and_requested_messages(second):
    b = second(0)
    b.wait_msg("HEARTBEAT", 3.0)
    lp = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert b.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lp, 100_000) == mav.MAV_RESULT_ACCEPTED
    assert b.rate_hz("LOCAL_POSITION_NED", 2.0) == pytest.approx(10.0, rel=0.2)
    assert b.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lp, -1) == mav.MAV_RESULT_ACCEPTED
    b.pump(0.2)
    assert b.rate_hz("LOCAL_POSITION_NED", 1.0) == 0.0
    assert b.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lp, 0) == mav.MAV_RESULT_ACCEPTED
    assert b.rate_hz("LOCAL_POSITION_NED", 2.0) == pytest.approx(30.0, rel=0.2)
    assert b.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 100_000) == mav.MAV_RESULT_UNSUPPORTED

    assert (
        b.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        == mav.MAV_RESULT_ACCEPTED
    )
    v = b.wait_msg("AUTOPILOT_VERSION", 2.0)
    assert v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert b.command(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == mav.MAV_RESULT_ACCEPTED
    b.wait_msg("AUTOPILOT_VERSION", 2.0)
    assert b.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION) == mav.MAV_RESULT_ACCEPTED
    home = b.wait_msg("HOME_POSITION", 2.0)
    assert (home.x, home.y, home.z) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert b.command(mav.MAV_CMD_REQUEST_MESSAGE, 9999) == mav.MAV_RESULT_UNSUPPORTED
    assert b.command(mav.MAV_CMD_DO_REPOSITION, 0) == mav.MAV_RESULT_UNSUPPORTED


def _int_bits(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


def test_param_protocol_px4_bytewise_and_ardupilot_c_cast(second):
    b = second(0)
    b.wait_msg("HEARTBEAT", 3.0)
    b.m.mav.param_request_list_send(1, 1)
    values = {}

    def all_params(c):
        m = c.latest.get("PARAM_VALUE")
        if m is not None:
            values[m.param_id] = m
        return m is not None and len(values) == m.param_count

    b.wait(all_params, 3.0, "every PARAM_VALUE")
    for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER", "COM_DISARM_LAND", "MIS_TAKEOFF_ALT"):
        assert name in values
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert values["COM_OBL_RC_ACT"].param_type == mav.MAV_PARAM_TYPE_INT32
    assert values["COM_OBL_RC_ACT"].param_value == _int_bits(0)

    b.m.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", _int_bits(5), mav.MAV_PARAM_TYPE_INT32)
    echo = b.wait_msg("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert echo.param_value == _int_bits(5)
    # out of range: refused, the stored value is echoed, a status text says why
    b.m.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", -5.0, mav.MAV_PARAM_TYPE_REAL32)
    echo = b.wait_msg("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T")
    assert echo.param_value == pytest.approx(1.0)
    b.wait(lambda c: c.text_with("COM_OF_LOSS_T"), 2.0, "a refusal status text")
    b.m.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, mav.MAV_PARAM_TYPE_REAL32)
    b.wait(lambda c: c.text_with("NO_SUCH_PARAM"), 2.0, "unknown parameter text")
    b.m.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
    assert b.wait_msg("PARAM_VALUE", 2.0).param_value == _int_bits(5)
    b.m.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", _int_bits(0), mav.MAV_PARAM_TYPE_INT32)
    b.wait_msg("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OBL_RC_ACT")

    ap = second(2)
    ap.wait_msg("HEARTBEAT", 3.0)
    ap.m.mav.param_set_send(3, 1, b"GUID_OPTIONS", 8.0, mav.MAV_PARAM_TYPE_INT32)
    echo = ap.wait_msg("PARAM_VALUE", 2.0, lambda m: m.param_id == "GUID_OPTIONS")
    assert echo.param_value == 8.0  # ArduPilot casts integers to float
    ap.m.mav.param_set_send(3, 1, b"GUID_OPTIONS", 0.0, mav.MAV_PARAM_TYPE_INT32)
    assert ap.wait_msg("PARAM_VALUE", 2.0, lambda m: m.param_id == "GUID_OPTIONS").param_value == 0.0


def test_offboard_entry_needs_a_setpoint_stream(second):
    b = second(0)
    b.wait_msg("HEARTBEAT", 3.0)
    assert b.command(mav.MAV_CMD_DO_SET_MODE, 1, 6) == mav.MAV_RESULT_DENIED
    b.wait(lambda c: c.text_with("setpoint stream"), 2.0, "refusal text")
    assert b.mode() == PX4_HOLD
    level = [1.0, 0.0, 0.0, 0.0]
    end = time.monotonic() + 0.6
    while time.monotonic() < end:
        b.attitude_target(level, 0.0)
        b.pump(0.05)
    b.attitude_target(level, 0.0)
    assert b.command(mav.MAV_CMD_DO_SET_MODE, 1, 6) == mav.MAV_RESULT_ACCEPTED
    b.wait(lambda c: c.mode() == PX4_OFFBOARD, 3.0, "OFFBOARD in the heartbeat")
    assert b.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3) == mav.MAV_RESULT_ACCEPTED
    b.wait(lambda c: c.mode() == PX4_HOLD, 3.0, "HOLD again")
    assert b.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 4) == mav.MAV_RESULT_UNSUPPORTED  # MISSION


def test_vision_estimate_feeds_local_position(second):
    v = second(1)
    v.wait_msg("HEARTBEAT", 3.0)
    v.pump(0.7)
    assert "LOCAL_POSITION_NED" not in v.latest, "no estimate yet, no local position"
    assert v.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_DENIED
    v.wait(lambda c: c.text_with("no position estimate"), 2.0, "refusal text")
    # vision at 30 Hz: NED position (north 1.5, east -0.5) as a mocap bridge would send it
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        v.m.mav.vision_position_estimate_send(int(time.time() * 1e6), 1.5, -0.5, 0.0, 0.0, 0.0, 0.0)
        v.pump(1 / 30)
    lp = v.latest["LOCAL_POSITION_NED"]
    assert (lp.x, lp.y, lp.z) == pytest.approx((1.5, -0.5, 0.0), abs=0.02)
    assert v.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert v.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    # ODOMETRY works as well
    nan21 = [math.nan] * 21
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        v.m.mav.odometry_send(
            int(time.time() * 1e6),
            mav.MAV_FRAME_LOCAL_NED,
            mav.MAV_FRAME_BODY_FRD,
            2.0,
            0.25,
            0.0,
            [1, 0, 0, 0],
            *([math.nan] * 6),
            nan21,
            nan21,
        )
        v.pump(1 / 30)
    lp = v.wait_msg("LOCAL_POSITION_NED", 1.0)
    assert (lp.x, lp.y) == pytest.approx((2.0, 0.25), abs=0.05)
    # vision stops: after 0.5 s the estimate is gone and LOCAL_POSITION_NED stops
    v.pump(0.8)
    n = v.counts.get("LOCAL_POSITION_NED", 0)
    v.pump(0.5)
    assert v.counts.get("LOCAL_POSITION_NED", 0) == n


def test_pilot_takeover_by_mavlink_and_zenoh(primary, second, sim):
    from flightd.io.bus import Bus

    a = primary(0)
    b = second(0, sysid=248)
    a.wait_msg("HEARTBEAT", 3.0)
    assert b.command(mav.MAV_CMD_DO_SET_MODE, 1, 3) == mav.MAV_RESULT_ACCEPTED
    a.wait(lambda c: c.mode() == PX4_POSCTL, 3.0, "POSCTL set by the other client")
    with Bus.open(zenoh_peer_config(None, [sim.zenoh_port])) as bus:
        pub = bus.publisher("sim/1/cmd", realtime=False)
        status = bus.subscribe_latest("sim/status")
        # the first puts may precede route discovery: repeat until the mode changes
        deadline = time.monotonic() + 5.0
        while a.mode() != PX4_HOLD and time.monotonic() < deadline:
            pub.put(json.dumps({"set_mode": "HOLD"}).encode())
            a.pump(0.2)
        assert a.mode() == PX4_HOLD
        pub.put(json.dumps({"push": {"displacement_m": [1.0, 0.0, 0.0]}}).encode())  # 1 m east
        lp = a.wait_msg("LOCAL_POSITION_NED", 3.0, lambda m: m.y > 0.9)
        assert lp.y == pytest.approx(1.0, abs=0.01) and abs(lp.x) < 0.01
        pub.put(json.dumps({"push": {"displacement_m": [-1.0, 0.0, 0.0]}}).encode())
        a.wait_msg("LOCAL_POSITION_NED", 3.0, lambda m: abs(m.y) < 0.01)
        pub.put(b'{"set_mode": "WARP_SPEED"}')

        def cmd_error():
            s = status.latest()
            return s and json.loads(s[1]).get("last_cmd_error")

        err = a.wait(lambda c: cmd_error(), 3.0, "the status key to report the bad command")
        assert "WARP_SPEED" in err
