"""SampleQueue shared by several subscriptions: their callbacks run on Zenoh's receiving
threads, one per link, so two can append at once. Real Zenoh samples; the second thread's
callback is run by the test at the exact instant the first is counting (no sleeps)."""

from __future__ import annotations

import threading

from flightd.io.bus import SampleQueue
from tests.helpers import wait_until


class _SeesContention:
    """A lock that says (``settled``) when a second thread has to wait for it."""

    def __init__(self, settled: threading.Event):
        self._lock = threading.Lock()
        self._settled = settled

    def __enter__(self):
        if not self._lock.acquire(blocking=False):
            self._settled.set()
            self._lock.acquire()
        return self

    def __exit__(self, *exc):
        self._lock.release()


class _OtherThreadMidCount(SampleQueue):
    """A queue whose ``received``, read once ``other`` is set, first lets another Zenoh thread
    deliver ``other`` (to its end, or until it waits for the queue's lock)."""

    other = None

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._settled = settled = threading.Event()
        self._lock = _SeesContention(settled)  # the queue's lock, where it has one

    @property
    def received(self):
        value = self.__dict__.get("_received", 0)
        sample, self.other = self.other, None
        if sample is not None:
            settled = self._settled

            def deliver():
                try:
                    self._on_zenoh(sample)
                finally:
                    settled.set()

            self._rx = threading.Thread(target=deliver, name="rx-test")
            self._rx.start()
            assert settled.wait(30.0), "the second delivery neither ended nor waited"
        return value

    @received.setter
    def received(self, value):
        self.__dict__["_received"] = value


def test_two_zenoh_threads_delivering_at_once_are_both_counted(zenoh_buses):
    (bus,) = zenoh_buses(1)
    samples = []
    bus.subscribe_direct("races/q", samples.append)
    pub = bus.publisher("races/q")
    wait_until(lambda: pub.put(b"x") and len(samples) >= 2, 10.0, message="two real samples")
    q = _OtherThreadMidCount(lambda k, p, t: None, maxlen=8)
    q.other = samples[1]
    q._on_zenoh(samples[0])
    q._rx.join(30.0)
    assert not q._rx.is_alive()
    assert len(q._items) == 2
    assert q.received == 2
