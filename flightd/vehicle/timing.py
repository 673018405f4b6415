"""Control-loop timing records and their summary.

Threads: the control thread appends to a :class:`Timing` (one ring append per record); the
event loop reads it through :func:`loop_summary` (the state publisher's ``/timing`` record and
the exit log line). Pure bookkeeping, no I/O. The samples are kept in :class:`Ring` arrays
and summarised with partial sorts (:func:`percentiles`), so the once-a-second summary does
not convert every sample kept.

:class:`Ring` stores in ``flightd/vehicle/_step_c.c`` where that is built (an append is one C
call), else it is :class:`PyRing`, the reference; ``FLIGHTD_PURE_STEP=1`` makes it the
reference (:data:`RING`).
"""

from __future__ import annotations

import math

import numpy as np

from flightd.compiled import optional_extension, use_compiled

#: the interface of ``flightd/vehicle/_step_c.c`` that this module and
#: :mod:`flightd.vehicle.gate` use; another build is not used
STEP_C_API = 1
#: the optional compiled extension (setup.py): this module's ring store and the gate's setpoint
#: check; None where it is not built (PyRing and ``safety.setpoint_problem`` are the references)
STEP_C = optional_extension("flightd.vehicle._step_c", STEP_C_API)
#: ``FLIGHTD_PURE_STEP=1``: the pure Python ring (and setpoint check, flightd.vehicle.gate)
PURE_STEP_ENV = "FLIGHTD_PURE_STEP"

#: own-mocap arrival offsets kept for the delay spread (samples): 10 s at 100 Hz, short enough
#: that a drift between the mocap clock and ours moves it by little
MOCAP_OFFSET_WINDOW = 1000


def percentiles(vals, qs: tuple[float, ...]) -> list[float]:
    """Percentiles ``qs`` (0..100) of the 1-D array ``vals``, linear interpolation between the
    two nearest ranks (numpy's default method), NaN when empty. One partial sort for all of
    them, instead of one full pass of :func:`numpy.percentile` each."""
    n = int(vals.size)
    if not n:
        return [math.nan] * len(qs)
    pos = [q / 100.0 * (n - 1) for q in qs]
    ranks = sorted({r for p in pos for r in (math.floor(p), min(n - 1, math.floor(p) + 1))})
    part = np.partition(vals, ranks)
    out = []
    for p in pos:
        lo = math.floor(p)
        a, b = float(part[lo]), float(part[min(n - 1, lo + 1)])
        out.append(a + (b - a) * (p - lo))
    return out


class PyRing:
    """The last ``n`` floats appended, in a preallocated array: :meth:`append` from one thread
    (the control thread, Zenoh's), :meth:`values` from any. The reader gets an array without
    converting thousands of Python floats, which a deque would cost it on every summary."""

    def __init__(self, n: int):
        if int(n) < 1:
            raise ValueError("Ring(n): n >= 1")
        self._a = np.zeros(int(n), dtype=float)
        self._n = int(n)
        self._count = 0

    def append(self, v: float) -> None:
        i = self._count
        self._a[i % self._n] = v
        self._count = i + 1

    def __len__(self) -> int:
        return min(self._count, self._n)

    def values(self) -> np.ndarray:
        """A copy of what is kept (oldest first once the ring has wrapped)."""
        count = self._count
        if count <= self._n:
            return self._a[:count].copy()
        i = count % self._n
        return np.concatenate((self._a[i:], self._a[:i]))


if STEP_C is not None:

    class CRing(STEP_C.Ring):
        """:class:`PyRing` with its store and :meth:`append` in C (``_step_c.Ring``)."""

        def _other(self, v) -> float:
            # what append does not take itself (None, a string, a NumPy scalar): as PyRing's
            # array takes it, with the same errors, before the ring changes
            s = np.zeros(1)
            s[0] = v
            return float(s[0])

        def values(self) -> np.ndarray:
            """A copy of what is kept (oldest first once the ring has wrapped)."""
            count, n = self.count, self.n
            a = np.frombuffer(self, dtype=float)
            if count <= n:
                return a[:count].copy()
            i = count % n
            return np.concatenate((a[i:], a[:i]))

else:  # pragma: no cover - depends on the build
    CRing = None

#: ``"c"`` or ``"python"``: the ring store this process uses (chosen at import)
RING = (
    "c"
    if use_compiled("auto", CRing is not None, name="ring", what="ring", pure_env=PURE_STEP_ENV)
    else "python"
)
#: the ring of :class:`Timing` and the mocap slot's intervals
Ring = CRing if RING == "c" else PyRing


def _values(samples) -> np.ndarray:
    """An array of ``samples``: a :class:`Ring`, or any sequence of floats (a deque)."""
    if isinstance(samples, (PyRing, Ring)):
        return samples.values()
    return np.array(tuple(samples), dtype=float)


class Timing:
    """Rolling control-loop timing (s): tick period, mocap-arrival-to-setpoint latency, data
    age, compute time, and the spread of the own mocap stream's arrival delay."""

    def __init__(self, n: int = 6000):
        self.periods_s = Ring(n)
        self.latencies_s = Ring(n)
        #: per setpoint sent: age of the newest own sample it was computed from (a tick without
        #: a new sample reuses the previous one, so this counts what the latency leaves out)
        self.data_age_s = Ring(n)
        self.compute_s = Ring(n)
        #: per own sample a tick took: arrival (our monotonic clock) minus its mocap stamp. The
        #: two clocks differ by an unknown offset, so only the spread is meaningful: how much
        #: later than the fastest recent sample each one arrived (the mocap host's jitter, the
        #: transport and this machine's scheduling).
        self.mocap_offsets_s = Ring(min(n, MOCAP_OFFSET_WINDOW))
        self.overruns = 0

    @staticmethod
    def _pcts(vals: np.ndarray, qs: tuple[float, ...]) -> list[float]:
        """Percentiles ``qs`` of ``vals`` in ms (NaN when empty)."""
        return [1e3 * v for v in percentiles(vals, qs)]

    def summary(self, period_s: float) -> dict:
        """Percentiles in ms of everything recorded; ``period_s`` the nominal control period."""
        # Copies of the rings first: the control thread appends while we read. Then arrays and
        # partial sorts, not Python loops: this runs on the event loop holding the GIL, which a
        # mocap sample arriving on Zenoh's thread then waits for.
        periods = self.periods_s.values()
        lats = self.latencies_s.values()
        ages = self.data_age_s.values()
        comp = self.compute_s.values()
        offsets = self.mocap_offsets_s.values()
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
    and where the taken samples arrived relative to the expected arrival (ms), and the hold in
    force at the time of the summary (``hold_ms``; it moves only with an adaptive hold)."""
    out = timing.summary(period_s)
    iv = _values(intervals_s)
    if iv.size:
        (med,) = percentiles(iv, (50,))
        out["mocap_interval_median_ms"] = 1e3 * med
        out["mocap_interval_dev_p99_ms"] = 1e3 * percentiles(np.abs(iv - med), (99,))[0]
    if schedule is not None:
        out.update(
            mocap_locked=schedule.locked,
            window_hits=schedule.hits,
            window_misses=schedule.misses,
            hold_ms=1e3 * schedule.hold_s,
        )
        errs = _values(schedule.errors_s)
        if errs.size:
            p1, p50, p99 = percentiles(errs, (1, 50, 99))
            out.update(phase_error_p1_ms=1e3 * p1, phase_error_p50_ms=1e3 * p50, phase_error_p99_ms=1e3 * p99)
    return out
