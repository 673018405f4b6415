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


class _RotatedMidCall(FlightLog):
    """A recorder's file whose next record, once ``armed``, first has the recorder rotate
    (the event loop's :meth:`FlightRecorder.rotate`) and this file closed (its executor's
    close): the instant after a caller on another thread took this file as the current one."""

    armed = False

    def _rotate_first(self):
        cls = type(self)
        if cls.armed:
            cls.armed = False
            cls.recorder.rotate()
            self.close()  # what rotate left to the executor, done before the caller goes on

    def log(self, *args):
        self._rotate_first()
        return super().log(*args)

    def log_values(self, *args):
        self._rotate_first()
        return super().log_values(*args)


@pytest.mark.parametrize("how", ["log", "log_record"])
def test_a_record_made_while_the_recorder_rotates_lands_in_the_new_file(tmp_path, how):
    """A record of the control or planner thread offered to the file a rotation just replaced
    goes to the new file, as the setpoints do (FlightRecorder.record_setpoint), not nowhere."""
    import asyncio

    from flightd.vehicle.outputs import FlightRecorder
    from tests.helpers import offline_vehicle_config

    cfg = offline_vehicle_config(tmp_path / "v.yaml", {"log": {"dir": str(tmp_path / "logs")}})
    rec = FlightRecorder(cfg, factory=_RotatedMidCall)
    _RotatedMidCall.recorder = rec

    async def main():
        rec.open()
        first = rec._log
        _RotatedMidCall.armed = True
        getattr(rec, how)("/events", {"event": "late"})
        assert rec._log is not first and first._closed
        rec.close({"ticks": 0})

    asyncio.run(main())
    paths = sorted((tmp_path / "logs").glob("*.mcap"))
    assert len(paths) == 2
    late = [p.name for p in paths for _, _, r in read_messages(p) if r.get("event") == "late"]
    assert len(late) == 1, late
