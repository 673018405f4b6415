"""The control loop: one vehicle's fixed-rate tick, from mocap in to the setpoint out.

Thread: :meth:`ControlLoop.run` is the body of the control thread (``flightd-control``); the
other methods are its narrow interface to the rest of the daemon and may be called from any
thread (each hands over one value the next tick picks up).

Each tick (on absolute deadlines, or phase-locked to the own-mocap stream with
``control.trigger: mocap``, see :mod:`flightd.vehicle.schedule`) it takes the newest mocap
samples of self and of the target straight from their Zenoh slots, updates the tracks and
their velocity filters (this loop is the only writer of both tracks), checks the safety rules
and, while the gate is open, computes one attitude + thrust setpoint and sends it through the
gate (:class:`~flightd.vehicle.gate.Gate`, the synchronous MAVSDK call). Then, when due, it
forwards the own pose to the autopilot. It beats the loop watchdog, sends systemd's
WATCHDOG=1 and keeps the :class:`~flightd.vehicle.timing.Timing` record.

A body's usual mocap sample is taken by one call into ``flightd/io/_mocap_c.c`` where that is
built (``FLIGHTD_PURE_MOCAP=1``: the Python); every other sample takes the Python path on the
same objects (docs/daemon.md, "Two implementations of the mocap polls").
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable

from flightd.compiled import optional_extension, use_compiled
from flightd.io import cdr
from flightd.vehicle import state as _state
from flightd.vehicle import timing as _timing
from flightd.vehicle.control_step import ControlStep, Plan, Setpoint, yaw_of
from flightd.vehicle.gate import Gate
from flightd.vehicle.inputs import DropCounter, MocapInput
from flightd.vehicle.mocap_health import REJECT_FROZEN, BodyMonitor, CrossCheck
from flightd.vehicle.safety import evaluate
from flightd.vehicle.schedule import MocapLockedSchedule
from flightd.vehicle.state import MocapTrack
from flightd.vehicle.timing import Timing, loop_summary

MOCAP_C_API = 1
# the optional compiled mocap poll (setup.py builds it where a C compiler is available)
_mocap_c = optional_extension("flightd.io._mocap_c", MOCAP_C_API)
if _mocap_c is not None:
    _mocap_c.configure(
        cdr.QUAT_NORM_TOL,
        cdr.MAX_FRAME_ID_BYTES,
        _state.MAX_GAP_S,
        _state.MAX_SPEED_M_S,
        _state.MAX_STAMP_LEAD_S,
    )

#: the mocap polls this install has: ``"c"`` (flightd/io/_mocap_c.c) where built, ``"python"``
MOCAP_POLLS = ("c", "python") if _mocap_c is not None else ("python",)
#: ``FLIGHTD_PURE_MOCAP=1`` makes ``mocap="auto"`` use the pure Python polls
PURE_MOCAP_ENV = "FLIGHTD_PURE_MOCAP"

log = logging.getLogger("flightd.daemon")

#: a pose forward this much before its period is due still goes (s): the tick that would take
#: it falls just short of the period more often than not
FORWARD_EARLY_S = 0.002
#: one ``/mocap/target`` flight-log record per this many target samples
TARGET_RECORD_EVERY = 4
#: s, autopilot telemetry older than this is not used to cross-check mocap
TELEMETRY_MAX_AGE_S = 0.5
#: s past a tick's earliest firing where the event loop's periodic work goes (see quiet_slot_s)
QUIET_MARGIN_S = 0.0015


#: :attr:`ControlLoop.mocap_verdict` with nothing wrong
_MOCAP_CLEAR = ("", False)


class ControlLoop:
    """The control thread of one vehicle (see module docstring).

    ``own_mocap``, ``target_mocap``: the Zenoh inputs of the two bodies; ``drops``: where bad
    samples are counted; ``gate``: the commanding gate; ``recorder``: the flight log
    (``record_setpoint``, ``log``); ``link_up``: set once the autopilot is connected;
    ``stop_event``: the daemon stops; ``notifier``: systemd's (or None); ``on_death(why)``: the
    loop died of an exception (called on this thread); ``report(text)``: a mocap fault or
    warning for the state's ``last_error``, the log and the flight log (called on this thread,
    once per change). ``mocap``: the mocap polls, ``"auto"`` (compiled where built and not
    ``FLIGHTD_PURE_MOCAP=1``), ``"c"`` or ``"python"``; both give the same results.
    """

    def __init__(
        self,
        cfg,
        *,
        gate: Gate,
        own_mocap: MocapInput,
        target_mocap: MocapInput,
        drops: DropCounter,
        recorder,
        link_up: threading.Event,
        stop_event: threading.Event,
        notifier=None,
        on_death: Callable[[str], None],
        report: Callable[[str], None] | None = None,
        mocap: str = "auto",
    ):
        self.cfg = cfg
        self.vid = cfg.vehicle_id
        self.period_s = 1.0 / cfg.control.rate_hz
        self._gate = gate
        self._own = own_mocap
        self._target = target_mocap
        self._drops = drops
        self._recorder = recorder
        self._link_up = link_up
        self._stop_event = stop_event
        self._notifier = notifier
        self._on_death = on_death
        #: the autopilot link (the daemon replaces it when it reconnects)
        self.link = None
        #: the control law (its phase, anchor and touchdown are read by the supervisor)
        self.step = ControlStep(cfg)
        log.info("vehicle %d: control law %s", self.vid, "compiled" if self.step.law == "c" else "Python")
        #: ``"c"`` or ``"python"``: the mocap polls this loop uses
        self.mocap_poll = "c" if _use_compiled_mocap(mocap) else "python"
        poll = _mocap_c.poll if self.mocap_poll == "c" else None
        # an input without a slot (a test's stand-in that gives decoded samples) takes the pure path
        self._own_box = getattr(getattr(own_mocap, "slot", None), "box", None)
        self._target_box = getattr(getattr(target_mocap, "slot", None), "box", None)
        self._poll_own_c = poll if self._own_box is not None else None
        self._poll_target_c = poll if self._target_box is not None else None
        self._crosscheck_c = _mocap_c.crosscheck if poll is not None else None
        log.info("vehicle %d: mocap polls %s", self.vid, "compiled" if poll else "Python")
        #: written by this loop only; read anywhere through ``snapshot`` (one sample per read)
        self.self_track = MocapTrack(cfg.control.velocity_filter_tau_s)
        self.target_track = MocapTrack(cfg.control.velocity_filter_tau_s)
        self.timing = Timing()
        log.info("vehicle %d: timing rings %s", self.vid, "compiled" if _timing.RING == "c" else "Python")
        #: the phase-locked tick schedule (``control.trigger: mocap``), once the loop runs
        self.schedule: MocapLockedSchedule | None = None
        #: the last setpoint sent, and whether the last commanding tick found the target stale
        self.last_setpoint: Setpoint | None = None
        self.target_lost = False
        self._plan: Plan | None = None
        #: ``(phase, ground_z_m)`` asked by :meth:`set_phase` (event loop), taken by a tick: a
        #: one-element deque, so that taking it is one atomic pop (a read and a clear would drop
        #: a request made between them)
        self._phase_request: deque[tuple] = deque(maxlen=1)
        self._stall_request_s = 0.0
        self._last_forward_s = -math.inf
        self._tick_arrival_s: float | None = None
        self._forward_every_s = 1.0 / cfg.mocap_forward_rate_hz - FORWARD_EARLY_S
        self._report = report or (lambda text: log.warning("vehicle %d: %s", self.vid, text))
        m, saf = cfg.mocap, cfg.safety
        limits = {
            "max_speed_m_s": m.max_speed_m_s,
            "arena_min_m": tuple(float(x) for x in m.arena_min_m),
            "arena_max_m": tuple(float(x) for x in m.arena_max_m),
            "position_noise_m": m.position_noise_m,
            "max_stamp_lead_s": m.max_stamp_lead_s,
            "bridge_s": m.jump_bridge_s,
            "replay_window": m.replay_window,
        }
        #: the mocap fault detectors (docs/mocap-faults.md); this thread only
        self.own_health = BodyMonitor(
            limits, frozen_s=saf.mocap_frozen_s, reset_stable_s=saf.mocap_reset_stable_s
        )
        self.target_health = BodyMonitor(
            {**limits, "max_speed_m_s": m.target_max_speed_m_s},
            frozen_s=None,
            reset_stable_s=saf.mocap_reset_stable_s,
        )
        self.crosscheck = CrossCheck(saf.crosscheck_tilt_deg, saf.crosscheck_velocity_m_s, saf.crosscheck_s)
        #: ``(mocap_fault, mocap_accept_needed)`` in one value, written in one assignment: the
        #: supervisor reads the two on the event loop, and two writes let it see one tick's fault
        #: with another's flag
        self.mocap_verdict: tuple[str, bool] = _MOCAP_CLEAR
        self._own_code = ""
        self._crosscheck_fault = ""
        self._pending_accept = ""
        self._accept_request = False
        self._reported: dict[str, str] = {}
        #: nothing of ``_reported`` is in force (every topic is clear)
        self._quiet = True
        self._target_records = 0

    # -- interface (any thread) -------------------------------------------------------------

    @property
    def mocap_fault(self) -> str:
        """What fails the pre-flight check about own mocap ("" when nothing)."""
        return self.mocap_verdict[0]

    @property
    def mocap_accept_needed(self) -> bool:
        """``mocap_fault`` includes a re-established track that a ``start`` may accept."""
        return self.mocap_verdict[1]

    def set_phase(self, phase: str, ground_z_m: float | None = None) -> None:
        """Enter ``phase`` at the next tick (from the state that tick sees)."""
        self._phase_request.append((phase, ground_z_m))

    def set_plan(self, plan: Plan) -> None:
        """The planner's newest reference."""
        self._plan = plan

    @property
    def plan(self) -> Plan | None:
        """The planner's newest plan (any thread: one read gives one whole, immutable plan)."""
        return self._plan

    def request_stall(self, seconds: float) -> None:
        """Test hook: sleep ``seconds`` after the next tick (``debug.allow_stall``)."""
        self._stall_request_s = float(seconds)

    def accept_own_mocap(self) -> None:
        """The operator accepted the re-established own track (``start`` in pre-flight)."""
        self._accept_request = True

    def mocap_summary(self) -> dict:
        """The mocap detectors' view for the flight log's ``/state`` record (any thread)."""
        return {
            "own_latency_s": self.own_health.latency.extra_s,
            "own_frozen_s": self.own_health.frozen_for_s,
            "own_broken": self.own_health.break_detail,
            "target_latency_s": self.target_health.latency.extra_s,
            "target_broken": self.target_health.break_detail,
            "fault": self.mocap_fault,
        }

    def quiet_slot_s(self, t_s: float) -> float:
        """When to run periodic work of the process that is due at monotonic ``t_s`` (any
        thread; the state publisher and the planner ask).

        Phase-locked and locked: the nearest instant just after a tick (``QUIET_MARGIN_S`` past
        its earliest firing with the hold in force, never before the window's close), no
        earlier than a quarter period before ``t_s``. Work there holds
        the GIL while neither a mocap sample nor the tick needs it; at a random phase it makes
        a sample that arrives meanwhile wait for it (and, when that thread is preempted by
        another process's real-time threads, for them too), and a late sample misses its tick.
        Otherwise ``t_s``."""
        sched = self.schedule
        try:
            if sched is None or not sched.locked:
                return t_s
            return sched.after_tick_slot_s(t_s, QUIET_MARGIN_S, 0.25 * self.period_s)
        except (RuntimeError, TypeError):  # the control thread is replacing the schedule's state
            return t_s

    def reset_timing(self) -> None:
        """Start a new timing record (the flight proper, from the end of take-off)."""
        self.timing = Timing()

    def timing_summary(self) -> dict:
        """Loop timing in ms (see :func:`~flightd.vehicle.timing.loop_summary`)."""
        return loop_summary(self.timing, self.period_s, self._own.slot.intervals_s, self.schedule)

    # -- the thread ---------------------------------------------------------------------------

    def run(self) -> None:
        """Body of the control thread."""
        try:
            self._loop()
        except BaseException as exc:  # a dead control loop must never go unnoticed
            log.critical("vehicle %d: control thread died", self.vid, exc_info=True)
            self._on_death(f"control thread died: {type(exc).__name__}: {exc}")

    def _loop(self) -> None:
        self._gate.raise_thread("control")
        period = self.period_s
        next_t = time.monotonic()
        last_tick = None
        notifier = self._notifier
        notify_every = notifier.watchdog_period_s if notifier is not None else None
        last_notify = 0.0
        sched = None
        slot = self._own.slot
        if self.cfg.control.trigger == "mocap":
            ctl = self.cfg.control
            sched = MocapLockedSchedule(
                period,
                ctl.mocap_window_s,
                hold_s=ctl.mocap_hold_s,
                jitter_budget_s=ctl.mocap_jitter_budget_s,
            )
            sched.start(next_t, slot.newest_arrival_s)
            self.schedule = sched
        while not self._stop_event.is_set():
            if sched is not None:
                open_s, close_s, earliest_s, sleep_first = sched.next_tick()
                # One wake-up for the usual case, whichever it is (see sleep_first); a sample
                # in before the hold never fires the tick early.
                if sleep_first:
                    now = time.monotonic()
                    if now < earliest_s:
                        time.sleep(earliest_s - now)
                    slot.wait_arrival(open_s, close_s)
                else:
                    slot.wait_arrival(open_s, close_s)
                    now = time.monotonic()
                    if now < earliest_s:
                        time.sleep(earliest_s - now)
            else:
                next_t += period
                now = time.monotonic()
                if now > next_t:
                    # Missed whole periods (a stall): restart the schedule instead of bursting.
                    self.timing.overruns += 1
                    next_t = now + period
                else:
                    time.sleep(next_t - now)
            t0 = time.monotonic()
            timing = self.timing
            if last_tick is not None:
                timing.periods_s.append(t0 - last_tick)
            last_tick = t0
            self._gate.heartbeat(t0)
            if notify_every and t0 - last_notify >= notify_every:
                notifier.watchdog()
                last_notify = t0
            try:
                self._tick(t0)
            except Exception as exc:  # a bug in one tick must become a failsafe, never a silent death
                log.exception("control tick failed")
                if self._gate.commanding:
                    self._gate.trip(f"control tick raised {type(exc).__name__}: {exc}")
            timing.compute_s.append(time.monotonic() - t0)
            if sched is not None:
                skipped = sched.skipped_periods
                sched.after_tick(t0, self._tick_arrival_s)
                if sched.skipped_periods != skipped:
                    timing.overruns += 1
            if self._stall_request_s > 0:
                s, self._stall_request_s = self._stall_request_s, 0.0
                log.warning("vehicle %d: debug_stall: control loop sleeping %.2f s on purpose", self.vid, s)
                time.sleep(s)

    # -- one tick -----------------------------------------------------------------------------

    def _airborne(self) -> bool:
        """The autopilot reports the vehicle in the air (False before any telemetry), and our
        landing has not touched down (the autopilot's land detector lags the touchdown)."""
        link = self.link
        return link is not None and bool(link.telemetry.in_air) and not self.step.touchdown

    def _judge_frozen(self, airborne: bool | None = None) -> bool:
        """Whether a still own pose may be judged frozen: in the air by telemetry that is still
        current. With the autopilot link lost the last ``in_air`` says nothing of now (its
        offboard-loss failsafe may have landed the vehicle meanwhile, and a vehicle at rest on
        a quiet mocap system can give identical poses), and the daemon cannot act then anyway;
        once it is back, ``in_air`` must be heard again before it counts. ``airborne``: this
        tick's :meth:`_airborne`, when the caller has it already."""
        if not (self._airborne() if airborne is None else airborne):  # also False without a link
            return False
        tel = self.link.telemetry
        return not tel.lost(time.monotonic()) and tel.in_air_current()

    def _poll_self_mocap(self, judge_frozen: bool | None = None) -> float | None:
        """Take the newest self sample into the track; returns its arrival time when it was new.
        ``judge_frozen``: this tick's :meth:`_judge_frozen`, when the caller has it already."""
        self._tick_arrival_s = None
        self._own_code = ""
        poll = self._poll_own_c
        if poll is not None:
            # the usual sample in one call; any other comes back for the pure path below
            if judge_frozen is None:
                judge_frozen = self._judge_frozen()
            r = poll(self._own_box, self.own_health, self.self_track, judge_frozen)
            if r is None:
                return None
            if r.__class__ is float:
                self._tick_arrival_s = r
                self.timing.mocap_offsets_s.append(r - self.self_track.stamp_s)
                return r
            got = self._own.decode(r)
        else:
            got = self._own.take()
        if got is None:
            return None
        stamp_s, p, q, recv_s = got
        h = self.own_health
        if judge_frozen is None:
            judge_frozen = self._judge_frozen()
        code = h.admit(stamp_s, p, q, recv_s, airborne=judge_frozen)
        if code:
            self._own_code = code
            self._drops.count(self._own.key, h.detail, code)
            return None
        tr = self.self_track
        if not tr.update(stamp_s, p, q, recv_s):
            if tr.last_reject != "repeat":
                self._drops.count(self._own.key, tr.last_reject, "track")
            return None
        self._tick_arrival_s = recv_s
        self.timing.mocap_offsets_s.append(recv_s - stamp_s)
        return recv_s

    def _poll_target_mocap(self) -> None:
        poll = self._poll_target_c
        if poll is not None:
            r = poll(self._target_box, self.target_health, self.target_track, False)
            if r is None:
                return
            if r.__class__ is float:
                tr = self.target_track
                n = self._target_records
                self._target_records = n + 1
                if n % TARGET_RECORD_EVERY == 0:
                    self._recorder.log(
                        "/mocap/target", {"stamp_s": tr.stamp_s, "position_m": list(tr.snapshot[0])}
                    )
                return
            got = self._target.decode(r)
        else:
            got = self._target.take()
        if got is None:
            return
        stamp_s, p, q, recv_s = got
        h = self.target_health
        code = h.admit(stamp_s, p, q, recv_s)
        if code:
            self._drops.count(self._target.key, h.detail, code)
            return
        tr = self.target_track
        if tr.update(stamp_s, p, q, recv_s):
            # decimated here, so the record of a sample not logged is never built
            n = self._target_records
            self._target_records = n + 1
            if n % TARGET_RECORD_EVERY == 0:
                self._recorder.log("/mocap/target", {"stamp_s": stamp_s, "position_m": list(p)})
        elif tr.last_reject != "repeat":
            self._drops.count(self._target.key, tr.last_reject, "track")

    def _say(self, topic: str, text: str) -> None:
        """Report ``text`` once per change of ``topic`` ("" clears it silently). A warning is
        reported once while it lasts: its text carries a measured value that changes every
        sample, and a report per sample would flood the log from the control thread."""
        old = self._reported.get(topic, "")
        if old == text or (text.startswith("warning: ") and old.startswith("warning: ")):
            return
        self._reported[topic] = text
        self._quiet = not any(self._reported.values())
        if text:
            self._report(text)

    #: :meth:`_judge_mocap` takes its shortcut for the usual tick (tests hold it equal to the
    #: whole rules by turning it off)
    _judge_shortcut = True

    def _judge_mocap(
        self, now: float, recv: float | None, airborne: bool | None = None, judge_frozen: bool | None = None
    ) -> None:
        """The mocap fault rules of one tick (docs/mocap-faults.md): trip the failsafe while
        commanding, else keep the pre-flight fault and report. ``airborne``, ``judge_frozen``:
        this tick's :meth:`_airborne` and :meth:`_judge_frozen`, when the caller has them."""
        h = self.own_health
        th = self.target_health
        saf = self.cfg.safety
        crosschecked = False
        if (
            self._judge_shortcut
            and self._quiet
            and not self._accept_request
            and not self._pending_accept
            and self._own_code != REJECT_FROZEN
            and not h.break_detail
            and not th.break_detail
        ):
            # The usual tick: nothing reported, nothing broken, on time. The rules below would
            # only clear what is clear already; the cross-check is the one that does work.
            late_s, warn_s = h.latency.extra_s, saf.mocap_latency_warn_s
            if late_s < warn_s and late_s < saf.mocap_latency_max_s and th.latency.extra_s < warn_s:
                self._update_crosscheck(now, recv)
                if not self._crosscheck_fault:
                    self.mocap_verdict = _MOCAP_CLEAR
                    return
                crosschecked = True
        gate = self._gate
        if airborne is None:
            airborne = self._airborne()
        faults: list[str] = []
        if self._accept_request:
            self._accept_request = False
            if self._pending_accept:
                self._report("mocap of self: the re-established track was accepted by start")
            self._pending_accept = ""
        # a jump or a break of the own stream
        if h.broken:
            what = "jumped" if h.jump_latched else "refused"
            text = f"mocap of self {what}: {h.break_detail}"
            fence, p_new = self.step.fence, h.refused_position_m
            if h.jump_latched and p_new is not None and not fence.contains(p_new):
                text += f"; at the jumped pose the vehicle is outside the geofence ({fence.violation(p_new)})"
            if gate.commanding:
                # A jump fails safe at once. Other breaks (stamps going back, e.g. a burst of
                # late samples overtaken by fresh ones) refuse their samples: if they last, the
                # track goes stale and the mocap timeout fails safe.
                if h.jump_latched:
                    gate.trip(text)
            elif not airborne and h.candidate_stable_s(now) >= h.reset_stable_s:
                why = h.reestablish()
                self.self_track.restart()
                self.crosscheck.reset()
                self._pending_accept = (
                    f"mocap of self {what} ({why}); a new track has been consistent for "
                    f"{h.reset_stable_s:g} s: send start to accept it"
                )
            else:
                faults.append(text)
            self._say("own_break", text)
        else:
            self._say("own_break", "")
        # frozen in the air
        if self._own_code == REJECT_FROZEN:
            text = f"mocap of self frozen: {h.detail}"
            if gate.commanding:
                gate.trip(text)
            self._say("own_frozen", text)
        elif not (
            (self._judge_frozen(airborne) if judge_frozen is None else judge_frozen)
            and h.frozen_for_s >= saf.mocap_frozen_s
        ):
            self._say("own_frozen", "")
        # latency
        late_s = h.latency.extra_s
        if late_s >= saf.mocap_latency_max_s:
            text = (
                f"mocap of self late by {late_s:.3f} s over its best arrival "
                f"(limit {saf.mocap_latency_max_s:g} s)"
            )
            if gate.commanding:
                gate.trip(text)
            faults.append(text)
            self._say("own_latency", text)
        elif late_s >= saf.mocap_latency_warn_s:
            self._say(
                "own_latency",
                f"warning: mocap of self late by {late_s:.3f} s over its best arrival "
                f"(warn {saf.mocap_latency_warn_s:g} s)",
            )
        elif late_s < 0.5 * saf.mocap_latency_warn_s and self._reported.get("own_latency"):
            self._say("own_latency", "")
            self._report(f"mocap of self on time again (late by {late_s:.3f} s)")
        # mocap against the autopilot's own measurements
        if not crosschecked:
            self._update_crosscheck(now, recv)
        if self._crosscheck_fault:
            text = f"mocap of self: {self._crosscheck_fault}"
            if gate.commanding:
                gate.trip(text)
            faults.append(text)
            self._say(
                "own_crosscheck",
                f"mocap of self disagrees with the autopilot's own measurements for "
                f"{saf.crosscheck_s:g} s or more",
            )
        else:
            self._say("own_crosscheck", "")
        # the target: refused while broken (the target counts as lost: hold), re-taken when stable
        if th.broken:
            text = (
                f"mocap of target refused ({th.break_detail}): holding until a new track is "
                f"consistent for {th.reset_stable_s:g} s"
            )
            self._say("target_break", text)
            if th.candidate_stable_s(now) >= th.reset_stable_s:
                why = th.reestablish()
                self.target_track.restart()
                self._say("target_break", "")
                self._report(f"mocap of target: new track taken after {th.reset_stable_s:g} s ({why})")
        t_late = th.latency.extra_s
        if t_late >= saf.mocap_latency_warn_s:
            self._say(
                "target_latency",
                f"warning: mocap of target late by {t_late:.3f} s over its best arrival "
                f"(warn {saf.mocap_latency_warn_s:g} s)",
            )
        elif t_late < 0.5 * saf.mocap_latency_warn_s:
            self._say("target_latency", "")
        if self._pending_accept:
            faults.append(self._pending_accept)
        self.mocap_verdict = ("; ".join(faults), bool(self._pending_accept))

    def _update_crosscheck(self, now: float, recv: float | None) -> None:
        """This tick's cross-check of the own track against the autopilot's telemetry."""
        own = self.self_track.snapshot
        link = self.link
        if own is None or not self.self_track.fresh(now, self.cfg.safety.mocap_timeout_s):
            self._crosscheck_fault = ""
            self.crosscheck.reset()
        elif recv is not None and link is not None:
            tel = link.telemetry
            att, vel = tel.attitude, tel.velocity
            q_ap = att[0] if att is not None and now - att[1] <= TELEMETRY_MAX_AGE_S else None
            v_ap = vel[0] if vel is not None and now - vel[1] <= TELEMETRY_MAX_AGE_S else None
            check = self._crosscheck_c
            fault = None if check is None else check(self.crosscheck, now, own[1], own[2], q_ap, v_ap)
            if fault is None:  # the pure update: no compiled one, or not the usual tick
                fault = self.crosscheck.update(now, own[1], own[2], q_ap, v_ap)
            self._crosscheck_fault = fault

    def _tick(self, now: float) -> None:
        """One control tick: new mocap in, the setpoint out, then (when due) the pose forwarded
        to the autopilot.

        The forward comes after the setpoint because only the setpoint is time-critical: the
        vision estimate carries its own capture stamp, while the setpoint would otherwise wait
        for MAVSDK's mocap call. It runs even when the setpoint path raised: the autopilot's
        estimator must keep its position."""
        c = self.cfg
        # Once per tick: telemetry and the touchdown change on other threads and later in the
        # tick, not between the polls and the mocap rules.
        airborne = self._airborne()
        judge_frozen = self._judge_frozen(airborne)
        recv = self._poll_self_mocap(judge_frozen)
        self._poll_target_mocap()
        self._judge_mocap(now, recv, airborne, judge_frozen)
        forward = (
            recv is not None
            and c.mocap_forward
            and self._link_up.is_set()
            and now - self._last_forward_s >= self._forward_every_s
        )
        try:
            self._setpoint(now, recv)
        finally:
            if forward:
                tr = self.self_track
                p, q, _ = tr.snapshot
                try:
                    self.link.forward_mocap(tr.stamp_s, p, q)
                    self._last_forward_s = now
                except Exception as exc:
                    self._drops.count("mocap_forward", str(exc))

    def _setpoint(self, now: float, recv: float | None) -> None:
        """Compute and send this tick's setpoint (``recv``: arrival of a new own sample, or None)."""
        tr = self.self_track
        own = tr.snapshot  # (position, q, velocity) as float tuples: no arrays in the tick
        req = None
        if own is not None and self._phase_request:
            req = self._phase_request.pop()  # only this thread takes: never empty here
        step = self.step
        if req is not None:
            phase, ground_z = req
            step.begin(phase, now, own[0], yaw_of(own[1]), ground_z)
        gate = self._gate
        if not gate.commanding:
            return
        if own is None:
            gate.trip("no mocap of self while commanding")
            return
        target = self.target_track
        tgt = target.snapshot
        p = own[0]
        # safety.evaluate's verdict, without its object or its call where nothing is wrong (own
        # mocap fresh, inside the geofence); anything else is the reference's to judge
        saf = self.cfg.safety
        rs = tr.received_s
        usual = (
            rs is not None
            and now - rs <= saf.mocap_timeout_s
            and p.__class__ is tuple
            and len(p) == 3
            and step.fence.contains(p)
        )
        if usual:
            rs = target.received_s
            lost = rs is None or not now - rs <= saf.target_timeout_s
        else:
            verdict = evaluate(
                self_age_s=tr.age_s(now),
                target_age_s=target.age_s(now),
                position_m=p,
                mocap_timeout_s=saf.mocap_timeout_s,
                target_timeout_s=saf.target_timeout_s,
                fence=step.fence,
            )
            if verdict.failsafe:
                gate.trip(verdict.failsafe)
                return
            lost = verdict.target_lost
        self.target_lost = lost
        sp = step.step(now, p, own[2], own[1], None if tgt is None else tgt[0], not lost, self._plan)
        if not gate.send(sp):
            return
        t_sent = time.monotonic()
        timing = self.timing
        if recv is not None:
            timing.latencies_s.append(t_sent - recv)
        rs = tr.received_s
        if rs is not None:  # arrival of the newest own sample the setpoint used
            timing.data_age_s.append(t_sent - rs)
        self.last_setpoint = sp
        # Encoded on the flight log's writer thread (outputs.FlightRecorder.record_setpoint).
        self._recorder.record_setpoint(time.time_ns(), sp, step.phase)


def _use_compiled_mocap(mocap: str) -> bool:
    return use_compiled(
        mocap,
        _mocap_c is not None,
        name="mocap",
        what="mocap poll (flightd/io/_mocap_c.c)",
        pure_env=PURE_MOCAP_ENV,
    )
