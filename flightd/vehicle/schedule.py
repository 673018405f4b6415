"""When the control loop ticks: on a fixed timer, or phase-locked to the own-mocap stream.

Pure timing arithmetic on monotonic seconds, no threads and no clock of its own: the control
thread asks for the next wake-up window, waits in it (for a sample, or until it closes) and
reports what happened. Tests drive it with made-up arrival times.

Why phase-lock: with a free-running 100 Hz timer the newest mocap sample is, on average, half a
mocap period old when a tick takes it, and up to a whole period (10 ms at 100 Hz), which is
pure added delay in the position loop. Ticking on every sample instead removes the delay but
hands the stream's own jitter (network, the mocap host's load) to the loop period. The locked
schedule does both within bounds: ticks are due at the *expected* arrival of a sample; a tick
waits at most ``window_s`` past it and runs when the sample arrives, but not before ``hold_s``
past it, so the period deviates by at most about ``window_s - hold_s`` from nominal while a
sample waits at most ``window_s + hold_s``. The expected phase follows the arrivals through a
bounded first-order correction, so it tracks the stream's mean phase and a slow drift between
the two clocks, never a single late sample.

It locks when the mocap rate is the control rate or an integer multiple of it (100 or 200 Hz
mocap with a 100 Hz loop); at another ratio (120 Hz mocap, 100 Hz loop) the arrivals slide
through the window and the loop behaves like the timer, with at most ``window_s`` of extra
period deviation. :attr:`locked` says which case holds.

The hold can follow the arrivals (``jitter_budget_s > 0``): a fixed hold must be set for the
widest spread the stream may have, and when the arrivals are tight every tick then waits for it
after its sample is in. The adaptive hold is set from where recent samples arrived instead, so
that only the latest few per cent of them tick after it, later by at most ``jitter_budget_s``:

    target = clamp(q(errors) - jitter_budget_s, -window_s, hold_max_s)

``q`` is the 99.5 % quantile of the phase errors of the last :data:`ADAPT_HISTORY` ticks, a tick
without a sample in its window counting as one at the window's close, where it fires
(recomputed every :data:`ADAPT_EVERY` ticks with a partial selection, not a sort per tick) and
``hold_max_s`` the configured hold, which the hold never exceeds. Why that rule: a tick fires at
``max(hold, error)`` past the expected arrival, so two successive ticks differ by at most
``max(error) - hold``; with the hold at ``q - jitter_budget_s``, that is at most
``jitter_budget_s`` unless one of the two samples lies beyond ``q`` (about 1 % of the periods
for the 99.5 % quantile), so the arrivals add at most about ``jitter_budget_s`` to the period
deviation p99 (the wake-ups and the phase corrections add their share, as with a fixed hold),
while a sample waits for the hold only as long as that allows. The hold moves towards the target
by at most ``hold_slew_s`` per tick, so its own motion adds at most that much to one period,
and a burst of late samples or a stall moves it gradually; before :data:`ADAPT_MIN` ticks of
history it stays at the configured hold.

On a jittery link (Wi-Fi, a busy network, a loaded mocap host) the quantile grows and the hold
rises to the configured one within about a second (the slew), which is today's fixed-hold
behaviour; an arrival spread wider than the hold then moves the ticks as it does with the fixed
hold. It falls back once the spread has been tight for some seconds (the late samples leave the
history). A tick whose window closes without a sample (a sample lost or later than the window,
a stream at a rate the loop does not lock to) fires at the close, ``window_s - hold`` after its
earliest instant: such ticks enter the quantile at ``window_s``, so that once they are more than
about half a per cent of the ticks (enough to move the period deviation's p99) the hold rises to
the configured one, as for late samples, instead of leaving the misses a longer jump.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from flightd.timing import mocap_window_violations
from flightd.vehicle.timing import Ring

#: bound on one phase correction (s) unless given, and never more than the window
DEFAULT_MAX_CORRECTION_S = 0.00025
#: window ticks over which :attr:`MocapLockedSchedule.locked` is judged
_LOCK_HISTORY = 50
#: fraction of those ticks that must find their sample inside the window
_LOCK_FRACTION = 0.8
#: adaptive hold: ticks whose phase errors are kept for its quantile (a miss counts as the close)
ADAPT_HISTORY = 1000
#: adaptive hold: ticks of history needed before the hold leaves the configured value
ADAPT_MIN = 200
#: adaptive hold: ticks between two recomputations of the quantile
ADAPT_EVERY = 50
#: adaptive hold: the quantile of the phase errors the hold is set from (fraction)
ADAPT_QUANTILE = 0.995
#: adaptive hold: bound on its move per tick (s) unless given
DEFAULT_HOLD_SLEW_S = 1e-5


class MocapLockedSchedule:
    """Control ticks due at the expected arrival of an own-mocap sample.

    Parameters (seconds): ``period_s`` the control period; ``window_s`` how far before and
    after the expected arrival a sample still counts as this tick's sample (0 < window_s <=
    period_s / 4); ``hold_s`` the earliest a tick fires, relative to the expected arrival
    (-window_s <= hold_s <= window_s; default -window_s: on every arrival in the window);
    ``jitter_budget_s`` (0 <= jitter_budget_s <= window_s) how much period deviation the
    arrivals may add: above 0 the hold follows them (see the module docstring), never above
    ``hold_s``; 0 keeps the hold fixed at ``hold_s``; ``hold_slew_s`` the bound on the adaptive
    hold's move per tick (default 10 µs); ``gain`` the fraction of the phase error corrected
    per tick (0 < gain <= 1);
    ``max_correction_s`` the bound on one correction, so one late sample moves the schedule by
    little and the period by at most this much (default: 0.25 ms, or the window if smaller).

    Use: ``open_s, close_s = s.window()``; sleep until ``s.earliest_s()``; wait for a sample
    that arrives at or after ``open_s`` until ``close_s``; tick; then ``s.after_tick(t_tick_s,
    arrival_s)`` with the arrival time of the newest sample taken (or ``None``). The sleep and
    the wait may come in either order (:attr:`sleep_first` says which one costs fewer
    wake-ups); either way the tick fires at ``max(earliest, arrival)``, or at ``close_s``.
    """

    def __init__(
        self,
        period_s: float,
        window_s: float = 0.001,
        *,
        hold_s: float | None = None,
        jitter_budget_s: float = 0.0,
        hold_slew_s: float = DEFAULT_HOLD_SLEW_S,
        gain: float = 0.2,
        max_correction_s: float | None = None,
    ):
        if hold_s is None:
            hold_s = -window_s
        bad = mocap_window_violations(period_s, window_s, hold_s, jitter_budget_s)
        if bad:
            raise ValueError(bad[0][1])
        if not (math.isfinite(hold_slew_s) and hold_slew_s > 0):
            raise ValueError(f"hold_slew_s must be positive and finite, got {hold_slew_s}")
        if not 0 < gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {gain}")
        if max_correction_s is None:
            max_correction_s = min(DEFAULT_MAX_CORRECTION_S, window_s)
        if not 0 < max_correction_s <= window_s:
            raise ValueError(f"max_correction_s must be in (0, window_s], got {max_correction_s}")
        self.period_s = float(period_s)
        self.window_s = float(window_s)
        #: the hold in force (s past the expected arrival): the configured one, or the adaptive
        #: one moving towards :attr:`hold_target_s`; every instant the schedule gives uses it
        self.hold_s = float(hold_s)
        #: the configured hold, the adaptive hold's upper bound (s)
        self.hold_max_s = float(hold_s)
        self.jitter_budget_s = float(jitter_budget_s)
        self.hold_slew_s = float(hold_slew_s)
        #: where the adaptive hold is heading (s); the configured hold while it is off
        self.hold_target_s = float(hold_s)
        #: the last ADAPT_HISTORY phase errors, in a ring its quantile reads without converting
        self._adapt_errors: Ring | None = Ring(ADAPT_HISTORY) if self.jitter_budget_s > 0 else None
        self._adapt_countdown = ADAPT_EVERY
        self.gain = float(gain)
        self.max_correction_s = float(max_correction_s)
        #: expected arrival of the sample of the next tick; None until :meth:`start`
        self.due_s: float | None = None
        #: ticks that found a sample in their window, and ticks that closed without one
        self.hits = 0
        self.misses = 0
        #: whole periods skipped after a stall (the schedule keeps its phase across them)
        self.skipped_periods = 0
        self._history: deque[bool] = deque(maxlen=_LOCK_HISTORY)
        #: per recent tick that took a sample in its window: whether it arrived before the hold
        self._before_hold: deque[bool] = deque(maxlen=_LOCK_HISTORY)
        self._before_hold_n = 0
        self._last_error_s: float | None = None
        #: recent phase errors (s) of the samples the ticks took: where arrivals fall
        self.errors_s: deque[float] = deque(maxlen=6000)

    def start(self, now_s: float, arrival_s: float | None = None) -> None:
        """Begin the schedule: one period after ``now_s``, in phase with ``arrival_s`` if given."""
        if arrival_s is None or not math.isfinite(arrival_s):
            self.due_s = now_s + self.period_s
        else:
            self.due_s = arrival_s + self.period_s * max(1, math.ceil((now_s - arrival_s) / self.period_s))

    def window(self) -> tuple[float, float]:
        """``(open_s, close_s)`` of the next tick: a sample arriving in it is the tick's sample."""
        if self.due_s is None:
            raise RuntimeError("window() before start()")
        return self.due_s - self.window_s, self.due_s + self.window_s

    def next_tick(self) -> tuple[float, float, float, bool]:
        """``(*window(), earliest_s(), sleep_first)`` of the next tick in one call (the control
        loop's form)."""
        due = self.due_s
        if due is None:
            raise RuntimeError("next_tick() before start()")
        w = self.window_s
        h = self._before_hold
        return due - w, due + w, due + self.hold_s, not h or 2 * self._before_hold_n >= len(h)

    def earliest_s(self) -> float:
        """The earliest time the next tick fires: ``hold_s`` after the expected arrival.

        A sample arriving between the window's open and this instant waits for it."""
        if self.due_s is None:
            raise RuntimeError("earliest_s() before start()")
        return self.due_s + self.hold_s

    def after_tick_slot_s(self, t_s: float, margin_s: float, slack_s: float = 0.0) -> float:
        """The first instant ``margin_s`` past a tick's earliest firing (``due + hold_s`` of
        some period), but not before that period's window closes, that is no earlier than
        ``t_s - slack_s``: where other work of the process disturbs neither the arrival of the
        next sample nor the tick it wakes. (A short adaptive hold would otherwise put it inside
        the window, where a late sample still arrives.)"""
        if self.due_s is None:
            raise RuntimeError("after_tick_slot_s() before start()")
        p = self.period_s
        first = self.due_s + max(self.hold_s + margin_s, self.window_s)
        k = math.ceil((t_s - slack_s - first) / p)
        return first + k * p

    @property
    def locked(self) -> bool:
        """True when most recent ticks found their sample in the window."""
        h = self._history
        return len(h) == h.maxlen and sum(h) >= _LOCK_FRACTION * len(h)

    @property
    def sleep_first(self) -> bool:
        """Whether the next tick should sleep to :meth:`earliest_s` before it waits for the
        sample (True), or wait for the sample (or the close) first and then sleep out what is
        left of the hold (False).

        Sleeping first costs one wake-up when the sample is in by the hold and two when it
        comes later; waiting first costs one when it comes after the hold (or not at all) and
        two when it comes before. So: sleep first unless most recent ticks that took a sample
        in their window found it arriving after the hold (and before any history, as well)."""
        h = self._before_hold
        return not h or 2 * self._before_hold_n >= len(h)

    @property
    def adaptive(self) -> bool:
        """True when the hold follows the arrivals (``jitter_budget_s > 0``)."""
        return self._adapt_errors is not None

    def phase_error_s(self, arrival_s: float) -> float:
        """Arrival minus the expected arrival, wrapped into [-period/2, period/2)."""
        p = self.period_s
        return (arrival_s - self.due_s + 0.5 * p) % p - 0.5 * p

    def after_tick(self, t_tick_s: float, arrival_s: float | None) -> None:
        """Advance to the next tick, correcting the phase towards ``arrival_s``.

        ``arrival_s`` is the arrival time of the newest own sample the tick took (``None``: no
        new sample). A sample from outside the window still pulls the phase (that is how the
        schedule locks on at start) when its phase holds steady, by at most ``max_correction_s``.
        """
        # Once per tick on the control thread: the attributes are read once and the phase
        # error is written out here (phase_error_s is the same arithmetic).
        due = self.due_s
        if due is None:
            raise RuntimeError("after_tick() before start()")
        p = self.period_s
        w = self.window_s
        correction = 0.0
        in_window = False
        err = None
        if arrival_s is not None and math.isfinite(arrival_s):
            in_window = abs(arrival_s - due) <= w
            err = (arrival_s - due + 0.5 * p) % p - 0.5 * p
            self.errors_s.append(err)
            # Outside the window, follow only a phase that holds still from tick to tick (a
            # stream at this rate, not yet in phase). A stream at an unrelated rate slides by a
            # fixed step per tick, and the newest sample always lies before the tick: following
            # it would bias the loop's rate.
            prev = self._last_error_s
            self._last_error_s = err
            if in_window or (prev is not None and abs(err - prev) <= 0.5 * w):
                m = self.max_correction_s
                correction = max(-m, min(m, self.gain * err))
        else:
            self._last_error_s = None
        if in_window:
            self.hits += 1
            h, before = self._before_hold, arrival_s < due + self.hold_s
            if len(h) == _LOCK_HISTORY:
                self._before_hold_n -= h[0]
            h.append(before)
            self._before_hold_n += before
        else:
            self.misses += 1
        self._history.append(in_window)
        errs = self._adapt_errors
        if errs is not None:
            # the adaptive hold: this tick's phase error in (the close for a tick without a
            # sample in its window), then one step of the hold towards its target
            errs.append(err if in_window else w)
            self._adapt_countdown -= 1
            if self._adapt_countdown <= 0:
                self._adapt_countdown = ADAPT_EVERY
                n = len(errs)
                if n >= ADAPT_MIN:
                    # the k-th largest of n is the (1 - k/n) quantile
                    k = max(1, math.ceil((1.0 - ADAPT_QUANTILE) * n))
                    q = _kth_largest(errs.values(), k)
                    self.hold_target_s = max(-w, min(self.hold_max_s, q - self.jitter_budget_s))
            d = self.hold_target_s - self.hold_s
            if d:
                slew = self.hold_slew_s
                self.hold_s += slew if d > slew else -slew if d < -slew else d
        due += p + correction
        self.due_s = due
        # Stalled past whole periods: skip them, keeping the phase, instead of ticking in a burst.
        late = t_tick_s - (due + w)
        if late > 0:
            n = math.ceil(late / p)
            self.due_s = due + n * p
            self.skipped_periods += n


def _kth_largest(vals: np.ndarray, k: int) -> float:
    """The ``k``-th largest of ``vals`` (1 <= k <= vals.size, no NaN): a partial selection
    (the value ``heapq.nlargest(k, vals)[-1]`` gives, without a Python loop over the values)."""
    i = vals.size - k
    return float(np.partition(vals, i)[i])
