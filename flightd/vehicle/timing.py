"""Control-loop timing records and their summary.

Threads: the control thread appends to a :class:`Timing` (one deque append per record); the
event loop reads it through :func:`loop_summary` (the state publisher's ``/timing`` record and
the exit log line). Pure bookkeeping, no I/O.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

#: own-mocap arrival offsets kept for the delay spread (samples): 10 s at 100 Hz, short enough
#: that a drift between the mocap clock and ours moves it by little
MOCAP_OFFSET_WINDOW = 1000


class Timing:
    """Rolling control-loop timing (s): tick period, mocap-arrival-to-setpoint latency, data
    age, compute time, and the spread of the own mocap stream's arrival delay."""

    def __init__(self, n: int = 6000):
        self.periods_s: deque[float] = deque(maxlen=n)
        self.latencies_s: deque[float] = deque(maxlen=n)
        #: per setpoint sent: age of the newest own sample it was computed from (a tick without
        #: a new sample reuses the previous one, so this counts what the latency leaves out)
        self.data_age_s: deque[float] = deque(maxlen=n)
        self.compute_s: deque[float] = deque(maxlen=n)
        #: per own sample a tick took: arrival (our monotonic clock) minus its mocap stamp. The
        #: two clocks differ by an unknown offset, so only the spread is meaningful: how much
        #: later than the fastest recent sample each one arrived (the mocap host's jitter, the
        #: transport and this machine's scheduling).
        self.mocap_offsets_s: deque[float] = deque(maxlen=min(n, MOCAP_OFFSET_WINDOW))
        self.overruns = 0

    @staticmethod
    def _pcts(vals: np.ndarray, qs: tuple[float, ...]) -> list[float]:
        """Percentiles ``qs`` of ``vals`` in ms (NaN when empty)."""
        if not vals.size:
            return [math.nan] * len(qs)
        return (1e3 * np.percentile(vals, qs)).tolist()

    def summary(self, period_s: float) -> dict:
        """Percentiles in ms of everything recorded; ``period_s`` the nominal control period."""
        # Snapshots first (one C call each): the control thread appends while we read. Then
        # arrays, not Python loops: this runs on the event loop holding the GIL, which a mocap
        # sample arriving on Zenoh's thread then waits for.
        periods = np.array(tuple(self.periods_s), dtype=float)
        lats = np.array(tuple(self.latencies_s), dtype=float)
        ages = np.array(tuple(self.data_age_s), dtype=float)
        comp = np.array(tuple(self.compute_s), dtype=float)
        offsets = np.array(tuple(self.mocap_offsets_s), dtype=float)
        delay50, delay99 = self._pcts(offsets - offsets.min() if offsets.size else offsets, (50, 99))
        jit = np.abs(periods - period_s)
        jit50, jit99 = self._pcts(jit, (50, 99))
        lat50, lat99 = self._pcts(lats, (50, 99))
        age50, age99 = self._pcts(ages, (50, 99))
        return {
            "ticks": int(periods.size),
            "period_mean_ms": 1e3 * float(periods.mean()) if periods.size else math.nan,
            "jitter_p50_ms": jit50,
            "jitter_p99_ms": jit99,
            "jitter_max_ms": 1e3 * float(jit.max()) if jit.size else math.nan,
            "latency_p50_ms": lat50,
            "latency_p99_ms": lat99,
            "data_age_p50_ms": age50,
            "data_age_p99_ms": age99,
            "compute_p99_ms": self._pcts(comp, (99,))[0],
            "mocap_delay_p50_ms": delay50,
            "mocap_delay_p99_ms": delay99,
            "overruns": self.overruns,
        }


def loop_summary(timing: Timing, period_s: float, intervals_s, schedule=None) -> dict:
    """:meth:`Timing.summary`, plus how regular the own-mocap stream arrived (``intervals_s``:
    recent arrival intervals, s) and, with a phase-locked ``schedule``
    (:class:`~flightd.vehicle.schedule.MocapLockedSchedule`), the lock: window hits and misses
    and where the taken samples arrived relative to the expected arrival (ms)."""
    out = timing.summary(period_s)
    iv = tuple(intervals_s)
    if iv:
        med = float(np.median(iv))
        out["mocap_interval_median_ms"] = 1e3 * med
        out["mocap_interval_dev_p99_ms"] = 1e3 * float(np.percentile(np.abs(np.subtract(iv, med)), 99))
    if schedule is not None:
        out.update(mocap_locked=schedule.locked, window_hits=schedule.hits, window_misses=schedule.misses)
        errs = tuple(schedule.errors_s)
        if errs:
            p1, p50, p99 = np.percentile(errs, [1, 50, 99])
            out.update(phase_error_p1_ms=1e3 * p1, phase_error_p50_ms=1e3 * p50, phase_error_p99_ms=1e3 * p99)
    return out
