"""The flight log's queue against :meth:`FlightLog.close` on another thread (a rotation closes
the old file in the event loop's executor while the control thread still logs to it): a
record the log accepts is written, one it refuses is not, never accepted and then lost. The
closing side runs from a hook at the exact instant (no sleeps)."""

from __future__ import annotations

import time

import pytest

from flightd.io.flightlog import FlightLog, read_messages
from flightd.vehicle.control_step import Setpoint
from flightd.vehicle.outputs import encode_setpoint


class _ClosedMidCall(FlightLog):
    """A log closed (writer finished, file complete) between the caller's check that it is open
    and its append: the instant another thread's ``close()`` can take."""

    close_in_enqueue = False

    def _enqueue(self, topic, item):
        if self.close_in_enqueue:
            self.close_in_enqueue = False
            self.close()
        return super()._enqueue(topic, item)


@pytest.mark.parametrize("how", ["log", "log_values"])
def test_a_record_accepted_while_the_log_closes_is_written(tmp_path, how):
    path = tmp_path / "f.mcap"
    fl = _ClosedMidCall(path, compiled="python")
    assert fl.log("/events", time.time_ns(), {"event": "first"})
    fl.close_in_enqueue = True
    if how == "log":
        ok = fl.log("/events", time.time_ns(), {"event": "late"})
    else:
        z = (0.0, 0.0, 0.0)
        sp = Setpoint(1.0, 2.0, 3.0, 0.5, z, z, 0.0, z)
        ok = fl.log_values("/setpoint", time.time_ns(), encode_setpoint, (sp, "track"))
    assert fl._closed and not fl._thread.is_alive()
    records = list(read_messages(path))
    late = [r for t, _, r in records if t == "/setpoint" or r.get("event") == "late"]
    # accepted: in the file; refused: not there (a closed log refuses without counting a drop)
    assert ok == (len(late) == 1), (ok, records)
    assert fl.counters()["written"] == len(records), (fl.counters(), records)
