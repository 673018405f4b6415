"""MocapLockedSchedule.after_tick and next_tick against their reference forms, bit for bit.

``after_tick`` writes the phase error and the adaptive hold's step out for speed; the reference
below is the form it replaced (``phase_error_s`` and ``_adapt_hold`` as methods). Both take the
same random arrival streams (tight, spread, late, missing, NaN, at another rate, with stalls),
with the hold fixed and adaptive, and after every tick every attribute of the two must be the
same, floats by their bits. ``next_tick`` must be ``window()``, ``earliest_s()`` and
``sleep_first`` of the same state. The adaptive hold's errors, kept in a ring, must hold the
reference's deque's values. The same for ``Gate.heartbeat`` against
``LoopWatchdog.beat``.
"""

from __future__ import annotations

import heapq
import math
import random
import struct
import threading
from collections import deque

import pytest

from flightd.vehicle import schedule as sm
from flightd.vehicle.gate import Gate
from flightd.vehicle.safety import LoopWatchdog
from tests.helpers import offline_vehicle_config

P = 0.01


class ReferenceSchedule(sm.MocapLockedSchedule):
    """The schedule as it was before ``after_tick`` was written out and its errors' quantile
    was read from a ring."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self._adapt_errors is not None:
            self._adapt_errors = deque(maxlen=sm.ADAPT_HISTORY)

    def _adapt_hold(self, err_s: float) -> None:
        errs = self._adapt_errors
        errs.append(err_s)
        self._adapt_countdown -= 1
        if self._adapt_countdown <= 0:
            self._adapt_countdown = sm.ADAPT_EVERY
            n = len(errs)
            if n >= sm.ADAPT_MIN:
                k = max(1, math.ceil((1.0 - sm.ADAPT_QUANTILE) * n))
                q = heapq.nlargest(k, errs)[-1]
                self.hold_target_s = max(-self.window_s, min(self.hold_max_s, q - self.jitter_budget_s))
        d = self.hold_target_s - self.hold_s
        if d:
            slew = self.hold_slew_s
            self.hold_s += slew if d > slew else -slew if d < -slew else d

    def after_tick(self, t_tick_s, arrival_s):
        if self.due_s is None:
            raise RuntimeError("after_tick() before start()")
        correction = 0.0
        in_window = False
        err = None
        if arrival_s is not None and math.isfinite(arrival_s):
            in_window = abs(arrival_s - self.due_s) <= self.window_s
            err = self.phase_error_s(arrival_s)
            self.errors_s.append(err)
            prev, self._last_error_s = self._last_error_s, err
            steady = prev is not None and abs(err - prev) <= 0.5 * self.window_s
            if in_window or steady:
                correction = max(-self.max_correction_s, min(self.max_correction_s, self.gain * err))
        else:
            self._last_error_s = None
        if in_window:
            self.hits += 1
            h, before = self._before_hold, arrival_s < self.due_s + self.hold_s
            if len(h) == h.maxlen:
                self._before_hold_n -= h[0]
            h.append(before)
            self._before_hold_n += before
        else:
            self.misses += 1
        self._history.append(in_window)
        if self._adapt_errors is not None:
            self._adapt_hold(err if in_window else self.window_s)
        self.due_s += self.period_s + correction
        late = t_tick_s - (self.due_s + self.window_s)
        if late > 0:
            n = math.ceil(late / self.period_s)
            self.due_s += n * self.period_s
            self.skipped_periods += n


def _norm(v):
    if hasattr(v, "values") and callable(v.values) and not isinstance(v, dict):  # a ring
        v = v.values().tolist()
    if isinstance(v, float):
        return ("f", struct.pack("<d", v))
    if isinstance(v, (list, tuple)) or v.__class__.__name__ == "deque":
        return [_norm(x) for x in v]
    return v


def state(s) -> dict:
    return {k: _norm(v) for k, v in vars(s).items()}


def arrival(rng: random.Random, kind: str, due: float, i: int):
    if kind == "other_rate":  # 120 Hz against a 100 Hz loop: the newest sample slides
        return due - (i * 0.00166) % 0.0083
    r = rng.random()
    if r < 0.03:
        return None
    if r < 0.035:
        return math.nan
    if r < 0.04:
        return due + rng.uniform(-0.5, 0.5) * P  # anywhere in the period
    sd = {"tight": 5e-5, "spread": 6e-4, "late": 2e-4}[kind]
    return due + (0.0012 if kind == "late" else 0.0) + rng.gauss(0.0, sd)


HOLDS = [(0.001, 0.0003), (0.0005, 0.0), (-0.0015, 0.0), (0.0015, 0.001)]


@pytest.mark.parametrize("kind", ["tight", "spread", "late", "other_rate"])
@pytest.mark.parametrize("hold_s, budget_s", HOLDS)
@pytest.mark.parametrize("seed", [1, 2])
def test_after_tick_is_the_reference(kind, hold_s, budget_s, seed):
    rng = random.Random(seed)
    a = sm.MocapLockedSchedule(P, 0.0015, hold_s=hold_s, jitter_budget_s=budget_s)
    b = ReferenceSchedule(P, 0.0015, hold_s=hold_s, jitter_budget_s=budget_s)
    a.start(10.0, 9.9973)
    b.start(10.0, 9.9973)
    assert state(a) == state(b)
    for i in range(1500):
        assert a.next_tick() == (*b.window(), b.earliest_s(), b.sleep_first)
        arr = arrival(rng, kind, a.due_s, i)
        t = a.earliest_s() if arr is None or not math.isfinite(arr) else max(a.earliest_s(), arr)
        if rng.random() < 0.004:
            t += rng.uniform(0.0, 0.06)  # a stall inside the tick
        a.after_tick(t, arr)
        b.after_tick(t, arr)
        assert state(a) == state(b), i
    assert a.hits > 0 or kind == "other_rate"


def test_before_start_both_refuse():
    for cls in (sm.MocapLockedSchedule, ReferenceSchedule):
        s = cls(P)
        with pytest.raises(RuntimeError):
            s.after_tick(0.0, None)
        with pytest.raises(RuntimeError):
            s.next_tick()


def test_heartbeat_is_the_watchdogs_beat(tmp_path):
    cfg = offline_vehicle_config(tmp_path / "v.yaml", {"log": {"flight_log": False}})
    trips: list[str] = []
    g = Gate(
        cfg,
        link=None,
        link_up=threading.Event(),
        stop_event=threading.Event(),
        on_trip=trips.append,
        log_event=lambda r: None,
    )
    ref = LoopWatchdog(cfg.safety.loop_budget_s)
    g.start()
    rng = random.Random(5)
    t = 100.0
    for i in range(400):
        t += rng.choice([0.01, 0.0101, 0.0099, g._budget_s, 0.0, -0.001]) + (0.15 if i == 200 else 0.0)
        g.heartbeat(t)
        ref.beat(t)
        assert (g.watchdog.last_beat_s, g.watchdog.max_gap_s) == (ref.last_beat_s, ref.max_gap_s), i
    budget = g._budget_s
    assert ref.max_gap_s > budget and len(trips) == 1 and trips[0].startswith("control loop stalled")
