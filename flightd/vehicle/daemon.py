"""``flightd run``: one vehicle's daemon. Zenoh in, planner and bounded control, MAVSDK out.

Three threads, each with one job:

- **event loop** (main thread, asyncio): the mission supervisor, Zenoh callbacks (peer states
  and liveliness, commands), the planner (at ``planner.rate_hz``), the state
  publisher (``state.publish_rate_hz``), systemd notifications and slow MAVSDK commands.
- **control thread** (``flightd-control``): a fixed-rate loop on absolute deadlines. Each tick
  it takes the newest mocap samples of self and of the target straight from their Zenoh
  subscriptions (no hop through the event loop), updates the tracks and their velocity
  filters, forwards the own pose to the autopilot at ``mocap.forward_rate_hz``, checks the
  safety rules and, while the mission commands, computes and sends one attitude + thrust
  setpoint through the *synchronous* MAVSDK call. It beats the loop watchdog and sends
  systemd's WATCHDOG=1.
- **safety thread** (``flightd-safety``): watches the control loop's heartbeat and carries out
  failsafes with blocking MAVSDK calls, so a failsafe still happens when the control thread or
  the event loop is stuck.

Stopping commanding is always done by clearing :attr:`Daemon.commanding` under
:attr:`Daemon.send_lock` first; every setpoint is sent under the same lock after checking it,
so once a failsafe or a pilot takeover has cleared it no setpoint of ours leaves again.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import deque

import numpy as np

from flightd.config import VehicleConfig, make_planner_params
from flightd.errors import DecodeError
from flightd.io import rtsched, wire
from flightd.io.autopilot import AutopilotLink
from flightd.io.cdr import decode_pose_values
from flightd.vehicle import control_step as cs
from flightd.vehicle import mission as ms
from flightd.vehicle import mission_exec as mx
from flightd.vehicle import supervisor as sv
from flightd.vehicle.control_step import ControlStep, Plan, yaw_of
from flightd.vehicle.safety import LoopWatchdog, evaluate, setpoint_is_sane
from flightd.vehicle.schedule import MocapLockedSchedule
from flightd.vehicle.state import MocapTrack, PeerTable, formation_slot

log = logging.getLogger("flightd.daemon")

DEBUG_KEY_FMT = "flightd/{vid}/debug"


#: CPython GIL switch interval of a daemon process (s); see run_daemon
GIL_SWITCH_INTERVAL_S = 0.0005


def base_priority(control_priority: int) -> int:
    """SCHED_FIFO priority of the daemon's other threads under ``control.realtime_priority``."""
    return max(1, int(control_priority) - 10)


def debug_key(vehicle_id: int) -> str:
    """Test hook key: JSON ``{"command": "debug_stall", "seconds": S}``, honoured only with
    ``debug.allow_stall: true``."""
    return DEBUG_KEY_FMT.format(vid=int(vehicle_id))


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
        #: transport and this machine's scheduling). 1000 samples: 10 s at 100 Hz, short
        #: enough that a drift between the clocks of 10 ppm moves it by 0.1 ms at most.
        self.mocap_offsets_s: deque[float] = deque(maxlen=min(n, 1000))
        self.overruns = 0

    @staticmethod
    def _pcts(vals: np.ndarray, qs: tuple[float, ...]) -> list[float]:
        """Percentiles ``qs`` of ``vals`` in ms (NaN when empty)."""
        if not vals.size:
            return [math.nan] * len(qs)
        return (1e3 * np.percentile(vals, qs)).tolist()

    def summary(self, period_s: float) -> dict:
        # Snapshots first (one C call each): the control thread appends while we read. Then
        # arrays, not Python loops: this runs on the event loop holding the GIL, which a mocap
        # sample arriving on Zenoh's thread then waits for (6000 samples each, measured warm:
        # 3.8 ms with Python loops, 1.7 ms this way).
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


class LatestSlot:
    """The newest payload of one Zenoh key, for a thread that polls it, plus a wake-up event.

    ``on_sample`` runs on Zenoh's thread: it stores ``(payload, time.monotonic())`` (overwriting
    an older one not yet taken, counted in ``overwritten``) and sets ``event``.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._item: tuple[bytes, float] | None = None
        self.event = threading.Event()
        self.received = 0
        self.overwritten = 0
        #: arrival (monotonic s) of the newest sample received, taken or not; -inf before any
        self.newest_arrival_s = -math.inf
        #: recent arrival intervals (s): how regular the stream is where the daemon sees it
        self.intervals_s: deque[float] = deque(maxlen=6000)

    def on_sample(self, sample) -> None:
        t = time.monotonic()
        try:
            payload = sample.payload.to_bytes()
        except Exception:  # a sample without a readable payload: nothing to hand over
            return
        with self._lock:
            if self._item is not None:
                self.overwritten += 1
            self._item = (payload, t)
            self.received += 1
            if self.newest_arrival_s > -math.inf:
                self.intervals_s.append(t - self.newest_arrival_s)
            self.newest_arrival_s = t
        self.event.set()

    def take(self) -> tuple[bytes, float] | None:
        with self._lock:
            item, self._item = self._item, None
        return item


class Daemon:
    """One vehicle. ``run()`` returns the process exit status."""

    def __init__(self, cfg: VehicleConfig, notifier=None, flight_log_factory=None):
        self.cfg = cfg
        self.vid = cfg.vehicle_id
        self.notifier = notifier
        self._flight_log_factory = flight_log_factory
        self.flight_log = None
        self.mission = ms.Mission(self.vid)
        self.mission.hooks.append(self._on_transition)
        self.link = AutopilotLink(cfg.mavlink_url, self.vid, cfg.autopilot, cfg.ardupilot.guided_mode)
        self.control = ControlStep(cfg)
        self.self_track = MocapTrack(cfg.control.velocity_filter_tau_s)
        self.target_track = MocapTrack(cfg.control.velocity_filter_tau_s)
        self.peers = PeerTable(cfg.peers, cfg.safety.peer_timeout_s, cfg.safety.peer_forget_s)
        self.watchdog = LoopWatchdog(cfg.safety.loop_budget_s)
        self.timing = Timing()
        #: the phase-locked tick schedule (``control.trigger: mocap``), once the loop runs
        self.schedule: MocapLockedSchedule | None = None
        self._tick_arrival_s: float | None = None
        self.drops: dict[str, int] = {}
        self.last_error = ""
        self.plan: Plan | None = None
        self.last_setpoint: cs.Setpoint | None = None
        self.commanding = False
        self.send_lock = threading.Lock()
        self.stop_event = threading.Event()
        self.failsafe_queue: queue.Queue = queue.Queue()
        self.failsafe_reason = ""
        self.failsafe_tripped = False
        self.target_lost = False
        #: operator commands, de-duplicated, for the supervisor to take one per step
        self._commands: deque[str] = deque(maxlen=16)
        self.shutdown_requested = False
        self.stall_request_s = 0.0
        self.exit_code = 0
        self.control_died = False
        self._zenoh_rt_tids: set[int] = set()
        self._zenoh_rt_refused = False
        self.loop: asyncio.AbstractEventLoop | None = None
        self.bus = None
        self._self_slot = LatestSlot()
        self._target_slot = LatestSlot()
        self._connected = False
        self._phase_request: tuple | None = None
        self._last_forward_s = -math.inf
        self._seen_cmds: deque = deque(maxlen=256)
        self._planner = None
        self._sp_log: deque = deque(maxlen=2000)
        self._flight_no = 0
        #: the planner plans from its own reference and looks ahead on the own velocity itself
        self._planner_leash = False
        self._log_decimate: dict[str, int] = {}

    # ------------------------------------------------------------------------------------------
    # bookkeeping

    def timing_summary(self) -> dict:
        """Loop timing (see :class:`Timing`), plus the mocap lock when the loop is locked to it."""
        out = self.timing.summary(1.0 / self.cfg.control.rate_hz)
        iv = tuple(self._self_slot.intervals_s)
        if iv:
            med = float(np.median(iv))
            out["mocap_interval_median_ms"] = 1e3 * med
            out["mocap_interval_dev_p99_ms"] = 1e3 * float(np.percentile(np.abs(np.subtract(iv, med)), 99))
        sched = self.schedule
        if sched is not None:
            out.update(mocap_locked=sched.locked, window_hits=sched.hits, window_misses=sched.misses)
            errs = tuple(sched.errors_s)
            if errs:
                # where the taken samples arrived relative to the expected arrival
                p1, p50, p99 = np.percentile(errs, [1, 50, 99])
                out.update(
                    phase_error_p1_ms=1e3 * p1, phase_error_p50_ms=1e3 * p50, phase_error_p99_ms=1e3 * p99
                )
        return out

    def drop(self, source: str, why: str) -> None:
        """Count one bad payload from ``source`` (a key or a name); log the first few."""
        n = self.drops.get(source, 0) + 1
        self.drops[source] = n
        if n <= 3 or n % 100 == 0:
            log.warning("vehicle %d dropped payload #%d from %s: %s", self.vid, n, source, why)

    def error(self, text: str) -> None:
        self.last_error = text
        log.warning("vehicle %d: %s", self.vid, text)
        self._flog("/events", {"event": "error", "text": text})

    def _flog(self, topic: str, rec: dict) -> None:
        self._flog_at(topic, time.time_ns(), rec)

    def _flog_at(self, topic: str, t_ns: int, rec: dict) -> None:
        fl = self.flight_log
        if fl is not None:
            try:
                fl.log(topic, t_ns, rec)
            except Exception as exc:  # the flight log must never take the vehicle down
                self.flight_log = None
                log.error("flight log disabled after an error: %s", exc)

    def _on_transition(self, tr: ms.Transition) -> None:
        if tr.new == ms.TRACK and tr.old == ms.TAKEOFF:
            # Report timing of the flight proper (the benchmark reads it at exit).
            self.timing = Timing()
        self._flog("/events", {"event": "transition", "from": tr.old, "to": tr.new, "reason": tr.reason})
        if self.notifier is not None:
            self.notifier.status(f"vehicle {self.vid}: {tr.new}" + (f" ({tr.reason})" if tr.reason else ""))

    def _to(self, state: str, reason: str = "") -> bool:
        if self.mission.state == state:
            return True
        if not self.mission.can(state):
            log.debug("ignored %s -> %s (%s)", self.mission.state, state, reason)
            return False
        self.mission.to(state, reason)
        return True

    # ------------------------------------------------------------------------------------------
    # commanding on/off, failsafe (any thread)

    def set_phase(self, phase: str, ground_z_m: float | None = None) -> None:
        """Ask the control thread to enter ``phase`` at its next tick (from its own fresh state)."""
        self._phase_request = (phase, ground_z_m)

    def start_commanding(self) -> None:
        with self.send_lock:
            if not self.failsafe_tripped:
                self.commanding = True

    def stop_commanding(self) -> None:
        with self.send_lock:
            self.commanding = False

    def trip_failsafe(self, reason: str, action: str | None = None) -> None:
        """Stop sending at once and have the safety thread hand the vehicle to the autopilot."""
        with self.send_lock:
            if self.failsafe_tripped:
                return
            self.failsafe_tripped = True
            self.commanding = False
        action = action or self.cfg.safety.failsafe
        self.failsafe_reason = reason
        self.last_error = f"failsafe: {reason}"
        log.error("vehicle %d FAILSAFE (%s): %s", self.vid, action, reason)
        self.failsafe_queue.put((reason, action, time.monotonic()))
        if self.loop is not None:
            try:
                self.loop.call_soon_threadsafe(self._enter_failsafe_state, reason)
            except RuntimeError:
                pass

    def _enter_failsafe_state(self, reason: str) -> None:
        self._to(ms.FAILSAFE, reason)
        self._flog("/events", {"event": "failsafe", "reason": reason})

    def go_passive(self, reason: str) -> None:
        """Someone else flies: stop sending, send no mode command (do not fight for control)."""
        self.stop_commanding()
        try:
            self.link.release_offboard()
        except Exception as exc:  # must not keep us from going passive
            log.error("releasing the offboard plugin failed: %s", exc)
        self.error(f"passive: {reason}")
        self._to(ms.PASSIVE, reason)

    # ------------------------------------------------------------------------------------------
    # control thread

    def _control_thread(self) -> None:
        try:
            self._control_loop()
        except BaseException as exc:  # a dead control loop must never go unnoticed
            log.critical("vehicle %d: control thread died", self.vid, exc_info=True)
            self.control_died = True
            self.exit_code = 1
            self.last_error = f"control thread died: {type(exc).__name__}: {exc}"
            if self.commanding:
                self.trip_failsafe(self.last_error)
            else:
                # Nothing to land: with no control loop the daemon can only exit (systemd restarts
                # it, and it comes up passive). stop_event is a threading.Event: safe from here.
                self.stop_event.set()

    def _raise_to_control_priority(self, thread: str) -> None:
        """SCHED_FIFO ``control.realtime_priority`` for the calling thread only (if set)."""
        prio = self.cfg.control.realtime_priority
        if prio <= 0:
            return
        try:
            rtsched.set_fifo(prio)
            log.info("vehicle %d: %s thread SCHED_FIFO priority %d", self.vid, thread, prio)
        except (rtsched.RealtimeError, ValueError) as exc:
            log.warning("vehicle %d: %s: %s thread at its inherited priority", self.vid, exc, thread)

    def _control_loop(self) -> None:
        self._raise_to_control_priority("control")
        period = 1.0 / self.cfg.control.rate_hz
        next_t = time.monotonic()
        last_tick = None
        notify_every = None
        if self.notifier is not None and self.notifier.watchdog_period_s:
            notify_every = self.notifier.watchdog_period_s
        last_notify = 0.0
        sched = None
        if self.cfg.control.trigger == "mocap":
            sched = MocapLockedSchedule(
                period, self.cfg.control.mocap_window_s, hold_s=self.cfg.control.mocap_hold_s
            )
            sched.start(next_t, self._self_slot.newest_arrival_s)
            self.schedule = sched
        slot = self._self_slot
        while not self.stop_event.is_set():
            if sched is not None:
                open_s, close_s = sched.window()
                earliest_s = sched.earliest_s()
                now = time.monotonic()
                if now < earliest_s:
                    time.sleep(earliest_s - now)
                # Clear first, then look: a sample landing in between is seen by one or the other.
                slot.event.clear()
                if not slot.newest_arrival_s >= open_s:
                    wait_s = close_s - time.monotonic()
                    if wait_s > 0:
                        slot.event.wait(wait_s)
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
            if last_tick is not None:
                self.timing.periods_s.append(t0 - last_tick)
            last_tick = t0
            self.watchdog.beat(t0)
            if notify_every is not None and t0 - last_notify >= notify_every:
                self.notifier.watchdog()
                last_notify = t0
            try:
                self._tick(t0)
            except Exception as exc:  # a bug in one tick must become a failsafe, never a silent death
                log.exception("control tick failed")
                if self.commanding:
                    self.trip_failsafe(f"control tick raised {type(exc).__name__}: {exc}")
            self.timing.compute_s.append(time.monotonic() - t0)
            if sched is not None:
                skipped = sched.skipped_periods
                sched.after_tick(t0, self._tick_arrival_s)
                if sched.skipped_periods != skipped:
                    self.timing.overruns += 1
            if self.stall_request_s > 0:
                s, self.stall_request_s = self.stall_request_s, 0.0
                log.warning("vehicle %d: debug_stall: control loop sleeping %.2f s on purpose", self.vid, s)
                time.sleep(s)

    def _poll_self_mocap(self, now: float) -> float | None:
        """Take the newest self sample; returns its arrival time when it was new."""
        self._tick_arrival_s = None
        item = self._self_slot.take()
        if item is None:
            return None
        payload, recv_s = item
        key = self.cfg.mocap_self_key
        try:
            stamp_s, _, p, q = decode_pose_values(payload)
        except DecodeError as exc:
            self.drop(key, str(exc))
            return None
        except Exception as exc:  # anything else a hostile payload provokes
            self.drop(key, f"{type(exc).__name__}: {exc}")
            return None
        if not self.self_track.update(stamp_s, p, q, recv_s):
            if self.self_track.last_reject != "repeat":
                self.drop(key, self.self_track.last_reject)
            return None
        self._tick_arrival_s = recv_s
        self.timing.mocap_offsets_s.append(recv_s - stamp_s)
        return recv_s

    def _tick(self, now: float) -> None:
        """One control tick: new mocap in, the setpoint out, then (when due) the pose forwarded
        to the autopilot.

        The forward comes after the setpoint because only the setpoint is time-critical: the
        vision estimate carries its own capture stamp, while MAVSDK's mocap call costs 0.12-0.2 ms
        (measured with 4 daemons on 2 cores) that the setpoint would otherwise wait for. It runs
        even when the setpoint path raised: the autopilot's estimator must keep its position."""
        c = self.cfg
        recv = self._poll_self_mocap(now)
        self._poll_target_mocap()
        forward = (
            recv is not None
            and self._connected
            and c.mocap_forward
            and now - self._last_forward_s >= 1.0 / c.mocap_forward_rate_hz - 0.002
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
                    self.drop("mocap_forward", str(exc))

    def _setpoint(self, now: float, recv: float | None) -> None:
        """Compute and send this tick's setpoint (``recv``: arrival of a new own sample, or None)."""
        c = self.cfg
        tr = self.self_track
        own = tr.snapshot  # (position, q, velocity) as float tuples: no arrays in the tick
        req = self._phase_request
        if req is not None and own is not None:
            self._phase_request = None
            phase, ground_z = req
            self.control.begin(phase, now, own[0], yaw_of(own[1]), ground_z)
        if not self.commanding:
            return
        if own is None:
            self.trip_failsafe("no mocap of self while commanding")
            return
        tgt = self.target_track.snapshot
        verdict = evaluate(
            self_age_s=tr.age_s(now),
            target_age_s=self.target_track.age_s(now),
            position_m=own[0],
            mocap_timeout_s=c.safety.mocap_timeout_s,
            target_timeout_s=c.safety.target_timeout_s,
            fence=self.control.fence,
        )
        if verdict.failsafe:
            self.trip_failsafe(verdict.failsafe)
            return
        self.target_lost = verdict.target_lost
        sp = self.control.step(
            now, own[0], own[2], own[1], None if tgt is None else tgt[0], not verdict.target_lost, self.plan
        )
        bad = setpoint_is_sane(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust_norm, c.safety.max_tilt_deg)
        if bad:
            self.trip_failsafe(f"refused to send setpoint: {bad}")
            return
        with self.send_lock:
            if not self.commanding:
                return
            try:
                self.link.send_attitude(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust_norm)
            except Exception as exc:
                self.link.setpoint_errors += 1
                if self.link.setpoint_errors <= 3:
                    log.warning("setpoint not sent: %s", exc)
                return
        t_sent = time.monotonic()
        if recv is not None:
            self.timing.latencies_s.append(t_sent - recv)
        if tr.received_s is not None:  # arrival of the newest own sample the setpoint used
            self.timing.data_age_s.append(t_sent - tr.received_s)
        self.last_setpoint = sp
        # Encoding happens on the event loop (see _drain_setpoint_log): the tick only appends.
        self._sp_log.append((time.time_ns(), sp, self.control.phase))

    # ------------------------------------------------------------------------------------------
    # safety thread

    def _safety_thread(self) -> None:
        self._raise_to_control_priority("safety")  # the watchdog must not wait behind what it watches
        while not self.stop_event.is_set():
            now = time.monotonic()
            if self.commanding and self.watchdog.stalled(now):
                gap = self.watchdog.gap_s(now)
                self.trip_failsafe(
                    f"control loop stalled: no tick for {gap:.3f} s "
                    f"(budget {self.cfg.safety.loop_budget_s:g} s)"
                )
            try:
                reason, action, t_trip = self.failsafe_queue.get(timeout=0.01)
            except queue.Empty:
                continue
            done = self.link.failsafe_sync(action) if self._connected else "not connected"
            dt = time.monotonic() - t_trip
            log.error("vehicle %d failsafe carried out in %.3f s: %s", self.vid, dt, done)
            self._flog(
                "/events",
                {"event": "failsafe_done", "reason": reason, "action": action, "done": done, "latency_s": dt},
            )

    # ------------------------------------------------------------------------------------------
    # Zenoh inputs (event loop)

    def _poll_target_mocap(self) -> None:
        item = self._target_slot.take()
        if item is not None:
            self._on_target(self.cfg.mocap_target_key, *item)

    def _on_target(self, key: str, payload: bytes, recv_s: float) -> None:
        try:
            stamp_s, _, p, q = decode_pose_values(payload)
        except Exception as exc:
            self.drop(key, str(exc))
            return
        if not self.target_track.update(stamp_s, p, q, recv_s):
            if self.target_track.last_reject != "repeat":
                self.drop(key, self.target_track.last_reject)
        else:
            self._flog_every("/mocap/target", 4, {"stamp_s": stamp_s, "position_m": list(p)})

    def _on_peer_state(self, key: str, payload: bytes, recv_s: float) -> None:
        try:
            vid = wire.vehicle_id_from_key(key)
            st = wire.decode_state(payload)
        except Exception as exc:
            self.drop(key, str(exc))
            return
        if vid == self.vid:
            return
        if st.vehicle_id != vid:
            self.drop(key, f"state of vehicle {st.vehicle_id} published on the key of vehicle {vid}")
            return
        if self.peers.update_state(vid, st.position_m, st.in_air, st.mission_state, recv_s):
            self._flog_every(
                "/peers",
                3,
                {
                    "vehicle_id": vid,
                    "position_m": st.position_m.tolist(),
                    "in_air": st.in_air,
                    "mission_state": st.mission_state,
                },
                key=f"peer{vid}",
            )

    def _on_peer_alive(self, key: str, alive: bool) -> None:
        try:
            vid = wire.vehicle_id_from_key(key)
        except DecodeError as exc:
            self.drop(key, str(exc))
            return
        if vid != self.vid and self.peers.set_alive(vid, alive, time.monotonic()):
            log.info("vehicle %d: peer %d liveliness %s", self.vid, vid, "up" if alive else "gone")
            self._flog("/peers", {"vehicle_id": vid, "alive": alive})

    def _on_command(self, key: str, payload: bytes, recv_s: float) -> None:
        try:
            cmd = wire.decode_command(payload)
        except Exception as exc:
            self.drop(key, str(exc))
            return
        ident = (cmd.sender, cmd.seq, cmd.command)
        if ident in self._seen_cmds:
            return  # a repeat of one we have (ctl sends each command a few times)
        self._seen_cmds.append(ident)
        log.info("vehicle %d: command %s from %s (seq %d)", self.vid, cmd.command, cmd.sender, cmd.seq)
        self._flog(
            "/events", {"event": "command", "command": cmd.command, "sender": cmd.sender, "seq": cmd.seq}
        )
        self.handle_command(cmd.command)

    def _on_debug(self, key: str, payload: bytes, recv_s: float) -> None:
        try:
            obj = json.loads(bytes(payload).decode("utf-8"))
            if not isinstance(obj, dict) or obj.get("command") != "debug_stall":
                raise ValueError('expected {"command": "debug_stall", "seconds": S}')
            secs = obj.get("seconds")
            if isinstance(secs, bool) or not isinstance(secs, int | float) or not 0 < secs <= 10:
                raise ValueError(f"seconds must be a number in (0, 10], got {secs!r}")
        except Exception as exc:
            self.drop(key, str(exc))
            return
        if not self.cfg.allow_stall:
            self.drop(key, "debug_stall refused: debug.allow_stall is false")
            return
        self.stall_request_s = float(secs)

    def handle_command(self, command: str) -> None:
        """Queue an operator command (already de-duplicated) for the supervisor's next step; what
        it does in each state is the supervisor's table (docs/mission-states.md)."""
        if command not in sv.COMMANDS:
            self.error(f"unknown command {command!r} ignored")
            return
        self._commands.append(command)

    # ------------------------------------------------------------------------------------------
    # planner and state publisher (event loop)

    async def _planner_task(self) -> None:
        period = 1.0 / self.cfg.planner.rate_hz
        loop = asyncio.get_running_loop()
        from concurrent.futures import ThreadPoolExecutor

        ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flightd-planner")
        # Absolute deadlines: the planner advances the circle by circling_rate * period per step
        # (eq. 23), so a loop that slips 1 ms per step (sleep(period - elapsed) does) circles 2 %
        # slow at 20 Hz.
        next_t = time.monotonic()
        try:
            while not self.stop_event.is_set():
                t0 = time.monotonic()
                next_t += period
                if t0 - next_t > period:
                    next_t = t0 + period  # fell a whole step behind (a stall): resume, no burst
                for ev in self.peers.refresh(t0):
                    self.error(ev)
                if self.mission.state in (ms.TRACK, ms.TAKEOFF, ms.HOLD):
                    try:
                        await loop.run_in_executor(ex, self._plan_once, t0)
                    except Exception as exc:
                        self.error(f"planner failed: {type(exc).__name__}: {exc}")
                await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        finally:
            ex.shutdown(wait=False)

    def _plan_once(self, now: float) -> None:
        # One snapshot of each track: the control thread replaces them while this runs on the
        # planner's thread, and position and velocity must come from the same sample.
        own_snap, tgt_snap = self.self_track.snapshot, self.target_track.snapshot
        if own_snap is None or tgt_snap is None:
            return
        if not self.target_track.fresh(now, self.cfg.safety.target_timeout_s):
            return
        tgt_p, tgt_v = np.array(tgt_snap[0]), np.array(tgt_snap[2])
        active = self.peers.active(now)
        avoided = self.peers.avoided(now)
        peers_xyz = {v: p for v, p in active.items()}
        obstacles = [p[:2] for p in avoided.values()]
        own = np.array(own_snap[0])
        own_from = "measured"
        prev = self.plan
        pc = self.cfg.planner
        if (
            pc.own_position == "reference"
            and not self._planner_leash
            and prev is not None
            and self.mission.state == ms.TRACK
            and now - prev.t_s <= 3.0 / pc.rate_hz
            and float(np.linalg.norm(prev.p_d_m[:2] - own[:2])) <= pc.reanchor_distance_m
        ):
            # Plan from the last reference, not from the lagging vehicle: with f = |.| the PSO
            # steps are bang-bang, and the vehicle's lag inside that loop makes a radial limit cycle.
            own = np.array([prev.p_d_m[0], prev.p_d_m[1], own[2]])
            own_from = "reference"
        t0 = time.perf_counter()
        own_v = np.array(own_snap[2]) if self._planner_leash else None
        kw = {"own_v_m_s": own_v} if own_v is not None else {}
        out = self._planner.plan(own, tgt_p, peers_xyz, obstacles_xy=obstacles, target_v_m_s=tgt_v, **kw)
        dt = time.perf_counter() - t0
        p_d = np.asarray(out.p_d_m, dtype=float)
        v_d = np.asarray(out.v_d_m_s, dtype=float)
        if not (np.all(np.isfinite(p_d)) and np.all(np.isfinite(v_d)) and math.isfinite(out.yaw_rad)):
            self.error("planner produced a non-finite reference: ignored")
            return
        self.plan = Plan(p_d, v_d, float(out.yaw_rad), time.monotonic())
        self._flog(
            "/planner",
            {
                "p_d_m": p_d.tolist(),
                "v_d_m_s": v_d.tolist(),
                "yaw_rad": float(out.yaw_rad),
                "cost": float(getattr(out, "cost", math.nan)),
                "n": 1 + len(active),
                "peers": sorted(active),
                "avoided": sorted(avoided),
                "plan_s": dt,
                # what the planner was given for itself (it plans from its own reference chain
                # when it has the leash; else the daemon substituted the last reference)
                "own_m": own.tolist(),
                "own_from": own_from,
                "own_v_m_s": None if own_v is None else own_v.tolist(),
            },
        )

    def state_message(self, now: float) -> wire.VehicleState:
        tr = self.self_track
        tel = self.link.telemetry
        sp = self.last_setpoint if self.commanding else None
        active = self.peers.active(now)
        healthy = (
            tr.fresh(now, self.cfg.safety.mocap_timeout_s) and self._connected and not self.failsafe_tripped
        )
        return wire.VehicleState(
            vehicle_id=self.vid,
            stamp_s=time.time(),
            mission_state=self.mission.state,
            position_m=tr.position_m if tr.position_m is not None else np.zeros(3),
            velocity_m_s=tr.velocity_m_s,
            q=tr.q if tr.q is not None else np.array([1.0, 0.0, 0.0, 0.0]),
            reference_m=None if sp is None else sp.reference_m,
            yaw_ref_rad=None if sp is None else sp.yaw_ref_rad,
            flight_mode=tel.flight_mode,
            armed=tel.armed,
            in_air=tel.in_air,
            healthy=bool(healthy),
            last_error=self.last_error,
            drops=dict(self.drops),
            formation_slot=formation_slot(self.vid, active) if self.mission.state in ms.FLYING else None,
            target_lost=bool(self.target_lost),
            peers_active=tuple(active),
            peers_avoided=tuple(self.peers.avoided(now)),
        )

    def _drain_setpoint_log(self) -> None:
        fl = self.flight_log
        while self._sp_log:
            t_ns, sp, phase = self._sp_log.popleft()
            if fl is None:
                continue
            self._flog_at(
                "/setpoint",
                t_ns,
                {
                    "roll_deg": sp.roll_deg,
                    "pitch_deg": sp.pitch_deg,
                    "yaw_deg": sp.yaw_deg,
                    "thrust_norm": sp.thrust_norm,
                    "reference_m": list(sp.reference_m),
                    "velocity_ref_m_s": list(sp.velocity_ref_m_s),
                    "yaw_ref_rad": sp.yaw_ref_rad,
                    "force_n": list(sp.force_n),
                    "phase": phase,
                    "note": sp.note,
                },
            )

    def _flog_every(self, topic: str, every: int, rec: dict, key: str = "") -> None:
        """Log one message in ``every`` (high-rate inputs are downsampled in the flight log)."""
        k = key or topic
        n = self._log_decimate.get(k, 0)
        self._log_decimate[k] = n + 1
        if n % every == 0:
            self._flog(topic, rec)

    def _boost_zenoh_threads(self) -> None:
        """With a real-time control thread, Zenoh's threads run one above it: own mocap comes
        through them and their work per sample is tiny, so they preempt a tick rather than make
        the next tick's sample late (measured: 25 % of samples missed their window at one below,
        14 % at one above). New threads (a link per peer) are picked up on the next call, ~1 Hz."""
        prio = self.cfg.control.realtime_priority
        if prio <= 0 or self._zenoh_rt_refused:
            return
        try:
            names = rtsched.boost_zenoh_threads(min(99, prio + 1), self._zenoh_rt_tids)
        except rtsched.RealtimeError as exc:
            self._zenoh_rt_refused = True
            log.warning("vehicle %d: Zenoh threads stay at normal priority: %s", self.vid, exc)
            return
        if names:
            log.info("vehicle %d: SCHED_FIFO %d for Zenoh threads %s", self.vid, min(99, prio + 1), names)

    async def _publisher_task(self) -> None:
        period = 1.0 / self.cfg.state_publish_rate_hz
        pub = self.bus.publisher(wire.state_key(self.vid), realtime=True)
        n = 0
        while not self.stop_event.is_set():
            t0 = time.monotonic()
            try:
                self._drain_setpoint_log()
                msg = self.state_message(t0)
                pub.put(wire.encode_state(msg))
                n += 1
                if n % int(self.cfg.state_publish_rate_hz) == 1:
                    self._boost_zenoh_threads()
                if n % 5 == 0:
                    self._flog(
                        "/state",
                        {
                            "mission_state": msg.mission_state,
                            "position_m": msg.position_m.tolist(),
                            "velocity_m_s": msg.velocity_m_s.tolist(),
                            "flight_mode": msg.flight_mode,
                            "armed": msg.armed,
                            "in_air": msg.in_air,
                            "drops": msg.drops,
                            "target_lost": self.target_lost,
                            "peers": self.peers.summary(t0),
                            "last_error": msg.last_error,
                        },
                    )
                if n % int(self.cfg.state_publish_rate_hz) == 0:
                    self._flog("/timing", self.timing_summary())
            except Exception as exc:
                log.exception("state publish failed: %s", exc)
            await asyncio.sleep(max(0.0, period - (time.monotonic() - t0)))

    # ------------------------------------------------------------------------------------------
    # supervisor (event loop)

    async def _wait(self, pred, timeout_s: float, step_s: float = 0.02) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred():
                return True
            if self.stop_event.is_set():
                return False
            await asyncio.sleep(step_s)
        return bool(pred())

    async def _connect(self) -> bool:
        while not self.shutdown_requested:
            log.info("vehicle %d: connecting to %s", self.vid, self.cfg.mavlink_url)
            try:
                ok = await self.link.connect(self.cfg.connect_timeout_s)
            except Exception as exc:
                self.error(f"MAVSDK connection {self.cfg.mavlink_url} failed: {exc}")
                return False
            if ok:
                break
            self.error(
                f"no autopilot on {self.cfg.mavlink_url} within {self.cfg.connect_timeout_s:g} s, retrying"
            )
            await self.link.close()
            self.link = AutopilotLink(
                self.cfg.mavlink_url, self.vid, self.cfg.autopilot, self.cfg.ardupilot.guided_mode
            )
        if self.shutdown_requested:
            return False
        # Let the first telemetry arrive before judging armed / in air.
        tel = self.link.telemetry
        await self._wait(lambda: tel.heartbeat_s is not None and tel.landed_state != "UNKNOWN", 5.0)
        self._connected = True
        if self.notifier is not None:
            self.notifier.ready(f"vehicle {self.vid}: connected")
        return True

    async def _supervise(self) -> None:
        """Connect, then step the supervisor (flightd/vehicle/supervisor.py) until it exits."""
        if not await self._connect():
            return
        runner = mx.MissionRunner(_SupervisorPort(self), mx.supervisor_params(self.cfg))
        await runner.run()

    def _rotate_flight_log(self) -> None:
        """One flight log file per flight: open the next one now, close the old one off the loop."""
        if not self.cfg.flight_log:
            return
        self._drain_setpoint_log()
        old = self.flight_log
        self._flight_no += 1
        self._open_flight_log()
        if old is not None:
            asyncio.get_running_loop().run_in_executor(None, old.close)

    # ------------------------------------------------------------------------------------------
    # main

    def request_shutdown(self, signame: str) -> None:
        if self.shutdown_requested:
            log.warning("vehicle %d: second %s: exiting now", self.vid, signame)
            self.stop_event.set()
            return
        airborne = self.mission.commanding or self.mission.state == ms.ARM
        log.info(
            "vehicle %d: %s received: shutting down (%s)",
            self.vid,
            signame,
            "landing first" if airborne else "not commanding: exiting at once",
        )
        # The supervisor decides what a shutdown means in its state; before it steps (still
        # connecting) there is nothing to decide.
        self.shutdown_requested = True
        if self.mission.state == ms.CONNECT:
            self.stop_event.set()
        if self.notifier is not None:
            self.notifier.stopping(f"vehicle {self.vid}: {signame}, state {self.mission.state}")

    async def run(self) -> int:
        from flightd.io.bus import Bus, zenoh_config

        c = self.cfg
        self.loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            self.loop.add_signal_handler(sig, self.request_shutdown, signal.Signals(sig).name)
        try:
            # the control thread must get the GIL within its slack
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        except Exception:
            pass
        zcfg = zenoh_config(
            c.zenoh.mode,
            c.zenoh.listen,
            c.zenoh.connect,
            c.zenoh.multicast,
            c.zenoh.config_file,
            extra_json5={"transport/link/tx/lease": "3000"},
        )
        self.bus = await self.loop.run_in_executor(None, Bus.open, zcfg)
        self._open_flight_log()
        try:
            from flightd.planning.surround import SurroundPlanner

            params = make_planner_params(c)
            self._planner = SurroundPlanner(params, self.vid)
            # A planner with its own reference leash (and own-velocity lookahead) does the
            # plan-from-the-reference itself; otherwise the daemon substitutes p_i (below).
            self._planner_leash = hasattr(params, "reference_leash_m")
        except Exception as exc:
            log.error("planner unavailable (%s): the vehicle can take off, hold and land but not track", exc)
            self._planner = None
        self.bus.declare_liveliness(wire.alive_key(self.vid))
        # Own mocap goes straight from Zenoh's thread to the control thread (no event-loop hop).
        self.bus.session.declare_subscriber(c.mocap_self_key, self._self_slot.on_sample)
        # The target too: taken by the control thread each tick (no 120 Hz wake-ups of the loop).
        self.bus.session.declare_subscriber(c.mocap_target_key, self._target_slot.on_sample)
        for p in c.peers:
            self.bus.subscribe_latest(wire.state_key(p), self._on_peer_state)
        self.bus.subscribe_liveliness(wire.alive_key_expr(), self._on_peer_alive, history=True)
        self.bus.subscribe_latest(wire.command_key(self.vid), self._on_command)
        self.bus.subscribe_latest(wire.command_key(wire.ALL_VEHICLES), self._on_command)
        self.bus.subscribe_latest(debug_key(self.vid), self._on_debug)
        threads = [
            threading.Thread(target=self._control_thread, name="flightd-control", daemon=True),
            threading.Thread(target=self._safety_thread, name="flightd-safety", daemon=True),
        ]
        for t in threads:
            t.start()
        tasks = [asyncio.create_task(self._publisher_task(), name="publisher")]
        if self._planner is not None:
            tasks.append(asyncio.create_task(self._planner_task(), name="planner"))
        sup = asyncio.create_task(self._supervise(), name="supervisor")
        stopper = asyncio.create_task(self._wait_stop(), name="stop")
        try:
            await asyncio.wait([sup, stopper], return_when=asyncio.FIRST_COMPLETED)
            if sup.done() and sup.exception() is not None:
                log.error("supervisor failed: %r", sup.exception())
                self.exit_code = 1
                if self.mission.commanding:
                    self.trip_failsafe(f"supervisor crashed: {sup.exception()}")
                    await asyncio.sleep(0.5)
        finally:
            summary = self.timing_summary()
            log.info(
                "vehicle %d timing: %s",
                self.vid,
                json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in summary.items()}),
            )
            self.stop_event.set()
            for t in [*tasks, sup, stopper]:
                t.cancel()
            await asyncio.gather(*tasks, sup, stopper, return_exceptions=True)
            for t in threads:
                t.join(timeout=2.0)
            self.stop_commanding()
            if self.flight_log is not None:
                self._drain_setpoint_log()
                self._flog("/timing", summary)
                try:
                    self.flight_log.close()
                except Exception as exc:
                    log.error("closing the flight log: %s", exc)
            await self.link.close()
            self.bus.close()
            if self.notifier is not None:
                self.notifier.stopping(f"vehicle {self.vid}: exited")
        log.info("vehicle %d: exit %d in state %s", self.vid, self.exit_code, self.mission.state)
        return self.exit_code

    async def _wait_stop(self) -> None:
        while not self.stop_event.is_set():
            await asyncio.sleep(0.05)
        # the second signal: leave now, whatever the state (a dead control thread stays an error)
        if not self.control_died:
            self.exit_code = 0

    def _open_flight_log(self) -> None:
        c = self.cfg
        if not c.flight_log:
            return
        try:
            factory = self._flight_log_factory
            if factory is None:
                from flightd.io.flightlog import FlightLog as factory
            os.makedirs(c.log_dir, exist_ok=True)
            # One file per flight (a new one at each arming); 00 covers start-up on the ground.
            name = time.strftime(f"flight-uav{self.vid}-%Y%m%dT%H%M%S", time.gmtime())
            name += f"-{self._flight_no:02d}.mcap"
            self.flight_log = factory(os.path.join(c.log_dir, name))
            log.info("vehicle %d: flight log %s", self.vid, os.path.join(c.log_dir, name))
        except Exception as exc:
            log.error("flight log not available (%s): flying without one", exc)
            self.flight_log = None


class _SupervisorPort:
    """The daemon's side of :class:`flightd.vehicle.mission_exec.MissionPort`, on the event loop."""

    def __init__(self, d: Daemon):
        self.d = d

    # -- reads
    def connected(self) -> bool:
        return self.d._connected

    def telemetry(self) -> mx.Telemetry:
        tel = self.d.link.telemetry
        return mx.Telemetry(
            armed=tel.armed,
            in_air=tel.in_air,
            armable=tel.armable,
            offboard_mode=tel.offboard(self.d.cfg.autopilot),
            flight_mode=tel.flight_mode,
            heartbeat_s=tel.heartbeat_s,
        )

    def track_ages_s(self, now_s: float) -> tuple[float, float]:
        return self.d.self_track.age_s(now_s), self.d.target_track.age_s(now_s)

    def own_position_m(self):
        snap = self.d.self_track.snapshot
        return None if snap is None else snap[0]

    def fence_violation(self, p_m) -> str:
        fence = self.d.control.fence
        return "" if fence.contains(p_m) else fence.violation(p_m)

    def link_counters(self) -> tuple[int, int]:
        return self.d.link.mocap_forwarded, self.d.link.setpoints_sent

    def offboard_plugin_active(self) -> bool:
        return self.d.link.offboard_active()

    def control_status(self) -> tuple[bool, bool]:
        p = self.own_position_m()
        return (p is not None and self.d.control.takeoff_done(p)), bool(self.d.control.touchdown)

    def failsafe_reason(self) -> str | None:
        return (self.d.failsafe_reason or "failsafe") if self.d.failsafe_tripped else None

    def loop_stalled(self, now_s: float) -> bool:
        return self.d.watchdog.stalled(now_s)

    def control_died(self) -> bool:
        return self.d.control_died

    def peer_lost(self, now_s: float) -> bool:
        return bool(self.d.peers.avoided(now_s))

    def shutdown_requested(self) -> bool:
        return self.d.shutdown_requested

    def take_command(self) -> str | None:
        return self.d._commands.popleft() if self.d._commands else None

    # -- the commanding gate and the control thread
    def start_commanding(self) -> None:
        self.d.start_commanding()

    def stop_commanding(self) -> None:
        self.d.stop_commanding()

    def trip_failsafe(self, reason: str, action: str) -> None:
        self.d.trip_failsafe(reason, action=action)

    def clear_failsafe(self) -> None:
        with self.d.send_lock:
            self.d.failsafe_tripped = False

    def release_control(self, reason: str) -> None:
        self.d.stop_commanding()
        try:
            self.d.link.release_offboard()
        except Exception as exc:  # must not keep us from going passive
            log.error("releasing the offboard plugin failed: %s", exc)

    def set_phase(self, phase: str, ground_z_m: float | None) -> None:
        self.d.set_phase(phase, ground_z_m)

    # -- the autopilot link
    async def arm(self) -> None:
        await self.d.link.arm()

    async def disarm(self) -> None:
        await self.d.link.disarm()

    async def start_offboard(self) -> None:
        await self.d.link.start_offboard()

    async def stop_offboard(self) -> None:
        await self.d.link.stop_offboard()

    # -- outputs
    def enter(self, state: str, reason: str) -> None:
        m = self.d.mission
        if m.state == state:  # the fast path may have moved it to FAILSAFE already
            return
        if not m.can(state):  # only after the fast path moved it; the supervisor follows next
            log.warning("vehicle %d: mission %s -> %s not taken (%s)", self.d.vid, m.state, state, reason)
            return
        m.to(state, reason)

    def error(self, text: str) -> None:
        self.d.error(text)

    def rotate_flight_log(self) -> None:
        self.d._rotate_flight_log()


def setup_logging(level: str) -> None:
    """One line per event, no timestamps when journald adds its own."""
    fmt = (
        "%(levelname)s %(name)s: %(message)s"
        if os.environ.get("JOURNAL_STREAM")
        else "%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO), format=fmt, stream=sys.stderr, force=True
    )


def run_daemon(cfg: VehicleConfig) -> int:
    """Entry point of ``flightd run`` after the config has been validated."""
    from flightd.io.notify import Notifier

    setup_logging(cfg.log_level)
    prio = cfg.control.realtime_priority
    if prio > 0:
        # Every thread of the process real-time, not only the control thread: they all share one
        # GIL, and a normal-priority thread holding it while preempted by other processes'
        # real-time threads stalls the control thread behind it (priority inversion; measured
        # with 4 daemons on 2 cores: own-mocap latency p99 9.4 ms -> 1.9 ms). Threads started
        # from here on (Zenoh, MAVSDK, the executor) inherit this base priority; the control
        # and safety threads raise themselves to control.realtime_priority, Zenoh's one above.
        try:
            rtsched.fifo_process(base_priority(prio))
            log.info(
                "vehicle %d: SCHED_FIFO %d for the process's threads", cfg.vehicle_id, base_priority(prio)
            )
        except rtsched.RealtimeError as exc:
            log.warning("vehicle %d: %s: running at normal priority", cfg.vehicle_id, exc)
    # A thread waiting for the GIL gets it after at most this long (CPython's default is 5 ms).
    # The control thread and Zenoh's callback thread (own mocap) must not queue behind the event
    # loop for 5 ms: that alone is the whole latency budget.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    notifier = Notifier.from_env()
    daemon = Daemon(cfg, notifier)
    return asyncio.run(daemon.run())
