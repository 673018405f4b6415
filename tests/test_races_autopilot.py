"""AutopilotLink's callbacks on MAVSDK's threads against its readers and close() on the event
loop, each delivered by the test at the instant it matters (no sleeps):

- an interval request's acknowledgement that arrives after the link was closed must not send
  the stream it was holding back (that send would go through a plugin ``close()`` destroys, or
  is destroying);
- a HEARTBEAT landing while the supervisor samples the telemetry: armed and the mode it reads
  come from the same heartbeat."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

from flightd.io import autopilot as ap
from flightd.io.autopilot import STREAM_RATES_HZ, AutopilotLink


class _AnsweredLater(AutopilotLink):
    """A link whose interval requests are recorded, each answered when the test says."""

    def __init__(self):
        super().__init__("udpin://127.0.0.1:14540", 1)
        self.sent: list[int] = []

    def _send_interval(self, msg_id, hz):
        self.sent.append(msg_id)

    def answer(self, msg_id, mav_result=ap.MAV_RESULT_ACCEPTED):
        ack = SimpleNamespace(fields_json=f'{{"result": {mav_result}}}')
        self._on_interval_ack(SimpleNamespace(name="SUCCESS"), ack, (msg_id, STREAM_RATES_HZ[msg_id]))


def test_an_answer_after_close_sends_nothing():
    link = _AnsweredLater()
    link.set_stream_rates(STREAM_RATES_HZ)
    assert ap.MSG_ID_ATTITUDE not in link.sent
    asyncio.run(link.close())
    sent_before = list(link.sent)
    link.answer(ap.MSG_ID_ATTITUDE_QUATERNION)  # accepted, on MAVSDK's thread, after close()
    assert link.sent == sent_before, link.sent
    assert not link._pending_rates
    assert link.stream_results[ap.MSG_ID_ATTITUDE].startswith("not asked"), link.stream_results


def test_an_answer_before_close_still_sends_the_stream_it_held_back():
    link = _AnsweredLater()
    link.set_stream_rates(STREAM_RATES_HZ)
    link.answer(ap.MSG_ID_ATTITUDE_QUATERNION)
    assert link.sent.count(ap.MSG_ID_ATTITUDE) == 1, link.sent


class _HeartbeatMidRead(ap.Telemetry):
    """Telemetry whose first read of a heartbeat value, once ``on_read`` is set, first lets
    MAVSDK's thread deliver the next HEARTBEAT (``on_read``): what a reader on the event loop
    sees when a heartbeat lands while it samples."""

    on_read = None

    def __getattribute__(self, name):
        if name in ("heartbeat", "armed", "custom_mode", "flight_mode", "heartbeat_s"):
            hook = object.__getattribute__(self, "on_read")
            if hook is not None:
                value = object.__getattribute__(self, name)
                self.on_read = None
                hook()
                return value
        return object.__getattribute__(self, name)


def _heartbeat(link, armed: bool, custom_mode: int) -> None:
    base_mode = ap.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    fields = f'{{"custom_mode": {custom_mode}, "base_mode": {base_mode}}}'
    link._on_heartbeat(SimpleNamespace(system_id=1, component_id=1, fields_json=fields))


def test_the_supervisor_reads_armed_and_the_mode_of_one_heartbeat():
    """A heartbeat (armed, offboard) landing while the supervisor samples the telemetry of the
    one before (disarmed, hold): the sample is the one or the other, never disarmed in
    offboard."""
    from flightd.vehicle.daemon import _SupervisorPort

    hold = ap.PX4_MAIN_AUTO << 16 | ap.PX4_SUB_LOITER << 24
    offboard = ap.PX4_MAIN_OFFBOARD << 16
    link = AutopilotLink("udpin://127.0.0.1:14540", 1)
    link.telemetry = tel = _HeartbeatMidRead()
    _heartbeat(link, False, hold)
    first_s = tel.heartbeat_s
    port = _SupervisorPort(SimpleNamespace(link=link, cfg=SimpleNamespace(autopilot="px4")))
    tel.on_read = lambda: _heartbeat(link, True, offboard)
    got = port.telemetry()
    assert tel.armed and tel.offboard("px4"), "the second heartbeat was delivered"
    pair = (got.armed, got.offboard_mode, got.flight_mode)
    assert pair in {(False, False, ap.mode_name("px4", hold)), (True, True, "OFFBOARD")}, pair
    assert got.heartbeat_s == (tel.heartbeat_s if got.armed else first_s), (got, first_s)
