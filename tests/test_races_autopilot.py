"""AutopilotLink's answers on MAVSDK's threads against close() on the event loop: an interval
request's acknowledgement that arrives after the link was closed must not send the stream it
was holding back (that send would go through a plugin ``close()`` destroys, or is
destroying). The answer is delivered by the test at that instant (no sleeps)."""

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
