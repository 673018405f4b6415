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
- :mod:`flightd.vehicle.planner_loop`: the planner task (the event loop and its worker thread).

Stopping commanding is always done through the gate (:meth:`~flightd.vehicle.gate.Gate.stop`,
:meth:`~flightd.vehicle.gate.Gate.trip`), which clears it under its lock first; every setpoint
is sent under the same lock after checking it, so once a failsafe or a pilot takeover has
cleared it no setpoint of ours leaves again.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import signal
import sys
import threading
import time

from flightd.config import VehicleConfig
from flightd.io import rtsched, wire
from flightd.io.autopilot import AutopilotError, AutopilotLink
from flightd.vehicle import control_step as cs
from flightd.vehicle import mission as ms
from flightd.vehicle.control_loop import ControlLoop
from flightd.vehicle.gate import Gate
from flightd.vehicle.inputs import Inputs, debug_key
from flightd.vehicle.outputs import FlightRecorder, StatePublisher, Status
from flightd.vehicle.planner_loop import PlannerLoop, make_planner

log = logging.getLogger("flightd.daemon")

__all__ = ["Daemon", "base_priority", "debug_key", "run_daemon", "setup_logging"]

#: CPython GIL switch interval of a daemon process (s); see run_daemon
GIL_SWITCH_INTERVAL_S = 0.0005


def base_priority(control_priority: int) -> int:
    """SCHED_FIFO priority of the daemon's other threads under ``control.realtime_priority``."""
    return max(1, int(control_priority) - 10)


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
        self.stop_event = threading.Event()
        #: set once the autopilot is connected (the control loop forwards mocap from then on)
        self.link_up = threading.Event()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.bus = None
        # the supervisor's decision flags
        self.start_requested = False
        self.autostart_pending = cfg.mission.autostart
        self.pending_command: str | None = None
        self.shutdown_requested = False
        self._ground_z_m = 0.0
        self._shutdown_s = math.inf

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
        )
        self.publisher = StatePublisher(
            cfg,
            self.recorder,
            control=self.control_loop,
            gate=self.gate,
            inputs=self.inputs,
            status=self._status,
            every_second=(self.inputs.boost_zenoh_threads,),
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
        """The control loop's timing (see :func:`flightd.vehicle.timing.loop_summary`)."""
        return self.control_loop.timing_summary()

    def error(self, text: str) -> None:
        self.last_error = text
        log.warning("vehicle %d: %s", self.vid, text)
        self.recorder.log("/events", {"event": "error", "text": text})

    def _status(self) -> Status:
        return Status(self.mission.state, self.last_error, self.link.telemetry, self.link_up.is_set())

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

    def go_passive(self, reason: str) -> None:
        """Someone else flies: stop sending, send no mode command (do not fight for control)."""
        self.gate.stop()
        try:
            self.link.release_offboard()
        except Exception as exc:  # must not keep us from going passive
            log.error("releasing the offboard plugin failed: %s", exc)
        self.error(f"passive: {reason}")
        self._to(ms.PASSIVE, reason)

    # ------------------------------------------------------------------------------------------
    # commands (event loop)

    def handle_command(self, command: str) -> None:
        st = self.mission.state
        if command == "start":
            if st in (ms.READY, ms.PREFLIGHT, ms.LANDED):
                self.start_requested = True
            elif st == ms.HOLD:
                self.control_loop.set_phase(cs.TRACK)
                self._to(ms.TRACK, "start command")
            else:
                self.error(f"start ignored in state {st}")
        elif command == "hold":
            if st in (ms.TRACK, ms.TAKEOFF):
                self.control_loop.set_phase(cs.HOLD)
                self._to(ms.HOLD, "hold command")
            else:
                self.error(f"hold ignored in state {st}")
        elif command == "land":
            self.start_requested = False
            if st in (ms.TAKEOFF, ms.TRACK, ms.HOLD):
                self.control_loop.set_phase(cs.LAND)
                self._to(ms.LAND, "land command")
            elif st in (ms.WARMUP, ms.OFFBOARD, ms.ARM):
                self.pending_command = "land"
        elif command == "abort":
            self.start_requested = False
            if self.mission.state in ms.COMMANDING or st == ms.ARM:
                self.gate.trip("abort command", action="land")
            else:
                self.error(f"abort in state {st}: nothing to abort")

    # ------------------------------------------------------------------------------------------
    # planner and state publisher (event loop)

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

    async def _supervise(self) -> None:
        c = self.cfg
        tel = self.link.telemetry
        if not await self._connect():
            return
        tel = self.link.telemetry
        if tel.armed or tel.in_air:
            self.autostart_pending = False
            self._to(ms.PASSIVE, "vehicle already armed or in the air at start-up: not taking control")
        else:
            self._to(ms.WAIT_MOCAP, "autopilot connected")
        offboard_seen_s = None
        touchdown_s = None
        last_disarm_s = -math.inf
        while True:
            await asyncio.sleep(0.04)
            now = time.monotonic()
            st = self.mission.state
            self_fresh = self.self_track.fresh(now, c.safety.mocap_timeout_s)
            target_fresh = self.target_track.fresh(now, c.safety.target_timeout_s)
            if self.shutdown_requested:
                if now - self._shutdown_s > c.mission.shutdown_timeout_s and not self.gate.tripped:
                    self.gate.trip("shutdown: landing did not finish in time", action="land")
                    await asyncio.sleep(0.5)
                    self._to(ms.SHUTDOWN, "shutdown timeout")
                    return
                if st in (ms.TAKEOFF, ms.TRACK, ms.HOLD):
                    self.control_loop.set_phase(cs.LAND)
                    self._to(ms.LAND, "shutdown requested")
                    continue
                if st in (ms.WARMUP, ms.OFFBOARD, ms.ARM):
                    self.gate.stop()
                    await self._try(self.link.disarm(), "disarm")
                    self._to(ms.SHUTDOWN, "shutdown on the ground")
                    return
                if st not in (ms.LAND, ms.DISARM):
                    self._to(ms.SHUTDOWN, "shutdown")
                    return
            if st == ms.WAIT_MOCAP:
                if self_fresh and target_fresh:
                    self._to(ms.FORWARD_MOCAP, "fresh mocap of self and target")
            elif st == ms.FORWARD_MOCAP:
                if not self_fresh:
                    self._to(ms.WAIT_MOCAP, "mocap of self lost")
                elif self.link.mocap_forwarded >= 15 or not c.mocap_forward:
                    self._to(ms.PREFLIGHT, f"{self.link.mocap_forwarded} poses forwarded to the autopilot")
            elif st in (ms.PREFLIGHT, ms.LANDED):
                problems = self._preflight_problems(now)
                if not problems:
                    self._to(ms.READY, "pre-flight checks passed") if st == ms.PREFLIGHT else self._to(
                        ms.PREFLIGHT, "landed, checking again"
                    )
                elif self.mission.time_in_state_s() > 2.0 and self.last_error != "pre-flight: " + problems:
                    self.error("pre-flight: " + problems)
            elif st == ms.READY:
                if not (self_fresh and target_fresh):
                    self._to(ms.WAIT_MOCAP, "mocap lost while ready")
                elif self.start_requested or self.autostart_pending:
                    why = "start command" if self.start_requested else "autostart"
                    self.start_requested = self.autostart_pending = False
                    await self._arm_and_warm_up(why)
            elif st == ms.WARMUP:
                if self.pending_command == "land":
                    self.pending_command = None
                    await self._abort_on_ground("land command during warm-up")
                elif (
                    self.mission.time_in_state_s() >= c.mission.setpoint_warmup_s
                    and self.link.setpoints_sent > 0
                ):
                    self._to(ms.OFFBOARD, f"{self.link.setpoints_sent} setpoints streamed")
                    try:
                        await self.link.start_offboard()
                    except AutopilotError as exc:
                        self.error(str(exc))
                        await self._abort_on_ground("offboard refused")
                        continue
                    offboard_seen_s = None
                elif not tel.armed and self.mission.time_in_state_s() > 1.0:
                    self.gate.stop()
                    self._to(ms.DISARM, "disarmed during warm-up")
            elif st == ms.OFFBOARD:
                if tel.offboard(c.autopilot):
                    offboard_seen_s = offboard_seen_s or now
                    self.control_loop.set_phase(cs.TAKEOFF, ground_z_m=self.ground_z_m)
                    self._to(ms.TAKEOFF, f"autopilot in {tel.flight_mode}")
                elif self.mission.time_in_state_s() > 5.0:
                    self.error(f"autopilot did not enter offboard (mode {tel.flight_mode})")
                    await self._abort_on_ground("offboard not confirmed")
            elif st in ms.FLYING:
                if not tel.offboard(c.autopilot):
                    if not self.gate.tripped:
                        self.go_passive(
                            f"autopilot left offboard (now {tel.flight_mode}): not fighting for control"
                        )
                    continue
                if not tel.armed and self.mission.time_in_state_s() > 1.0 and st != ms.LAND:
                    self.go_passive("vehicle disarmed by someone else")
                    continue
                if st == ms.TAKEOFF:
                    if self.mission.time_in_state_s() > (
                        c.formation.altitude_m / c.control.takeoff_rate_m_s
                    ) and self.control.takeoff_done(self.self_track.position_m):
                        self.control_loop.set_phase(cs.TRACK)
                        self._to(ms.TRACK, f"reached z_d = {c.formation.altitude_m:g} m")
                    elif (
                        self.mission.time_in_state_s()
                        > c.formation.altitude_m / c.control.takeoff_rate_m_s + 30
                    ):
                        self.error("take-off did not reach z_d in time: holding")
                        self.control_loop.set_phase(cs.HOLD)
                        self._to(ms.HOLD, "take-off timeout")
                elif st == ms.LAND:
                    if self.control.touchdown:
                        touchdown_s = touchdown_s or now
                        if not tel.in_air or now - touchdown_s > 2.0:
                            self._to(ms.DISARM, "touchdown")
                            touchdown_s = None
                            last_disarm_s = now
                            await self._try(self.link.disarm(), "disarm")
                    elif self.mission.time_in_state_s() > c.mission.land_timeout_s:
                        self.gate.trip("landing did not finish in time", action="land")
            elif st == ms.DISARM:
                if not tel.armed:
                    self.gate.stop()
                    self.control_loop.set_phase(cs.IDLE)
                    self._to(ms.LANDED, "disarmed")
                    if tel.offboard(c.autopilot):
                        # Leave offboard on the ground: MAVSDK would keep re-sending our last
                        # setpoint, and an autopilot left in offboard refuses the next arming.
                        await self._try(self.link.stop_offboard(), "offboard stop after landing")
                    if self.shutdown_requested:
                        self._to(ms.SHUTDOWN, "landed after shutdown request")
                        return
                elif now - last_disarm_s > 1.0:
                    if self.mission.time_in_state_s() > c.mission.disarm_timeout_s:
                        self.error("disarm not confirmed in time; still trying")
                    last_disarm_s = now
                    await self._try(self.link.disarm(), "disarm")
            elif st in (ms.FAILSAFE, ms.PASSIVE):
                if self.shutdown_requested:
                    self._to(ms.SHUTDOWN, "shutdown")
                    return
                if not tel.armed and not tel.in_air and self.mission.time_in_state_s() > 2.0:
                    self.gate.rearm()
                    self._to(ms.LANDED, "vehicle on the ground and disarmed")

    @property
    def ground_z_m(self) -> float:
        return self._ground_z_m

    def _preflight_problems(self, now: float) -> str:
        c, tel = self.cfg, self.link.telemetry
        out = []
        if not self.self_track.fresh(now, c.safety.mocap_timeout_s):
            out.append("mocap of self stale")
        elif not self.control.fence.contains(self.self_track.position_m):
            out.append(
                "vehicle outside the geofence: " + self.control.fence.violation(self.self_track.position_m)
            )
        if not self.target_track.fresh(now, c.safety.target_timeout_s):
            out.append("mocap of target stale")
        if tel.heartbeat_s is None or now - tel.heartbeat_s > 3.5:
            out.append("no autopilot heartbeat")
        if tel.armed:
            out.append("vehicle already armed")
        if tel.in_air:
            out.append("vehicle reports in air")
        if not tel.armable:
            out.append("autopilot not armable (pre-arm checks)")
        return "; ".join(out)

    async def _try(self, coro, what: str) -> bool:
        try:
            await coro
            return True
        except AutopilotError as exc:
            self.error(f"{what}: {exc}")
            return False

    async def _arm_and_warm_up(self, why: str) -> None:
        await self.recorder.rotate()
        self._to(ms.ARM, why)
        self._ground_z_m = float(self.self_track.position_m[2])
        self.gate.rearm()
        self.control_loop.set_phase(cs.IDLE, ground_z_m=self._ground_z_m)
        for attempt in range(self.cfg.mission.arm_retries):
            if await self._try(self.link.arm(), f"arm (attempt {attempt + 1})"):
                break
            await asyncio.sleep(0.5)
        else:
            self._to(ms.READY, "arming failed")
            return
        if not await self._wait(lambda: self.link.telemetry.armed, 3.0):
            self.error("arm acknowledged but telemetry does not show armed")
            self._to(ms.READY, "arming not confirmed")
            return
        self.gate.start()
        self._to(ms.WARMUP, "armed; streaming setpoints before offboard")

    async def _abort_on_ground(self, why: str) -> None:
        self.gate.stop()
        if self.link.offboard_active():
            await self._try(self.link.stop_offboard(), "offboard stop")
        self._to(ms.DISARM, why)
        await self._try(self.link.disarm(), "disarm")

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
        self.shutdown_requested = True
        self._shutdown_s = time.monotonic()
        if not airborne:
            self.stop_event.set()
        if self.notifier is not None:
            self.notifier.stopping(f"vehicle {self.vid}: {signame}, state {self.mission.state}")

    # ------------------------------------------------------------------------------------------
    # main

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
        self.recorder.open()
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
            )
        inp = self.inputs
        self.bus.declare_liveliness(wire.alive_key(self.vid))
        # Own mocap and the target's go straight from Zenoh's thread to the control thread (no
        # event-loop hop, no wake-ups of the loop at the mocap rate).
        self.bus.session.declare_subscriber(c.mocap_self_key, inp.own_mocap.slot.on_sample)
        self.bus.session.declare_subscriber(c.mocap_target_key, inp.target_mocap.slot.on_sample)
        for p in c.peers:
            self.bus.subscribe_latest(wire.state_key(p), inp.on_peer_state)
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
        state_pub = self.bus.publisher(wire.state_key(self.vid), realtime=True)
        tasks = [asyncio.create_task(self.publisher.run(state_pub, self.stop_event), name="publisher")]
        if self.planner_loop is not None:
            tasks.append(asyncio.create_task(self.planner_loop.run(self.stop_event), name="planner"))
        sup = asyncio.create_task(self._supervise(), name="supervisor")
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
            for t in [*tasks, sup, stopper]:
                t.cancel()
            await asyncio.gather(*tasks, sup, stopper, return_exceptions=True)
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
        while not self.stop_event.is_set():
            await asyncio.sleep(0.05)
        # the second signal: leave now, whatever the state (a dead control thread stays an error)
        if not self.control_died:
            self.exit_code = 0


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
        # real-time threads stalls the control thread behind it (priority inversion; the effect
        # on the own-mocap latency is in benchmarks/RESULTS.md). Threads started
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
