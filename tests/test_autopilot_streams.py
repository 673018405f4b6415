"""The stream rates the daemon's link asks for, against the simulator over real MAVSDK.

At discovery ``AutopilotLink`` sets the intervals of the streams it reads and turns off those
nobody on the link reads (MAV_CMD_SET_MESSAGE_INTERVAL). A second MAVLink client (pymavlink, on
the simulated autopilot's local port) reads the intervals back with MAV_CMD_GET_MESSAGE_INTERVAL
and watches the streams themselves. An autopilot that denies every interval request (the
simulator's ``refuse.intervals``) keeps its own rates: the link connects and keeps its telemetry,
with a warning per refused stream (the Euler ATTITUDE is not even asked off while its replacement
is refused), and a daemon on it flies a take-off, tracking and landing.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from flightd.geometry import frames
from flightd.io import autopilot as ap
from flightd.io.autopilot import STREAM_RATES_HZ, AutopilotLink, interval_us
from sim.config import DEFAULT_TELEMETRY_HZ
from sim.scenario.stack import Stack
from tests.helpers import async_wait_until

#: s allowed for the autopilot's answers and for a stream change to show
ANSWER_DEADLINE_S = 10.0
#: s over which the second client counts the streams
WATCH_S = 2.0


def test_the_requested_rates_keep_the_link_alive_and_the_cross_check_fed():
    """Pure: the attitude (the link's liveness) sends several messages per link timeout, and
    every stream the daemon reads is on."""
    att_hz = STREAM_RATES_HZ[ap.MSG_ID_ATTITUDE_QUATERNION]
    assert att_hz is not None and att_hz * ap.LINK_TIMEOUT_S >= 5
    for msg_id in (ap.MSG_ID_GLOBAL_POSITION_INT, ap.MSG_ID_SYS_STATUS, ap.MSG_ID_EXTENDED_SYS_STATE):
        assert STREAM_RATES_HZ[msg_id] is not None and STREAM_RATES_HZ[msg_id] >= 1.0
    assert ap.MSG_ID_HEARTBEAT not in STREAM_RATES_HZ
    assert interval_us(None) == -1 and interval_us(20.0) == 50_000


class _AnsweredAtOnce(AutopilotLink):
    """A link whose every interval request is answered before ``_send_interval`` returns, on
    the caller's thread: the earliest an answer can come on MAVSDK's thread, while
    ``set_stream_rates`` may still be sending the rest. ``mav_result`` is the answer."""

    def __init__(self, mav_result: int):
        super().__init__("udpin://127.0.0.1:14540", 1)
        self.mav_result = mav_result
        self.sent: list[int] = []

    def _send_interval(self, msg_id, hz):
        self.sent.append(msg_id)
        ack = SimpleNamespace(fields_json=f'{{"result": {self.mav_result}}}')
        self._on_interval_ack(SimpleNamespace(name="SUCCESS"), ack, (msg_id, hz))


@pytest.mark.parametrize("mav_result", [0, 2], ids=["accepted", "refused"])
def test_a_stream_waiting_for_its_replacement_is_asked_once_however_soon_the_answer(mav_result):
    """Pure: the Euler ATTITUDE is asked off only from the answer accepting its replacement,
    once, and never where that was refused, even when the answer comes before the other
    streams are sent."""
    link = _AnsweredAtOnce(mav_result)
    link.set_stream_rates(STREAM_RATES_HZ)
    dependent = ap.MSG_ID_ATTITUDE
    others = [m for m in STREAM_RATES_HZ if m != dependent]
    assert sorted(m for m in link.sent if m != dependent) == sorted(others), link.sent
    if mav_result == 0:
        assert link.sent.count(dependent) == 1, link.sent
        assert link.sent.index(dependent) > link.sent.index(ap.MSG_ID_ATTITUDE_QUATERNION)
        assert all(r == "accepted" for r in link.stream_results.values()), link.stream_results
    else:
        assert dependent not in link.sent, link.sent
        assert link.stream_results[dependent].startswith("not asked: stream 31"), link.stream_results
    assert set(link.stream_results) == set(STREAM_RATES_HZ)
    assert not link._pending_rates


def test_the_plain_float_callbacks_convert_as_the_frames_module_does():
    """Pure: the attitude and velocity callbacks (MAVSDK's fields in, NED/FRD) store what
    :mod:`flightd.geometry.frames` gives, and drop a non-finite sample."""
    rng = np.random.default_rng(7)
    link = AutopilotLink("udpin://127.0.0.1:14540", 1)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        link._on_attitude(SimpleNamespace(w=q[0], x=q[1], y=q[2], z=q[3]))
        want = frames.attitude_ned_frd_to_enu_flu(q)
        assert np.allclose(link.telemetry.attitude[0], want, atol=1e-12), (link.telemetry.attitude, want)
        v = rng.normal(size=3)
        link._on_velocity(SimpleNamespace(north_m_s=v[0], east_m_s=v[1], down_m_s=v[2]))
        assert np.allclose(link.telemetry.velocity[0], frames.ned_to_enu(v), atol=1e-12)
    kept_q, kept_v = link.telemetry.attitude, link.telemetry.velocity
    link._on_attitude(SimpleNamespace(w=math.nan, x=0.0, y=0.0, z=0.0))
    link._on_attitude(SimpleNamespace(w=math.inf, x=-math.inf, y=0.0, z=0.0))
    link._on_velocity(SimpleNamespace(north_m_s=0.0, east_m_s=math.inf, down_m_s=0.0))
    assert link.telemetry.attitude is kept_q and link.telemetry.velocity is kept_v


class Client:
    """A second MAVLink client on the simulated autopilot's local port (like a ground station)."""

    def __init__(self, local_port: int, sysid: int):
        self.sysid = sysid
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{local_port}", source_system=250, source_component=190
        )
        self.heartbeat()

    def heartbeat(self) -> None:
        """Keeps this client among the autopilot's destinations."""
        self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL's interval for ``msg_id`` (-1: off), asked with GET_MESSAGE_INTERVAL."""
        end = time.monotonic() + ANSWER_DEADLINE_S
        while time.monotonic() < end:
            self.heartbeat()
            self.conn.mav.command_long_send(
                self.sysid, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id, 0, 0, 0, 0, 0, 0
            )
            got_until = time.monotonic() + 1.0
            while time.monotonic() < got_until:
                m = self.conn.recv_match(type="MESSAGE_INTERVAL", blocking=True, timeout=0.2)
                if m is not None and m.message_id == msg_id and m.get_srcSystem() == self.sysid:
                    return int(m.interval_us)
        raise AssertionError(f"no MESSAGE_INTERVAL for message {msg_id}")

    def count(self, duration_s: float) -> dict[str, int]:
        """Messages of each type from the autopilot within ``duration_s``."""
        out: dict[str, int] = {}
        self.heartbeat()
        while self.conn.recv_match(blocking=False) is not None:
            pass  # what queued before the window
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == self.sysid:
                out[m.get_type()] = out.get(m.get_type(), 0) + 1
        return out

    def close(self) -> None:
        self.conn.close()


def _refuse_intervals(stack: Stack, sysid: int) -> None:
    stack.sim_command(sysid, {"refuse": {"intervals": True}})
    stack.wait(
        lambda: (v := stack.sim_vehicle(sysid)) and v["refuse"]["intervals"], 10, "sim refuse intervals"
    )


@pytest.mark.fullstack
@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
@pytest.mark.parametrize("refusing", [False, True], ids=["honoured", "refused"])
def test_link_sets_the_stream_intervals_it_asks_for(tmp_path, flavour, refusing, caplog):
    veh = {"flavour": flavour, "start_enu_m": [1.0, 0.0, 0.0]}
    with Stack(str(tmp_path / "streams"), [veh]) as stack:
        stack.start(daemons=False)
        sysid = stack.sysids[0]
        if refusing:
            _refuse_intervals(stack, sysid)
        url = f"udpin://127.0.0.1:{stack.mav_ports[0]}"
        client = Client(stack.mav_local[0], sysid)
        caplog.set_level(logging.WARNING, logger="flightd.autopilot")

        async def run():
            link = AutopilotLink(url, sysid, flavour)
            try:
                assert await link.connect(timeout_s=20.0), "no autopilot found"
                await async_wait_until(
                    lambda: len(link.stream_results) == len(STREAM_RATES_HZ),
                    ANSWER_DEADLINE_S,
                    0.02,
                    "an answer to every interval request",
                )
                tel = link.telemetry
                # the telemetry the daemon reads keeps coming, and the link stays alive
                t0 = time.monotonic()
                await async_wait_until(
                    lambda: (
                        tel.attitude is not None
                        and tel.attitude[1] > t0
                        and tel.velocity is not None
                        and tel.velocity[1] > t0
                    ),
                    ANSWER_DEADLINE_S,
                    0.02,
                    "fresh attitude and velocity telemetry",
                )
                return dict(link.stream_results), link
            except BaseException:
                await link.close()
                raise

        async def watch(link):
            # the link must hold while the second client watches the streams
            lost = []
            task = asyncio.get_running_loop().run_in_executor(None, client.count, WATCH_S)
            while not task.done():
                lost.append(link.link_lost())
                await asyncio.sleep(0.05)
            counts = await task
            await link.close()
            return counts, any(lost)

        async def both():
            results, link = await run()
            counts, lost = await watch(link)
            return results, counts, lost

        try:
            results, counts, lost = asyncio.run(both())
            assert not lost, "the link counted as lost while the streams ran at the requested rates"
            for msg_id, hz in STREAM_RATES_HZ.items():
                name = mav.mavlink_map[msg_id].msgname
                got = client.interval_us(msg_id)
                if refusing:
                    if msg_id in ap.STREAM_REPLACED_BY:  # not even asked: its replacement was refused
                        assert results[msg_id].startswith("not asked: stream 31"), results
                    else:
                        assert results[msg_id] == "refused (MAV_RESULT 2)", results
                    default_hz = DEFAULT_TELEMETRY_HZ[name]
                    assert got == round(1e6 / default_hz), f"{name}: {got} us, the autopilot's own rate kept"
                else:
                    assert results[msg_id] == "accepted", results
                    assert got == interval_us(hz), f"{name}: {got} us, asked for {interval_us(hz)}"
                    if hz is None:
                        assert counts.get(name, 0) == 0, f"{name} still streams: {counts}"
                    else:
                        # well within the requested rate (loopback, nothing lost)
                        assert 0.5 * hz * WATCH_S <= counts.get(name, 0) <= 1.5 * hz * WATCH_S + 1, counts
            warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
            refused = [w for w in warnings if "autopilot stream" in w]
            if refusing:
                assert len(refused) == len(STREAM_RATES_HZ), warnings
                assert all("own rate" in w for w in refused), refused
                n_denied = sum("refused (MAV_RESULT 2)" in w for w in refused)
                assert n_denied == len(STREAM_RATES_HZ) - len(ap.STREAM_REPLACED_BY), refused
                # the Euler attitude stays while its replacement is refused
                assert counts.get("ATTITUDE", 0) > 0, counts
            else:
                assert not refused, refused
        finally:
            client.close()


@pytest.mark.fullstack
def test_a_daemon_on_an_autopilot_that_refuses_the_rates_flies_and_warns(tmp_path):
    veh = {"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0]}
    vc = {"formation": {"altitude_m": 1.5}, "mission": {"autostart": False}}
    with Stack(str(tmp_path / "refusing"), [veh], vehicle_cfg=vc) as stack:
        stack.start(daemons=False)
        sysid = stack.sysids[0]
        _refuse_intervals(stack, sysid)
        stack.start_daemon(sysid)
        stack.wait_mission(sysid, "ready", 60)
        stack.command("start", sysid)
        stack.wait_mission(sysid, "track", 90)
        stack.command("land", sysid)
        stack.wait_mission(sysid, ("landed", "preflight", "ready"), 60)
        log_text = stack.daemons[sysid].text()
        refused = [ln for ln in log_text.splitlines() if "autopilot stream" in ln and "MAV_RESULT 2" in ln]
        asked = len(STREAM_RATES_HZ) - len(ap.STREAM_REPLACED_BY)  # the rest wait for a refused one
        assert len(refused) >= asked, log_text[-3000:]
        assert "not asked: stream 31" in log_text, log_text[-3000:]
        assert stack.sim_vehicle(sysid)["counters"]["commands_denied"] >= asked
