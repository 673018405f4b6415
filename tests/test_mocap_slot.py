"""The own-mocap slot between Zenoh's receiving thread and the control thread
(:class:`flightd.vehicle.inputs.LatestSlot`): keep, take, and the wake-up that never misses a
sample, whichever order the two threads meet in. Threads are real; the interleavings that a
scheduler rarely produces are forced by running the callback at the exact point."""

from __future__ import annotations

import threading
import time

from flightd.io.cdr import Pose, encode_pose_stamped
from flightd.vehicle.inputs import DropCounter, LatestSlot, MocapInput

from .helpers import wait_until


class Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class FakeSample:
    """Only what the slot reads of a ``zenoh.Sample``: ``.payload.to_bytes()``."""

    def __init__(self, data: bytes):
        self.payload = Payload(data)


def pose_bytes(stamp_s: float, x_m: float) -> bytes:
    return encode_pose_stamped(Pose(stamp_s, "world", (x_m, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0)))


def on_other_thread(fn) -> None:
    """Run ``fn`` to its end on another thread (as Zenoh's receiving thread would)."""
    t = threading.Thread(target=fn)
    t.start()
    t.join(10.0)
    assert not t.is_alive()


def settled(slot: LatestSlot) -> bool:
    """No waiter left behind and the wake lock held: the next wait starts clean."""
    return not slot._waiters and slot._wake.locked()


def test_take_gives_the_newest_sample_once_and_counts_the_overwritten():
    slot = LatestSlot()
    assert slot.take() is None
    a, b = FakeSample(b"a"), FakeSample(b"b")
    slot.on_sample(a)
    slot.on_sample(b)
    sample, t = slot.take()
    assert sample is b and t == slot.newest_arrival_s
    assert slot.take() is None
    assert (slot.received, slot.overwritten) == (2, 1)
    assert len(slot.intervals_s) == 1
    assert LatestSlot(intervals=False).intervals_s is None


def test_a_sample_already_in_returns_at_once():
    slot = LatestSlot()
    slot.on_sample(FakeSample(b"x"))
    assert slot.wait_arrival(slot.newest_arrival_s, time.monotonic() + 30.0)
    assert settled(slot)


def test_no_sample_waits_until_the_deadline_and_says_so():
    slot = LatestSlot()
    deadline = time.monotonic() + 0.02
    assert not slot.wait_arrival(time.monotonic(), deadline)
    assert time.monotonic() >= deadline
    assert settled(slot)


def test_a_sample_from_another_thread_wakes_the_wait():
    slot = LatestSlot()
    open_s = time.monotonic()
    waiter_in = threading.Event()
    result: list[bool] = []

    def control():
        waiter_in.set()
        result.append(slot.wait_arrival(open_s, time.monotonic() + 30.0))

    t = threading.Thread(target=control)
    t.start()
    waiter_in.wait(10.0)
    wait_until(lambda: slot._waiters, 10.0, message="the control thread waiting")
    slot.on_sample(FakeSample(b"x"))
    t.join(10.0)
    assert result == [True] and settled(slot)


class ArmHook(list):
    """The waiter list, with the callback run to its end right after the wait arms: the sample
    lands between the arm and the look."""

    def __init__(self, slot: LatestSlot):
        super().__init__()
        self.slot = slot
        self.fired = False

    def append(self, item) -> None:
        super().append(item)
        if not self.fired:
            self.fired = True
            on_other_thread(lambda: self.slot.on_sample(FakeSample(b"x")))


def test_a_sample_landing_between_the_arm_and_the_look_is_not_missed():
    slot = LatestSlot()
    slot._waiters = ArmHook(slot)
    t0 = time.monotonic()
    # a long deadline: a missed sample would hold the wait there and return False
    assert slot.wait_arrival(t0, t0 + 30.0)
    assert slot._waiters.fired and settled(slot)
    # the release that sample made was consumed: the next wait is not woken by it
    assert not slot.wait_arrival(slot.newest_arrival_s + 1.0, time.monotonic() + 0.02)
    assert settled(slot)


class DisarmHook(list):
    """The waiter list, with the callback run to its end just before the timed-out wait takes
    its waiter back: the callback has taken it and released the lock."""

    def __init__(self, slot: LatestSlot):
        super().__init__()
        self.slot = slot
        self.fired = False

    def remove(self, item) -> None:
        if not self.fired:
            self.fired = True
            on_other_thread(lambda: self.slot.on_sample(FakeSample(b"late")))
        super().remove(item)


def test_a_sample_racing_the_timeout_leaves_the_lock_held_for_the_next_wait():
    slot = LatestSlot()
    slot._waiters = DisarmHook(slot)
    t0 = time.monotonic()
    # the sample lands as the wait times out: it is in, and the wait says so
    assert slot.wait_arrival(t0, t0 + 0.01)
    assert slot._waiters.fired and settled(slot)
    assert slot.take()[0].payload.to_bytes() == b"late"
    assert not slot.wait_arrival(slot.newest_arrival_s + 1.0, time.monotonic() + 0.02)
    assert settled(slot)


def test_a_sample_before_the_window_opens_does_not_end_the_wait():
    slot = LatestSlot()
    open_s = time.monotonic() + 1.0
    result: list[bool] = []

    def control():
        result.append(slot.wait_arrival(open_s, open_s + 30.0))

    t = threading.Thread(target=control)
    t.start()
    wait_until(lambda: slot._waiters, 10.0, message="the control thread waiting")
    slot.on_sample(FakeSample(b"early"))  # before open_s: wakes the wait, which waits on
    assert slot.newest_arrival_s < open_s
    wait_until(lambda: time.monotonic() > open_s and slot._waiters, 10.0, message="waiting again")
    assert not result
    slot.on_sample(FakeSample(b"in"))
    t.join(10.0)
    assert result == [True] and settled(slot)
    assert slot.take()[0].payload.to_bytes() == b"in"


def test_mocap_input_decodes_where_it_is_taken_and_counts_a_bad_payload():
    drops = DropCounter(1)
    inp = MocapInput("mocap/uav1/pose", drops)
    inp.slot.on_sample(FakeSample(pose_bytes(12.5, 0.25)))
    stamp_s, p, q, recv_s = inp.take()
    assert stamp_s == 12.5 and p == (0.25, 0.0, 1.0) and q == (1.0, 0.0, 0.0, 0.0)
    assert recv_s == inp.slot.newest_arrival_s
    inp.slot.on_sample(FakeSample(b"\x00\x01garbage"))
    assert inp.take() is None
    inp.slot.on_sample(object())  # no payload at all
    assert inp.take() is None
    assert drops.snapshot() == {"mocap/uav1/pose": 2, "mocap/uav1/pose:decode": 2}


def test_a_zenoh_sample_kept_past_its_callback_decodes_on_the_taker(zenoh_buses):
    """Real Zenoh, direct subscription: the slot keeps the binding's sample object, and the
    control thread reads its payload after the callback has long returned."""
    a, b = zenoh_buses(2)
    inp = MocapInput("m/uav1/pose", DropCounter(1))
    b.subscribe_direct("m/uav1/pose", inp.slot.on_sample)
    pub = a.publisher("m/uav1/pose")
    wait_until(lambda: pub.put(pose_bytes(1.0, 0.0)) and inp.slot.received, 10.0, message="route")
    for i in range(20):
        pub.put(pose_bytes(2.0 + i, float(i)))
    seen: list[tuple] = []

    def last_taken() -> bool:
        got = inp.take()
        if got is not None:
            seen.append(got)
        if seen and seen[-1][0] == 21.0:
            return True
        # the publisher drops under congestion (as the daemon's do): on a loaded machine the
        # last numbered sample may be lost, so it is sent again until one is taken
        pub.put(pose_bytes(21.0, 19.0))
        return False

    # warm-up samples may still come in after the numbered ones were sent: take until the last
    wait_until(last_taken, 30.0, message="the last numbered sample")
    rest = inp.take()  # at most a repeat of the last one, sent before it was taken
    assert rest is None or rest[0] == 21.0
    for stamp_s, p, q, _ in [*seen, *([rest] if rest else [])]:
        assert p == (stamp_s - 2.0 if stamp_s >= 2.0 else 0.0, 0.0, 1.0) and q == (1.0, 0.0, 0.0, 0.0)
    assert not inp._drops.snapshot()
