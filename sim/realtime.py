"""A fixed-rate real-time loop that does not drift from wall time.

Tick k is due at ``start + k * dt`` on the monotonic clock (absolute deadlines: sleep errors
never accumulate). A late loop catches up by stepping back-to-back; if it falls more than
``max_lag_s`` behind it logs, skips the missed ticks (the simulation clock then runs behind the
wall clock by the skipped time, counted in ``skipped_steps``) and carries on instead of
spiralling. While waiting for the next deadline it waits on the given file descriptors with
``select`` so MAVLink input is handled as soon as it arrives.

Ticks run in groups of up to ``steps_per_wake`` after the last one's deadline, so a tick inside a
group runs up to ``(steps_per_wake - 1) * dt`` late. ``on_time(i)`` (optional) says whether the
i-th tick from now emits something that must leave at its own deadline (a mocap frame): such a
tick runs alone, woken at its own deadline, so the mocap stream keeps the physics clock's phase
instead of arriving on the wake-up grid (a 100 Hz stream on a 4 ms grid would jitter by ±2 ms)
or after the compute of the ticks grouped with it.
"""

from __future__ import annotations

import logging
import select
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

log = logging.getLogger(__name__)

#: when continuously behind, still poll I/O every this many back-to-back steps
_IO_EVERY_STEPS = 8


class RealtimeLoop:
    """Run ``step()`` every ``dt_s`` seconds of wall time; ``on_io()`` when ``fds`` are readable.

    Counters (:meth:`stats`): steps run, skipped steps, lag events, late ticks (run after their
    deadline by more than one period), the worst lag seen, and the drift: wall time elapsed minus
    the time of the ticks accounted for (run + skipped), which stays within one period plus the
    scheduler's wake-up latency. With ``on_time``: p50 and p99 of how late the on-time ticks ran
    (``on_time_lag_*_ms``), the simulator's share of a mocap sample's delay.
    """

    def __init__(
        self,
        step: Callable[[], None],
        dt_s: float,
        *,
        max_lag_s: float = 0.25,
        fds: Sequence = (),
        on_io: Callable[[], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        steps_per_wake: int = 1,
        on_time: Callable[[int], bool] | None = None,
    ):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        if not 1 <= int(steps_per_wake) <= 16:
            raise ValueError(f"steps_per_wake must be in 1..16, got {steps_per_wake}")
        #: ticks run back to back per wake-up: a warm second tick costs about half a cold one
        self.steps_per_wake = int(steps_per_wake)
        self.on_time = on_time
        #: how late (s) the recent on-time ticks ran after their deadline
        self.on_time_lags_s: deque[float] = deque(maxlen=5000)
        self.step = step
        self.dt_s = float(dt_s)
        self.max_lag_s = float(max_lag_s)
        self.fds = list(fds)
        self.on_io = on_io
        self.clock = clock
        self.start_s: float | None = None
        self.k = 0
        self.steps = 0
        self.skipped_steps = 0
        self.lag_events = 0
        self.late_ticks = 0
        self.max_lag_seen_s = 0.0
        self.lag_s = 0.0

    def stats(self) -> dict:
        now = self.clock()
        drift = 0.0 if self.start_s is None else (now - self.start_s) - self.k * self.dt_s
        return {
            "steps": self.steps,
            "skipped_steps": self.skipped_steps,
            "lag_events": self.lag_events,
            "late_ticks": self.late_ticks,
            "max_lag_ms": round(self.max_lag_seen_s * 1e3, 3),
            "lag_ms": round(self.lag_s * 1e3, 3),
            "drift_ms": round(drift * 1e3, 3),
            "sim_time_s": round(self.steps * self.dt_s, 6),
            "wall_elapsed_s": 0.0 if self.start_s is None else round(now - self.start_s, 6),
            **self._on_time_stats(),
        }

    def _on_time_stats(self) -> dict:
        lags = sorted(self.on_time_lags_s)
        if not lags:
            return {}
        return {
            "on_time_lag_p50_ms": round(1e3 * lags[len(lags) // 2], 3),
            "on_time_lag_p99_ms": round(1e3 * lags[min(len(lags) - 1, int(0.99 * len(lags)))], 3),
        }

    def _wait(self, timeout_s: float) -> None:
        if self.fds:
            try:
                ready, _, _ = select.select(self.fds, [], [], timeout_s)
            except (OSError, ValueError):
                # a closed descriptor: fall back to sleeping so the loop still keeps time
                time.sleep(timeout_s)
                return
            if ready and self.on_io is not None:
                self.on_io()
        else:
            time.sleep(timeout_s)

    def _group_size(self) -> int:
        n = self.steps_per_wake
        if self.on_time is not None:
            # An on-time tick runs alone at its own deadline: as the last of a group it would
            # start only after its partners' compute, and that lateness would be the mocap
            # stream's jitter (benchmarks/RESULTS.md).
            if self.on_time(0):
                return 1
            for i in range(1, n):
                if self.on_time(i):
                    return i
        return n

    def run(self, stop: threading.Event, max_steps: int | None = None) -> None:
        """Run until ``stop`` is set (or ``max_steps`` steps ran)."""
        dt = self.dt_s
        if self.start_s is None:
            self.start_s = self.clock()
        burst = 0
        while not stop.is_set():
            if max_steps is not None and self.steps >= max_steps:
                return
            now = self.clock()
            due = self.start_s + self.k * dt
            if now < due:
                burst = 0
                # sleep until the last tick of the next group is due, then run the group
                self._wait(due + (self._group_size() - 1) * dt - now)
                if self.clock() < due:
                    continue
                now = self.clock()
            lag = now - due
            self.lag_s = lag
            if lag > self.max_lag_seen_s:
                self.max_lag_seen_s = lag
            if lag > self.max_lag_s:
                skip = int(lag / dt)
                self.k += skip
                self.skipped_steps += skip
                self.lag_events += 1
                log.warning(
                    "real-time loop %.0f ms behind: skipping %d ticks (%.3f s)", lag * 1e3, skip, skip * dt
                )
                continue
            if lag > self.steps_per_wake * dt:
                self.late_ticks += 1
                burst += 1
                if burst % _IO_EVERY_STEPS == 0 and self.on_io is not None:
                    self.on_io()
            if self.on_time is not None and self.on_time(0):
                self.on_time_lags_s.append(lag)
            self.step()
            self.steps += 1
            self.k += 1
