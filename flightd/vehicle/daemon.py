"""``flightd run``: one vehicle's daemon, wired from its parts. Zenoh in, planner and bounded
control, MAVSDK out.

This module runs on the event loop (main thread, asyncio): it builds the parts, opens Zenoh,
declares the subscriptions, starts the threads and tasks, carries out the mission supervisor's
decisions and shuts down. The parts, each owning its state and its thread:

- :mod:`flightd.vehicle.control_loop`: the control thread (``flightd-control``), mocap in to
  setpoint out at the control rate; the only writer of the mocap tracks.
- :mod:`flightd.vehicle.gate`: the commanding gate (``send_lock``, on/off, the failsafe) and
  the safety thread (``flightd-safety``): the loop watchdog and the blocking failsafe calls.
- :mod:`flightd.vehicle.inputs`: Zenoh handlers and decoding (Zenoh's thread, the event loop).
- :mod:`flightd.vehicle.outputs`: the state publisher and the flight log (the event loop).
- :mod:`flightd.vehicle.planner_loop`: the planner's thread (``flightd-planner``), timed by
  itself; it and the event loop apply the queued peer states under :attr:`Daemon.peer_lock`.

Stopping commanding is always done through the gate (:meth:`~flightd.vehicle.gate.Gate.stop`,
:meth:`~flightd.vehicle.gate.Gate.trip`), which clears it under its lock first; every setpoint
is sent under the same lock after checking it, so once a failsafe or a pilot takeover has
cleared it no setpoint of ours leaves again.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable

from flightd.config import VehicleConfig
from flightd.io import rtsched, wire
from flightd.io.autopilot import AutopilotLink, is_offboard_mode
from flightd.vehicle import control_step as cs
from flightd.vehicle import mission as ms
from flightd.vehicle import mission_exec as mx
from flightd.vehicle import supervisor as sv
from flightd.vehicle.control_loop import ControlLoop
from flightd.vehicle.gate import Gate, slice_whole_process
from flightd.vehicle.inputs import Inputs, debug_key
from flightd.vehicle.outputs import FlightRecorder, StatePublisher, Status
from flightd.vehicle.planner_loop import PlannerLoop, make_planner

log = logging.getLogger("flightd.daemon")

__all__ = ["Daemon", "base_priority", "debug_key", "run_daemon", "setup_logging"]

#: ms, the Zenoh link lease: a silent peer counts as gone this long after its last keep-alive
PEER_LEASE_MS = 1500

#: CPython GIL switch interval of a daemon process (s); see run_daemon
GIL_SWITCH_INTERVAL_S = 0.0005

#: allocations (net, of container objects) between two young-generation collections; CPython's
#: default is 700. Fewer collections of the young objects the tick and the decoders make; the
#: older generations keep CPython's ratios.
GC_GEN0_THRESHOLD = 5000


def base_priority(control_priority: int) -> int:
    """SCHED_FIFO priority of the daemon's other threads under ``control.realtime_priority``."""
    return max(1, int(control_priority) - 10)


class StopEvent(threading.Event):
    """The daemon's stop: a :class:`threading.Event` that also runs hooks when it is set (any
    thread), so that whoever waits for it is woken by the stop rather than polling it."""

    def __init__(self):
        super().__init__()
        self._hooks: list[Callable[[], None]] = []

    def on_set(self, hook: Callable[[], None]) -> None:
        """Run ``hook()`` (quick, any thread) whenever :meth:`set` is called."""
        self._hooks.append(hook)

    def set(self) -> None:
        super().set()
        for hook in list(self._hooks):
            try:
                hook()
            except Exception:  # a hook must not keep the stop from the others
                log.debug("stop hook failed", exc_info=True)


class Daemon:
    """One vehicle. ``run()`` returns the process exit status."""

    def __init__(self, cfg: VehicleConfig, notifier=None, flight_log_factory=None):
        self.cfg = cfg
        self.vid = cfg.vehicle_id
        self.notifier = notifier
        self.mission = ms.Mission(self.vid)
        self.mission.hooks.append(self._on_transition)
        self.last_error = ""
        self.exit_code = 0
        self.control_died = False
        self.stop_event = StopEvent()
        #: set once the autopilot is connected (the control loop forwards mocap from then on)
        self.link_up = threading.Event()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.bus = None
        #: operator commands, de-duplicated, for the supervisor to take one per step
        self._commands: deque[str] = deque(maxlen=16)
        self.shutdown_requested = False
        #: held by whoever applies the queued peer states or the lost-peer rules (the event loop,
        #: the planner's thread): the peer table, its gate and their counters are one thread's at
        #: a time
        self.peer_lock = threading.Lock()

        # the parts
        self.recorder = FlightRecorder(cfg, flight_log_factory)
        self.gate = Gate(
            cfg,
            link=None,
            link_up=self.link_up,
            stop_event=self.stop_event,
            on_trip=self._on_trip,
            log_event=lambda rec: self.recorder.log("/events", rec),
        )
        self.stop_event.on_set(self.gate.wake)  # the safety thread may sleep until a deadline
        self.inputs = Inputs(
            cfg,
            on_command=self.handle_command,
            on_stall=lambda s: self.control_loop.request_stall(s),
            log_record=self.recorder.log,
            log_every=self.recorder.log_every,
        )
        self.control_loop = ControlLoop(
            cfg,
            gate=self.gate,
            own_mocap=self.inputs.own_mocap,
            target_mocap=self.inputs.target_mocap,
            drops=self.inputs.drops,
            recorder=self.recorder,
            link_up=self.link_up,
            stop_event=self.stop_event,
            notifier=notifier,
            on_death=self._on_control_death,
            report=self.error,
        )
        # the flight log's batches, too, go in the quiet slot after a tick
        self.recorder.wake_slot = self.control_loop.quiet_slot_s
        self.publisher = StatePublisher(
            cfg,
            self.recorder,
            control=self.control_loop,
            gate=self.gate,
            inputs=self.inputs,
            status=self._status,
            every_second=(ThreadHousekeeping(self.inputs.boost_zenoh_threads),),
            on_publish=self._note_published,
            take_peer_states=self.take_peer_states,
        )
        self.planner_loop: PlannerLoop | None = None
        self.link = AutopilotLink(cfg.mavlink_url, self.vid, cfg.autopilot, cfg.ardupilot.guided_mode)

    # What the supervisor reads of the control loop (read-only; the control thread writes them).

    @property
    def control(self) -> cs.ControlStep:
        return self.control_loop.step

    @property
    def self_track(self):
        return self.control_loop.self_track

    @property
    def target_track(self):
        return self.control_loop.target_track

    @property
    def link(self) -> AutopilotLink:
        """The autopilot link; replacing it (a reconnect) hands the new one to the parts."""
        return self._link

    @link.setter
    def link(self, link: AutopilotLink) -> None:
        self._link = link
        self.gate.link = link
        self.control_loop.link = link

    # ------------------------------------------------------------------------------------------
    # bookkeeping

    def timing_summary(self) -> dict:
        """The control loop's timing (see :func:`flightd.vehicle.timing.loop_summary`), the
        flight log's written / dropped records (:meth:`FlightRecorder.counters`), the garbage
        collections of each generation so far (``gc_collections``) and the scheduling the
        control and safety threads got (``scheduling``, :meth:`Gate.raise_thread`)."""
        return {
            **self.control_loop.timing_summary(),
            **self.recorder.counters(),
            "gc_collections": [st["collections"] for st in gc.get_stats()],
            "scheduling": dict(self.gate.scheduling),
        }

    def take_peer_states(self) -> None:
        """Apply the peer states queued so far (any thread; under :attr:`peer_lock`)."""
        with self.peer_lock:
            self.inputs.take_peer_states()

    def _note_published(self, stamp_s: float, payload: bytes) -> None:
        with self.peer_lock:  # the echo check reads what this appends, on the planner's thread
            self.inputs.note_published(stamp_s, payload)

    def error(self, text: str) -> None:
        self.last_error = text
        log.warning("vehicle %d: %s", self.vid, text)
        self.recorder.log("/events", {"event": "error", "text": text})

    def _status(self) -> Status:
        # a silent link is not a connected one: the published state shows the vehicle unhealthy
        connected = self.link_up.is_set() and not self.link.link_lost()
        return Status(self.mission.state, self.last_error, self.link.telemetry, connected)

    def _on_transition(self, tr: ms.Transition) -> None:
        if tr.new == ms.TRACK and tr.old == ms.TAKEOFF:
            # Report timing of the flight proper (the benchmark reads it at exit).
            self.control_loop.reset_timing()
        self.recorder.log(
            "/events", {"event": "transition", "from": tr.old, "to": tr.new, "reason": tr.reason}
        )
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
    # reports from the parts (any thread)

    def _on_trip(self, reason: str) -> None:
        """The gate tripped a failsafe (on the tripping thread): report it, and move the mission
        to failsafe on the event loop."""
        self.last_error = f"failsafe: {reason}"
        if self.loop is not None:
            try:
                self.loop.call_soon_threadsafe(self._enter_failsafe_state, reason)
            except RuntimeError:
                pass

    def _enter_failsafe_state(self, reason: str) -> None:
        self._to(ms.FAILSAFE, reason)
        self.recorder.log("/events", {"event": "failsafe", "reason": reason})

    def _on_control_death(self, why: str) -> None:
        """The control thread died (on that thread): exit status 1, and a failsafe when it was
        commanding."""
        self.control_died = True
        self.exit_code = 1
        self.last_error = why
        if self.gate.commanding:
            self.gate.trip(why)
        else:
            # Nothing to land: with no control loop the daemon can only exit (systemd restarts
            # it, and it comes up passive). stop_event is a threading.Event: safe from here.
            self.stop_event.set()

    # ------------------------------------------------------------------------------------------
    # commands (event loop)

    def handle_command(self, command: str) -> None:
        """Queue an operator command (already de-duplicated) for the supervisor's next step; what
        it does in each state is the supervisor's table (docs/mission-states.md)."""
        if command not in sv.COMMANDS:
            self.error(f"unknown command {command!r} ignored")
            return
        self._commands.append(command)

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
        self.link_up.set()
        if self.notifier is not None:
            self.notifier.ready(f"vehicle {self.vid}: connected")
        return True

    async def _supervise(self, connecting: asyncio.Task) -> None:
        """Once ``connecting`` (:meth:`_connect`) succeeded, step the supervisor
        (flightd/vehicle/supervisor.py) until it exits."""
        if not await connecting:
            return
        runner = mx.MissionRunner(_SupervisorPort(self), mx.supervisor_params(self.cfg))
        pub = self.publisher
        if math.isclose(pub.period_s, runner.period_s, rel_tol=1e-9):
            # the same period: its steps ride on the state publisher's wake-ups (in the quiet
            # slot after a tick), not on wake-ups of their own
            await runner.run(pub.add_job)
        else:
            await runner.run()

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

    # ------------------------------------------------------------------------------------------
    # main

    async def run(self) -> int:
        from flightd.io.bus import Bus, SampleQueue, zenoh_config

        c = self.cfg
        self.loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            self.loop.add_signal_handler(sig, self.request_shutdown, signal.Signals(sig).name)
        try:
            # the control thread must get the GIL within its slack
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        except Exception:
            pass
        # The flight log first (it records the connection's errors), then the autopilot: finding
        # it waits for its heartbeat (1 Hz on PX4 and ArduPilot), and the rest of the start-up
        # (Zenoh, the planner, the threads) runs meanwhile.
        self.recorder.open()
        connecting = asyncio.create_task(self._connect(), name="connect")
        zcfg = zenoh_config(
            c.zenoh.mode,
            c.zenoh.listen,
            c.zenoh.connect,
            c.zenoh.multicast,
            c.zenoh.config_file,
            # A peer killed outright is seen gone at once (its TCP links close); one cut off
            # silently when its links miss this lease (keep-alives every lease / 4): 1.5 s keeps
            # a lost peer's notice within 2 s.
            extra_json5={"transport/link/tx/lease": str(PEER_LEASE_MS)},
        )
        self.bus = await self.loop.run_in_executor(None, Bus.open, zcfg)
        planner, leash = make_planner(c)
        if planner is not None:
            self.planner_loop = PlannerLoop(
                c,
                planner,
                leash,
                control=self.control_loop,
                peers=self.inputs.peers,
                mission_state=lambda: self.mission.state,
                error=self.error,
                log_record=self.recorder.log,
                take_peer_states=self.inputs.take_peer_states,
                peer_lock=self.peer_lock,
                log_values=self.recorder.log_values,
            )
        inp = self.inputs
        self.bus.declare_liveliness(wire.alive_key(self.vid))
        # Own mocap and the target's go straight from Zenoh's receiving thread (real-time, one
        # above the control thread) to the control thread: no event-loop hop, no wake-ups of
        # the loop at the mocap rate, and no callback thread of the binding in between.
        self.bus.subscribe_direct(c.mocap_self_key, inp.own_mocap.slot.on_sample)
        self.bus.subscribe_direct(c.mocap_target_key, inp.target_mocap.slot.on_sample)
        # Peer states wait in one queue on Zenoh's thread until a reader of the peer table (the
        # state publisher, the planner, the supervisor) takes them: no wake-up of the loop each.
        inp.peer_queue = SampleQueue(inp.on_peer_state)
        for p in c.peers:
            self.bus.subscribe_queued(wire.state_key(p), inp.peer_queue)
        # our own key too: a state there that we did not publish is an impostor (counted)
        self.bus.subscribe_queued(wire.state_key(self.vid), inp.peer_queue)
        self.bus.subscribe_liveliness(wire.alive_key_expr(), inp.on_peer_alive, history=True)
        self.bus.subscribe_latest(wire.command_key(self.vid), inp.on_command)
        self.bus.subscribe_latest(wire.command_key(wire.ALL_VEHICLES), inp.on_command)
        self.bus.subscribe_latest(debug_key(self.vid), inp.on_debug)
        threads = [
            threading.Thread(target=self.control_loop.run, name="flightd-control", daemon=True),
            threading.Thread(target=self.gate.run_safety, name="flightd-safety", daemon=True),
        ]
        for t in threads:
            t.start()
        _settle_garbage_collector()
        state_pub = self.bus.publisher(wire.state_key(self.vid), realtime=True)
        tasks = [asyncio.create_task(self.publisher.run(state_pub, self.stop_event), name="publisher")]
        if self.planner_loop is not None:
            # its own thread, timed by itself: no event-loop wake-up per planner step
            planner = threading.Thread(
                target=self.planner_loop.run, args=(self.stop_event,), name="flightd-planner", daemon=True
            )
            planner.start()
            threads.append(planner)
        sup = asyncio.create_task(self._supervise(connecting), name="supervisor")
        stopper = asyncio.create_task(self._wait_stop(), name="stop")
        try:
            await asyncio.wait([sup, stopper], return_when=asyncio.FIRST_COMPLETED)
            if sup.done() and sup.exception() is not None:
                log.error("supervisor failed: %r", sup.exception())
                self.exit_code = 1
                if self.mission.commanding:
                    self.gate.trip(f"supervisor crashed: {sup.exception()}")
                    await asyncio.sleep(0.5)
        finally:
            summary = self.timing_summary()
            log.info(
                "vehicle %d timing: %s",
                self.vid,
                json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in summary.items()}),
            )
            self.stop_event.set()
            for t in [*tasks, connecting, sup, stopper]:
                t.cancel()
            await asyncio.gather(*tasks, connecting, sup, stopper, return_exceptions=True)
            for t in threads:
                t.join(timeout=2.0)
            self.gate.stop()
            self.recorder.close(summary)
            await self.link.close()
            self.bus.close()
            if self.notifier is not None:
                self.notifier.stopping(f"vehicle {self.vid}: exited")
        log.info("vehicle %d: exit %d in state %s", self.vid, self.exit_code, self.mission.state)
        return self.exit_code

    async def _wait_stop(self) -> None:
        stopped = asyncio.Event()
        loop = asyncio.get_running_loop()

        def wake() -> None:
            try:
                loop.call_soon_threadsafe(stopped.set)
            except RuntimeError:  # the loop is closed: nobody waits any more
                pass

        self.stop_event.on_set(wake)
        if not self.stop_event.is_set():
            await stopped.wait()
        # the second signal: leave now, whatever the state (a dead control thread stays an error)
        if not self.control_died:
            self.exit_code = 0
            # looked again after the write: the control thread may have died (and set 1) since
            # the first look, on its own thread, and its 1 must not be overwritten by this 0
            if self.control_died:
                self.exit_code = 1


def _settle_garbage_collector() -> None:
    """After start-up: collect once, then move everything alive (modules, the config, Zenoh,
    MAVSDK, numpy) out of the collector's sight (:func:`gc.freeze`), so a full collection does
    not walk all of it while the control thread waits for the GIL, and collect the young
    generation less often (:data:`GC_GEN0_THRESHOLD`)."""
    gc.collect()
    gc.freeze()
    _, gen1, gen2 = gc.get_threshold()
    gc.set_threshold(GC_GEN0_THRESHOLD, gen1, gen2)


class ThreadHousekeeping:
    """The once-a-second thread housekeeping (state publisher's slot, event loop): Zenoh's
    threads raised above the control thread (``boost()``, :meth:`Inputs.boost_zenoh_threads`)
    and the kernel names of the daemon's Python threads (``flightd-control``, ...) so that
    ``/proc``, ``top -H`` and the benchmark's CPU per thread tell them apart. Both read every
    thread's name from ``/proc``; they run only when the process has a thread it did not have
    at the last look (Zenoh and MAVSDK start threads lazily), which one directory listing tells."""

    def __init__(self, boost: Callable[[], None]):
        self._boost = boost
        self._seen: frozenset[str] = frozenset()

    def __call__(self) -> None:
        try:
            tids = frozenset(os.listdir("/proc/self/task"))
        except OSError:
            tids = None  # no /proc: nothing to boost or name
        if tids is not None and tids <= self._seen:
            return
        self._seen = tids or frozenset()
        self._boost()
        try:
            rtsched.name_os_threads()
        except Exception:  # diagnostics only: never a reason to stop publishing
            pass


class _SupervisorPort:
    """The daemon's side of :class:`flightd.vehicle.mission_exec.MissionPort`, on the event loop."""

    def __init__(self, d: Daemon):
        self.d = d

    # -- reads
    def connected(self) -> bool:
        return self.d.link_up.is_set()

    def telemetry(self) -> mx.Telemetry:
        tel = self.d.link.telemetry
        hb = tel.heartbeat  # one read: armed, the mode and their time from the same heartbeat
        return sv.sampled(  # mx.Telemetry(**...) without a setattr call per field
            mx.Telemetry,
            {
                "armed": hb is not None and hb.armed,
                "in_air": tel.in_air,
                "armable": tel.armable,
                "offboard_mode": hb is not None and is_offboard_mode(self.d.cfg.autopilot, hb.custom_mode),
                "flight_mode": "" if hb is None else hb.flight_mode,
                "heartbeat_s": None if hb is None else hb.received_s,
                "link_s": tel.link_s,
            },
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
        gate = self.d.gate
        return (gate.failsafe_reason or "failsafe") if gate.tripped else None

    def loop_stalled(self, now_s: float) -> bool:
        return self.d.gate.watchdog.stalled(now_s)

    def control_died(self) -> bool:
        return self.d.control_died

    def peer_lost(self, now_s: float) -> bool:
        self.d.take_peer_states()
        return bool(self.d.inputs.peers.avoided(now_s))

    def shutdown_requested(self) -> bool:
        return self.d.shutdown_requested

    def take_command(self) -> str | None:
        return self.d._commands.popleft() if self.d._commands else None

    def mocap_fault(self) -> tuple[str, bool]:
        return self.d.control_loop.mocap_verdict  # one read: the two of one tick

    # -- the commanding gate and the control thread
    def start_commanding(self) -> None:
        self.d.gate.start()

    def stop_commanding(self) -> None:
        self.d.gate.stop()

    def trip_failsafe(self, reason: str, action: str) -> None:
        self.d.gate.trip(reason, action=action)

    def clear_failsafe(self) -> None:
        self.d.gate.rearm()

    def release_control(self, reason: str) -> None:
        self.d.gate.stop()
        try:
            self.d.link.release_offboard()
        except Exception as exc:  # must not keep us from going passive
            log.error("releasing the offboard plugin failed: %s", exc)

    def set_phase(self, phase: str, ground_z_m: float | None) -> None:
        self.d.control_loop.set_phase(phase, ground_z_m)

    def accept_mocap(self) -> None:
        self.d.control_loop.accept_own_mocap()

    # -- the autopilot link
    async def arm(self) -> None:
        await self.d.link.arm()

    async def disarm(self) -> None:
        await self.d.link.disarm()

    async def start_offboard(self) -> None:
        await self.d.link.start_offboard()

    async def stop_offboard(self) -> None:
        await self.d.link.stop_offboard()

    async def read_offboard_loss(self) -> str:
        return await mx.read_offboard_loss(self.d.link, self.d.cfg)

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
        self.d.recorder.rotate()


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
    prio_ok = False
    if prio > 0:
        # Every thread of the process real-time, not only the control thread: they all share one
        # GIL, and a normal-priority thread holding it while preempted by other processes'
        # real-time threads stalls the control thread behind it (priority inversion; the effect
        # on the own-mocap latency is in benchmarks/RESULTS.md). Threads started
        # from here on (Zenoh, MAVSDK, the executor) inherit this base priority; the control
        # and safety threads raise themselves to control.realtime_priority, Zenoh's one above.
        try:
            rtsched.fifo_process(base_priority(prio))
            log.info(
                "vehicle %d: SCHED_FIFO %d for the process's threads", cfg.vehicle_id, base_priority(prio)
            )
            prio_ok = True
        except rtsched.RealtimeError as exc:
            log.warning("vehicle %d: %s: running at normal priority", cfg.vehicle_id, exc)
    if not prio_ok:
        slice_whole_process(cfg.control.slice_us, cfg.vehicle_id)  # normal priority: a short slice
    # A thread waiting for the GIL gets it after at most this long (CPython's default is 5 ms).
    # The control thread and Zenoh's callback thread (own mocap) must not queue behind the event
    # loop for 5 ms: that alone is the whole latency budget.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    notifier = Notifier.from_env()
    daemon = Daemon(cfg, notifier)
    return asyncio.run(daemon.run())
