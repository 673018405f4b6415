"""The control thread's wait for its mocap sample, on a real thread with the real slot: with
the phase-locked schedule, no tick fires before the hold, whichever order (sleep first, wait
first) the schedule picked, and ticks take the samples that arrive in their window.

A feeder thread plays Zenoh's receiving thread: it stores a sample a little after or a little
before each tick's hold. No timing is asserted beyond the order of two monotonic instants
(a tick never before its earliest firing), which no load on the machine can change."""

from __future__ import annotations

import threading
import time

from flightd.vehicle.control_loop import ControlLoop
from flightd.vehicle.gate import Gate
from tests.helpers import offline_control_loop, offline_vehicle_config

from .test_mocap_slot import FakeSample, pose_bytes


class RecordingLoop(ControlLoop):
    """Records, per tick, when it fired, its schedule's earliest firing and the order used."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.ticks: list[tuple[float, float, bool]] = []

    def _tick(self, now: float) -> None:
        s = self.schedule
        self.ticks.append((now, s.earliest_s(), s.sleep_first))
        super()._tick(now)


def test_no_tick_fires_before_the_hold_in_either_order(tmp_path):
    cfg = offline_vehicle_config(
        tmp_path / "v.yaml",
        {
            "log": {"flight_log": False},
            "control": {"trigger": "mocap", "mocap_window_ms": 2.0, "mocap_hold_ms": 0.0},
        },
    )
    stop = threading.Event()
    gate = Gate(
        cfg,
        link=None,
        link_up=threading.Event(),
        stop_event=stop,
        on_trip=lambda r: None,
        log_event=lambda r: None,
    )
    died: list[str] = []
    cl, own, _target = offline_control_loop(cfg, gate, stop, on_death=died.append, loop_cls=RecordingLoop)

    def feed():
        # Most samples just after the hold (the schedule learns to wait first), every fifth
        # just before it (that one wakes the wait early: the tick must still wait for the hold).
        n = 0
        while not stop.is_set():
            s = cl.schedule
            if s is None or s.due_s is None:
                time.sleep(0.001)
                continue
            due = s.due_s
            at = due + s.hold_s + (-0.0008 if n % 5 == 4 else 0.0008)
            dt = at - time.monotonic()
            if dt > 0:
                time.sleep(dt)
            n += 1
            own.slot.on_sample(FakeSample(pose_bytes(100.0 + 0.01 * n, 0.0)))
            while not stop.is_set() and cl.schedule.due_s == due:  # one sample per tick
                time.sleep(0.0005)

    control = threading.Thread(target=cl.run, daemon=True)
    feeder = threading.Thread(target=feed, daemon=True)
    control.start()
    feeder.start()
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            late = cl.ticks[60:]
            if len(late) >= 100 and sum(1 for _, _, first in late if not first) >= 50:
                break
            time.sleep(0.05)
    finally:
        stop.set()
        control.join(10.0)
        feeder.join(10.0)
    assert not died and not control.is_alive()
    assert all(t >= earliest for t, earliest, _ in cl.ticks), [(t - e) for t, e, _ in cl.ticks if t < e]
    # both orders ran, and the ticks found their samples
    assert any(first for _, _, first in cl.ticks) and sum(1 for _, _, f in cl.ticks[60:] if not f) >= 50
    assert cl.schedule.hits >= 50
