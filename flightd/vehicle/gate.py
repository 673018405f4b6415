"""The commanding gate: whether setpoints of ours may reach the autopilot, and the failsafe.

Threads: :meth:`Gate.send` runs on the control thread; :meth:`Gate.start`, :meth:`Gate.stop`,
:meth:`Gate.trip` and :meth:`Gate.rearm` on any thread (the supervisor on the event loop, the
control thread, the safety thread); :meth:`Gate.run_safety` is the body of the safety thread
(``flightd-safety``), which watches the control loop's heartbeat and carries out failsafes with
blocking MAVSDK calls, so a failsafe still happens when the control thread or the event loop is
stuck.

The one rule: stopping commanding is always done by clearing :attr:`Gate.commanding` under
:attr:`Gate.send_lock` first, and every setpoint is sent under the same lock after checking it
(:func:`~flightd.vehicle.safety.setpoint_problem`, then the flag). So once a failsafe or a pilot
takeover has cleared the gate, no setpoint of ours leaves again.

The check of the usual setpoint is one call into ``flightd/vehicle/_step_c.c`` where that is
built (``FLIGHTD_PURE_STEP=1``: the Python): it answers only "fine"; anything else it leaves to
:func:`~flightd.vehicle.safety.setpoint_problem`, which gives the verdict and its reason.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

from flightd.compiled import use_compiled
from flightd.io import rtsched
from flightd.vehicle.safety import LoopWatchdog, setpoint_problem

# The compiled setpoint check lives in the extension that also holds the timing rings, loaded
# (and its interface checked) once, by flightd.vehicle.timing; FLIGHTD_PURE_STEP=1 makes
# check="auto" use the pure Python check as it makes the rings pure.
from flightd.vehicle.timing import PURE_STEP_ENV
from flightd.vehicle.timing import STEP_C as _step_c

#: the setpoint checks this install has: ``"c"`` (flightd/vehicle/_step_c.c) where built, ``"python"``
CHECKS = ("c", "python") if _step_c is not None else ("python",)

log = logging.getLogger("flightd.daemon")

#: s, the longest the safety thread sleeps while nothing can stall (not commanding): a
#: backstop only, since opening the gate and stopping the daemon wake it at once
IDLE_WAIT_S = 0.5
#: s past the watchdog's deadline where the safety thread looks: the watchdog counts a gap as a
#: stall only once it exceeds the budget, so a look exactly at the deadline would find none
DEADLINE_MARGIN_S = 0.0002


def raise_to_priority(priority: int, vehicle_id: int, thread: str) -> str:
    """SCHED_FIFO ``priority`` for the calling thread only (nothing when ``priority`` <= 0).

    Returns the scheduling the thread has now, for the daemon's timing report
    (:func:`rtsched.describe`: ``"SCHED_FIFO 20"``, ``"SCHED_OTHER slice 500 us"``)."""
    if priority > 0:
        try:
            rtsched.set_fifo(priority)
            log.info("vehicle %d: %s thread SCHED_FIFO priority %d", vehicle_id, thread, priority)
        except (rtsched.RealtimeError, ValueError) as exc:
            log.warning("vehicle %d: %s: %s thread at its inherited priority", vehicle_id, exc, thread)
    return rtsched.describe()


def slice_whole_process(slice_us: int, vehicle_id: int) -> bool:
    """The EEVDF time slice ``slice_us`` (``control.slice_us``) for every thread of the process
    at normal priority, so that threads started later inherit it (:func:`rtsched.slice_process`);
    nothing when 0. The whole process for the reason SCHED_FIFO covers it: a thread holding the
    GIL while it waits for a CPU stalls the control thread behind it. A refusal, or a kernel
    that ignores the slice (before Linux 6.12), is one warning; the daemon runs on with the
    kernel's default slice. Returns whether the slice took."""
    if slice_us <= 0:
        return False
    try:
        rtsched.slice_process(slice_us)
    except (rtsched.RealtimeError, ValueError) as exc:
        log.warning("vehicle %d: %s: running with the default time slice", vehicle_id, exc)
        return False
    log.info("vehicle %d: time slice %d us for the process's threads", vehicle_id, slice_us)
    return True


class Gate:
    """The commanding gate of one vehicle (see module docstring).

    ``link``: the :class:`~flightd.io.autopilot.AutopilotLink` (the daemon replaces it when it
    reconnects); ``link_up``: set once the autopilot is connected; ``stop_event``: the daemon
    stops; ``on_trip(reason)``: called once per failsafe on the tripping thread, after the gate
    is shut (the daemon reports it and moves the mission to failsafe on the event loop);
    ``log_event(record)``: an ``/events`` flight-log record. ``check``: the setpoint check,
    ``"auto"`` (compiled where built and not ``FLIGHTD_PURE_STEP=1``), ``"c"`` or ``"python"``;
    both let the same setpoints through and refuse the others with the same reason.
    """

    def __init__(
        self,
        cfg,
        *,
        link,
        link_up: threading.Event,
        stop_event: threading.Event,
        on_trip: Callable[[str], None],
        log_event: Callable[[dict], None],
        check: str = "auto",
    ):
        self.vid = cfg.vehicle_id
        self.link = link
        self._failsafe_action = cfg.safety.failsafe
        self._max_tilt_deg = cfg.safety.max_tilt_deg
        self._budget_s = cfg.safety.loop_budget_s
        self._priority = cfg.control.realtime_priority
        #: ``{thread: scheduling}`` the control and safety threads got (:func:`raise_to_priority`)
        self.scheduling: dict[str, str] = {}
        self._link_up = link_up
        self._stop_event = stop_event
        self._on_trip = on_trip
        self._log_event = log_event
        self.send_lock = threading.Lock()
        self._commanding = False
        self._tripped = False
        #: the control loop's heartbeat (the control thread beats it through :meth:`heartbeat`)
        self.watchdog = LoopWatchdog(cfg.safety.loop_budget_s)
        #: ``(reason, action, monotonic time of the trip)`` per failsafe, for the safety thread
        self.failsafe_queue: queue.Queue = queue.Queue()
        #: set when the safety thread must look now (a failsafe queued, the gate opened, a stop)
        self._attention = threading.Event()
        self.failsafe_reason = ""
        #: ``"c"`` or ``"python"``: the setpoint check this gate uses
        self.check = "c" if _use_compiled_check(check) else "python"
        self._setpoint_ok = _step_c.setpoint_ok if self.check == "c" else None
        log.info("vehicle %d: setpoint check %s", self.vid, "compiled" if self._setpoint_ok else "Python")

    # -- state (reads are lock-free: one bool each) ---------------------------------------------

    @property
    def commanding(self) -> bool:
        """Setpoints of ours may go out."""
        return self._commanding

    @property
    def tripped(self) -> bool:
        """A failsafe was tripped and not cleared by :meth:`rearm`: :meth:`start` refuses."""
        return self._tripped

    # -- on / off ---------------------------------------------------------------------------

    def start(self) -> bool:
        """Open the gate, unless a failsafe is tripped. Returns whether it is open."""
        with self.send_lock:
            opened = not self._commanding and not self._tripped
            if not self._tripped:
                self._commanding = True
            commanding = self._commanding
        if opened:
            self.wake()  # the safety thread sleeps without a deadline while the gate is shut
        return commanding

    def wake(self) -> None:
        """Have the safety thread look again now (the gate opened, the daemon stops; any thread)."""
        self._attention.set()

    def stop(self) -> None:
        """Close the gate: no setpoint of ours leaves after this returns."""
        with self.send_lock:
            self._commanding = False

    def rearm(self) -> None:
        """Forget a tripped failsafe (the vehicle is on the ground and disarmed, or arming anew)."""
        with self.send_lock:
            self._tripped = False

    def trip(self, reason: str, action: str | None = None) -> None:
        """Stop sending at once and have the safety thread hand the vehicle to the autopilot
        (``action``: ``hold`` or ``land``; default ``safety.failsafe``). Only the first trip
        until :meth:`rearm` counts."""
        with self.send_lock:
            if self._tripped:
                return
            # The reason before the flag: the supervisor reads ``tripped`` and then the reason,
            # lock-free, and must not find a tripped gate with an earlier trip's reason.
            self.failsafe_reason = reason
            self._tripped = True
            self._commanding = False
        action = action or self._failsafe_action
        log.error("vehicle %d FAILSAFE (%s): %s", self.vid, action, reason)
        self.failsafe_queue.put((reason, action, time.monotonic()))
        self._attention.set()
        self._on_trip(reason)

    def raise_thread(self, thread: str) -> None:
        """The calling thread (the control or safety thread, named ``thread``) at
        ``control.realtime_priority`` (:func:`raise_to_priority`); the scheduling it has then
        (SCHED_FIFO, or at normal priority the slice of ``control.slice_us`` it inherited)
        lands in :attr:`scheduling`."""
        self.scheduling[thread] = raise_to_priority(self._priority, self.vid, thread)

    # -- the setpoint path (control thread) -------------------------------------------------

    def heartbeat(self, now_s: float) -> None:
        """The control loop is alive at monotonic ``now_s``. A beat that comes later than the
        budget after the previous one, while commanding, trips the failsafe itself: the safety
        thread may have been starved with the control thread (a higher-priority process on
        their CPU) and woken only after it, so neither may take the late tick for health."""
        wd = self.watchdog
        last_s = wd.last_beat_s
        wd.last_beat_s = now_s  # LoopWatchdog.beat, written out (once per tick)
        if last_s is None:
            self._attention.set()  # the first beat: the safety thread has a deadline from now on
            return
        gap = now_s - last_s
        if gap > wd.max_gap_s:
            wd.max_gap_s = gap
        if self._commanding and gap > self._budget_s:
            self.trip(f"control loop stalled: no tick for {gap:.3f} s (budget {self._budget_s:g} s)")

    def send(self, sp) -> bool:
        """Send one :class:`~flightd.vehicle.control_step.Setpoint` if it is sane and the gate
        is open; an insane one trips the failsafe. Returns whether it left."""
        ok = self._setpoint_ok
        if ok is None or not ok(sp, self._max_tilt_deg):  # the compiled check says only "fine"
            bad = setpoint_problem(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust_norm, self._max_tilt_deg)
            if bad:
                self.trip(f"refused to send setpoint: {bad}")
                return False
        link = self.link
        with self.send_lock:
            if not self._commanding:
                return False
            try:
                link.send_attitude(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust_norm)
            except Exception as exc:
                link.setpoint_errors += 1
                if link.setpoint_errors <= 3:
                    log.warning("setpoint not sent: %s", exc)
                return False
        return True

    # -- safety thread ----------------------------------------------------------------------

    def _safety_wait_s(self, now_s: float) -> float:
        """How long the safety thread may sleep at monotonic ``now_s``: until the instant at
        which the loop, if it beats no more, first counts as stalled (just past the last beat
        plus the budget), or :data:`IDLE_WAIT_S` while nothing is watched. A tick that beats
        meanwhile moves the deadline on; the thread finds the new one when it wakes."""
        last_s = self.watchdog.last_beat_s
        if not self._commanding or last_s is None:
            return IDLE_WAIT_S
        return min(IDLE_WAIT_S, max(0.0, last_s + self._budget_s - now_s) + DEADLINE_MARGIN_S)

    def run_safety(self) -> None:
        """Body of the safety thread: the loop watchdog, and the failsafes' blocking MAVSDK calls.

        It sleeps until the watchdog's next deadline (:meth:`_safety_wait_s`) or a failsafe,
        not on a fixed poll: a stall is seen as soon as the budget is exceeded."""
        self.raise_thread("safety")  # not behind what it watches
        while not self._stop_event.is_set():
            now = time.monotonic()
            if self._commanding and self.watchdog.stalled(now):
                gap = self.watchdog.gap_s(now)
                self.trip(f"control loop stalled: no tick for {gap:.3f} s (budget {self._budget_s:g} s)")
            # Clear, then look: a failsafe queued in between is found by the look, one queued
            # after it sets the flag again and ends the next wait at once.
            self._attention.wait(self._safety_wait_s(time.monotonic()))
            self._attention.clear()
            while True:
                try:
                    reason, action, t_trip = self.failsafe_queue.get_nowait()
                except queue.Empty:
                    break
                done = self.link.failsafe_sync(action) if self._link_up.is_set() else "not connected"
                dt = time.monotonic() - t_trip
                log.error("vehicle %d failsafe carried out in %.3f s: %s", self.vid, dt, done)
                self._log_event(
                    {
                        "event": "failsafe_done",
                        "reason": reason,
                        "action": action,
                        "done": done,
                        "latency_s": dt,
                    }
                )


def _use_compiled_check(check: str) -> bool:
    return use_compiled(
        check,
        _step_c is not None,
        name="check",
        what="setpoint check (flightd/vehicle/_step_c.c)",
        pure_env=PURE_STEP_ENV,
    )
