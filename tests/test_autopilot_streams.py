"""The stream rates the daemon's link asks for, against the simulator over real MAVSDK.

At discovery ``AutopilotLink`` sets the intervals of the streams it reads and turns off those
nobody on the link reads (MAV_CMD_SET_MESSAGE_INTERVAL). A second MAVLink client (pymavlink, on
the simulated autopilot's local port) reads the intervals back with MAV_CMD_GET_MESSAGE_INTERVAL
and watches the streams themselves. An autopilot that denies every interval request (the
simulator's ``refuse.intervals``) keeps its own rates: the link connects and keeps its telemetry,
with a warning per refused rate the daemon needs and one info line listing the streams it asked
off (the Euler ATTITUDE is not even asked off while its replacement is refused), and a daemon on
it flies a take-off, tracking and landing. With the simulator's ``px4-onboard`` preset (PX4's
whole onboard set) the link turns off every stream it does not read, and the simulator then
sends only the ones it asked for.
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
from flightd.io.autopilot import STREAM_RATES_HZ, STREAMS_UNREAD, AutopilotLink, interval_us
from sim.autopilot.telemetry import STREAM_IDS
from sim.config import PX4_ONBOARD_TELEMETRY_HZ, TELEMETRY_PRESETS
from sim.scenario.stack import Stack
from tests.helpers import async_wait_until

#: s allowed for the autopilot's answers and for a stream change to show
ANSWER_DEADLINE_S = 10.0
#: s over which the second client counts the streams
WATCH_S = 2.0
#: streams the daemon leaves at the autopilot's rates (MAVSDK relies on both)
UNTOUCHED = {"HEARTBEAT", "HOME_POSITION"}
#: the streams the daemon reads, by name
READ = {mav.mavlink_map[m].msgname for m, hz in STREAM_RATES_HZ.items() if hz is not None}
#: what an interval refusal is logged as: a warning per rate, one info line for the off requests
SUMMARY = "autopilot streams not read here left at the autopilot's own rates"


def test_the_requested_rates_keep_the_link_alive_and_the_cross_check_fed():
    """Pure: the attitude (the link's liveness) sends several messages per link timeout, and
    every stream the daemon reads is on."""
    att_hz = STREAM_RATES_HZ[ap.MSG_ID_ATTITUDE_QUATERNION]
    assert att_hz is not None and att_hz * ap.LINK_TIMEOUT_S >= 5
    for msg_id in (ap.MSG_ID_GLOBAL_POSITION_INT, ap.MSG_ID_SYS_STATUS, ap.MSG_ID_EXTENDED_SYS_STATE):
        assert STREAM_RATES_HZ[msg_id] is not None and STREAM_RATES_HZ[msg_id] >= 1.0
    assert ap.MSG_ID_HEARTBEAT not in STREAM_RATES_HZ
    assert interval_us(None) == -1 and interval_us(20.0) == 50_000


def test_every_stream_of_px4s_onboard_set_is_read_turned_off_or_left_to_mavsdk():
    """Pure: each message of PX4's onboard set is one the daemon reads (asked at a rate), one it
    turns off, or the HEARTBEAT / HOME_POSITION MAVSDK needs, and the ids are MAVLink's."""
    unread = set(STREAMS_UNREAD.values())
    assert not unread & READ and not unread & UNTOUCHED
    assert set(PX4_ONBOARD_TELEMETRY_HZ) == unread | READ | UNTOUCHED
    for msg_id, name in STREAMS_UNREAD.items():
        assert mav.mavlink_map[msg_id].msgname == name and STREAM_RATES_HZ[msg_id] is None
    for name in READ | UNTOUCHED:
        assert mav.mavlink_map[STREAM_IDS[name]].msgname == name


class _AnsweredAtOnce(AutopilotLink):
    """A link whose every interval request is answered before ``_send_interval`` returns, on
    the caller's thread: the earliest an answer can come on MAVSDK's thread, while
    ``set_stream_rates`` may still be sending the rest. ``mav_result`` is the answer
    (``off_result`` the answer to an off request, if given)."""

    def __init__(self, mav_result: int, off_result: int | None = None):
        super().__init__("udpin://127.0.0.1:14540", 1)
        self.mav_result = mav_result
        self.off_result = mav_result if off_result is None else off_result
        self.sent: list[int] = []

    def _send_interval(self, msg_id, hz):
        self.sent.append(msg_id)
        result = self.mav_result if hz is not None else self.off_result
        ack = SimpleNamespace(fields_json=f'{{"result": {result}}}')
        self._on_interval_ack(SimpleNamespace(name="SUCCESS"), ack, (msg_id, hz))


@pytest.mark.parametrize(
    ("rate_result", "off_result"),
    [(0, 0), (0, 3), (2, 2), (4, 0)],
    ids=["all-accepted", "offs-unsupported", "all-denied", "rates-failed"],
)
def test_a_refused_rate_is_a_warning_and_the_refused_offs_one_info_line(rate_result, off_result, caplog):
    """Pure: each refused rate the daemon needs is a warning; the off requests an autopilot
    refuses (one that does not know a message answers UNSUPPORTED) are one info line listing
    them, logged once all have their answer; nothing is logged when everything is accepted."""
    caplog.set_level(logging.INFO, logger="flightd.autopilot")
    link = _AnsweredAtOnce(rate_result, off_result)
    link.set_stream_rates(STREAM_RATES_HZ)
    assert set(link.stream_results) == set(STREAM_RATES_HZ)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    infos = [
        r.getMessage() for r in caplog.records if r.levelno == logging.INFO and SUMMARY in r.getMessage()
    ]
    n_rates = sum(hz is not None for hz in STREAM_RATES_HZ.values())
    assert len(warnings) == (0 if rate_result == 0 else n_rates), warnings
    assert all("own rate" in w and " Hz: refused" in w for w in warnings), warnings
    if rate_result == 0 and off_result == 0:
        assert not infos, infos
        return
    assert len(infos) == 1, infos
    # the Euler ATTITUDE is listed too: refused, or not asked while its replacement was refused
    left = dict(STREAMS_UNREAD) if off_result != 0 else {ap.MSG_ID_ATTITUDE: "ATTITUDE"}
    assert f"({len(left)} of {len(STREAMS_UNREAD)} asked off)" in infos[0], infos[0]
    for msg_id, name in STREAMS_UNREAD.items():
        assert (f"{msg_id} {name}: " in infos[0]) == (msg_id in left), infos[0]
    if rate_result != 0:
        assert "30 ATTITUDE: not asked: stream 31" in infos[0], infos[0]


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


def _expected_default_us(preset: str, name: str) -> int:
    """MESSAGE_INTERVAL of a stream the autopilot kept at its boot rate (-1: off)."""
    hz = TELEMETRY_PRESETS[preset].get(name, 0.0)
    return round(1e6 / hz) if hz > 0 else -1


async def _connected_with_every_answer(url: str, sysid: int, flavour: str) -> AutopilotLink:
    """A link connected to the autopilot, once every interval request of its discovery has its
    answer (all in flight at once: MAVSDK queues them); closed again if that fails."""
    link = AutopilotLink(url, sysid, flavour)
    try:
        assert await link.connect(timeout_s=20.0), "no autopilot found"
        await async_wait_until(
            lambda: len(link.stream_results) == len(STREAM_RATES_HZ),
            ANSWER_DEADLINE_S,
            0.02,
            "an answer to every interval request of the discovery",
        )
    except BaseException:
        await link.close()
        raise
    return link


@pytest.mark.fullstack
@pytest.mark.parametrize(
    ("flavour", "preset"),
    [("px4", "default"), ("px4", "px4-onboard"), ("ardupilot", "default")],
    ids=["px4", "px4-onboard", "ardupilot"],
)
@pytest.mark.parametrize("refusing", [False, True], ids=["honoured", "refused"])
def test_link_sets_the_stream_intervals_it_asks_for(tmp_path, flavour, preset, refusing, caplog):
    veh = {"flavour": flavour, "start_enu_m": [1.0, 0.0, 0.0], "telemetry_preset": preset}
    with Stack(str(tmp_path / "streams"), [veh]) as stack:
        stack.start(daemons=False)
        sysid = stack.sysids[0]
        if refusing:
            _refuse_intervals(stack, sysid)
        url = f"udpin://127.0.0.1:{stack.mav_ports[0]}"
        client = Client(stack.mav_local[0], sysid)
        caplog.set_level(logging.INFO, logger="flightd.autopilot")

        async def run():
            link = await _connected_with_every_answer(url, sysid, flavour)
            try:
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
                    want = _expected_default_us(preset, name)
                    assert got == want, f"{name}: {got} us, the autopilot's own rate ({want}) kept"
                else:
                    assert results[msg_id] == "accepted", results
                    assert got == interval_us(hz), f"{name}: {got} us, asked for {interval_us(hz)}"
                    if hz is None:
                        assert counts.get(name, 0) == 0, f"{name} still streams: {counts}"
                    else:
                        # well within the requested rate (loopback, nothing lost)
                        assert 0.5 * hz * WATCH_S <= counts.get(name, 0) <= 1.5 * hz * WATCH_S + 1, counts
            streamed = {n for n in counts if n in STREAM_IDS}
            if not refusing:
                # the simulator sends only what the daemon asked for, and what it leaves alone
                assert streamed <= READ | UNTOUCHED, counts
            warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
            refused = [w for w in warnings if "autopilot stream" in w]
            summaries = [r.getMessage() for r in caplog.records if SUMMARY in r.getMessage()]
            if refusing:
                n_rates = sum(hz is not None for hz in STREAM_RATES_HZ.values())
                assert len(refused) == n_rates, warnings
                assert all("own rate" in w and "refused (MAV_RESULT 2)" in w for w in refused), refused
                # the off requests: one info line, the Euler attitude listed as not asked
                assert len(summaries) == 1, summaries
                assert f"({len(STREAMS_UNREAD)} of {len(STREAMS_UNREAD)} asked off)" in summaries[0], (
                    summaries
                )
                assert "30 ATTITUDE: not asked: stream 31" in summaries[0], summaries
                # the Euler attitude stays while its replacement is refused
                assert counts.get("ATTITUDE", 0) > 0, counts
                if preset == "px4-onboard":
                    # PX4's whole set still comes (the position target only exists when flying)
                    want = {n for n, hz in PX4_ONBOARD_TELEMETRY_HZ.items() if hz >= 1.0}
                    assert want - {"POSITION_TARGET_LOCAL_NED"} <= streamed, counts
            else:
                assert not refused, refused
                assert not summaries, summaries
        finally:
            client.close()


@pytest.mark.fullstack
def test_many_interval_requests_in_flight_at_once_are_all_answered(tmp_path):
    """MAVSDK's command queue: every stream of the simulator's px4-onboard set asked for at once
    at 5 Hz (nineteen SET_MESSAGE_INTERVAL in flight, sent without waiting), each answered
    and applied."""
    veh = {"flavour": "px4", "start_enu_m": [1.0, 0.0, 0.0], "telemetry_preset": "px4-onboard"}
    rates = {STREAM_IDS[n]: 5.0 for n in PX4_ONBOARD_TELEMETRY_HZ if n != "HEARTBEAT"}
    with Stack(str(tmp_path / "many"), [veh]) as stack:
        stack.start(daemons=False)
        sysid = stack.sysids[0]
        client = Client(stack.mav_local[0], sysid)

        async def run():
            link = await _connected_with_every_answer(f"udpin://127.0.0.1:{stack.mav_ports[0]}", sysid, "px4")
            try:
                link.stream_results.clear()
                link.set_stream_rates(rates)
                await async_wait_until(
                    lambda: len(link.stream_results) == len(rates),
                    ANSWER_DEADLINE_S,
                    0.02,
                    "an answer to every one of the requests in flight",
                )
                return dict(link.stream_results)
            finally:
                await link.close()

        try:
            results = asyncio.run(run())
            assert results == {m: "accepted" for m in rates}, results
            for msg_id in rates:
                assert client.interval_us(msg_id) == 200_000, mav.mavlink_map[msg_id].msgname
        finally:
            client.close()


@pytest.mark.fullstack
def test_a_daemon_on_an_autopilot_that_refuses_the_rates_flies_and_warns(tmp_path):
    """PX4's whole onboard set, every interval request denied: the daemon flies, warns once per
    rate it needs and lists the streams it asked off in one info line."""
    veh = {"flavour": "px4", "start_enu_m": [1.5, 0.0, 0.0], "telemetry_preset": "px4-onboard"}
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
        lines = log_text.splitlines()
        refused = [
            ln for ln in lines if "WARNING" in ln and "autopilot stream" in ln and "MAV_RESULT 2" in ln
        ]
        n_rates = sum(hz is not None for hz in STREAM_RATES_HZ.values())
        assert len(refused) == n_rates, log_text[-3000:]
        summaries = [ln for ln in lines if SUMMARY in ln]
        assert len(summaries) == 1 and "INFO" in summaries[0], log_text[-3000:]
        assert "30 ATTITUDE: not asked: stream 31" in summaries[0], summaries
        # the rates and the offs sent (the Euler attitude waits for its refused replacement)
        asked = len(STREAM_RATES_HZ) - len(ap.STREAM_REPLACED_BY)
        assert stack.sim_vehicle(sysid)["counters"]["commands_denied"] >= asked
