"""The mission supervisor at work: sample its inputs, step it, carry out its actions.

Runs on the daemon's event loop (asyncio): :meth:`MissionRunner.run` takes one step per
supervisor period. Each step reads one :class:`~flightd.vehicle.supervisor.Inputs` through the
port (:func:`sample_inputs`), calls the pure :func:`~flightd.vehicle.supervisor.step` and carries
out the actions in order. The step itself never waits: a MAVSDK command (arm, disarm, offboard
start / stop) runs as its own task, and its outcome comes back as a
:class:`~flightd.vehicle.supervisor.Result` in a later step's inputs.

The fast failsafe path is not here: the control and safety threads trip the failsafe under the
send lock themselves; the supervisor reads that through :meth:`MissionPort.failsafe_reason`.

**The interface to the rest of the daemon** is :class:`MissionPort`, exactly these operations:

reads (sampled once per step, on the event loop)
    ``connected()``; ``telemetry()`` → :class:`Telemetry`; ``track_ages_s(now_s)`` → (own,
    target) mocap ages in s; ``own_position_m()`` → ENU (3,) or None; ``fence_violation(p)`` →
    "" inside; ``link_counters()`` → (poses forwarded, setpoints sent);
    ``offboard_plugin_active()``; ``control_status()`` → (take-off done, touchdown) of the
    control step; ``failsafe_reason()`` → str or None (the gate's latch); ``loop_stalled(now_s)``
    (the watchdog's verdict); ``control_died()``; ``peer_lost(now_s)``;
    ``shutdown_requested()``; ``take_command()`` → the next de-duplicated command or None;
    ``mocap_fault()`` → (what fails about own mocap, "" when nothing; whether ``start`` may
    accept a re-established track).
the commanding gate
    ``start_commanding()``, ``stop_commanding()``, ``trip_failsafe(reason, action)``,
    ``clear_failsafe()``, ``release_control(reason)`` (stop sending, drop the offboard plugin,
    send no mode command).
the control thread
    ``set_phase(phase, ground_z_m)``, ``accept_mocap()``.
the autopilot link (coroutines; raising means refused)
    ``arm()``, ``disarm()``, ``start_offboard()``, ``stop_offboard()``;
    ``read_offboard_loss()`` → the passing check's summary, raising
    :class:`~flightd.control.link_loss.LinkLossUnsafe` (or :class:`AutopilotError` when the
    parameters cannot be read) when it refuses (:func:`read_offboard_loss` does it for the daemon).
outputs
    ``enter(state, reason)`` (the mission record: log, publish, flight log), ``error(text)``,
    ``rotate_flight_log()`` (non-blocking).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from flightd.control import link_loss
from flightd.io.autopilot import LINK_TIMEOUT_S, AutopilotError
from flightd.vehicle import supervisor as sv

log = logging.getLogger("flightd.mission")

#: s, one supervisor step each
SUPERVISOR_PERIOD_S = 0.04


@dataclass(frozen=True)
class Telemetry:
    """The autopilot telemetry a step reads. ``heartbeat_s``: monotonic receive time (None:
    never); ``offboard_mode``: the heartbeat shows the mode the daemon flies in."""

    armed: bool
    in_air: bool
    armable: bool
    offboard_mode: bool
    flight_mode: str
    heartbeat_s: float | None
    #: monotonic receive time of the last message of any kind (None: never)
    link_s: float | None = None


class MissionPort(Protocol):
    """What the supervisor's executor needs from the daemon (see the module docstring)."""

    def connected(self) -> bool: ...
    def telemetry(self) -> Telemetry: ...
    def track_ages_s(self, now_s: float) -> tuple[float, float]: ...
    def own_position_m(self) -> tuple[float, float, float] | None: ...
    def fence_violation(self, p_m) -> str: ...
    def link_counters(self) -> tuple[int, int]: ...
    def offboard_plugin_active(self) -> bool: ...
    def control_status(self) -> tuple[bool, bool]: ...
    def failsafe_reason(self) -> str | None: ...
    def loop_stalled(self, now_s: float) -> bool: ...
    def control_died(self) -> bool: ...
    def peer_lost(self, now_s: float) -> bool: ...
    def shutdown_requested(self) -> bool: ...
    def take_command(self) -> str | None: ...
    def mocap_fault(self) -> tuple[str, bool]: ...

    def start_commanding(self) -> None: ...
    def stop_commanding(self) -> None: ...
    def trip_failsafe(self, reason: str, action: str) -> None: ...
    def clear_failsafe(self) -> None: ...
    def release_control(self, reason: str) -> None: ...
    def set_phase(self, phase: str, ground_z_m: float | None) -> None: ...
    def accept_mocap(self) -> None: ...

    async def arm(self) -> None: ...
    async def disarm(self) -> None: ...
    async def start_offboard(self) -> None: ...
    async def stop_offboard(self) -> None: ...
    async def read_offboard_loss(self) -> str: ...

    def enter(self, state: str, reason: str) -> None: ...
    def error(self, text: str) -> None: ...
    def rotate_flight_log(self) -> None: ...


def supervisor_params(cfg) -> sv.SupervisorParams:
    """The supervisor's parameters from a validated :class:`flightd.config.VehicleConfig`."""
    m = cfg.mission
    return sv.SupervisorParams.for_flight(
        cfg.formation.altitude_m,
        cfg.control.takeoff_rate_m_s,
        setpoint_warmup_s=m.setpoint_warmup_s,
        land_timeout_s=m.land_timeout_s,
        disarm_timeout_s=m.disarm_timeout_s,
        shutdown_timeout_s=m.shutdown_timeout_s,
        arm_attempts=m.arm_retries,
        autostart=m.autostart,
        mocap_forward=cfg.mocap_forward,
        mocap_timeout_s=cfg.safety.mocap_timeout_s,
        target_timeout_s=cfg.safety.target_timeout_s,
        failsafe_action=cfg.safety.failsafe,
        link_timeout_s=LINK_TIMEOUT_S,
    )


def link_loss_bounds(cfg) -> link_loss.Bounds:
    """The offboard-loss check's bounds from a validated :class:`flightd.config.VehicleConfig`:
    the tilt bound ``safety.max_tilt_deg``, the speed bound (``planner.max_speed_m_s`` plus the
    controller's cruise speed ``k_b b_xy / k_a``) and ``safety.link_loss_drift_max_m``."""
    return link_loss.Bounds(
        tilt_max_deg=cfg.safety.max_tilt_deg,
        speed_max_m_s=link_loss.speed_bound_m_s(
            cfg.planner.max_speed_m_s, cfg.control.gains.cruise_speed_xy_m_s
        ),
        drift_max_m=cfg.safety.link_loss_drift_max_m,
    )


async def read_offboard_loss(link, cfg) -> str:
    """Read the offboard-loss parameters of ``cfg.autopilot`` over ``link``
    (:class:`flightd.io.autopilot.AutopilotLink`) and check them
    (:func:`flightd.control.link_loss.check_offboard_loss`): the summary when they pass; raises
    :class:`~flightd.control.link_loss.LinkLossUnsafe` or :class:`AutopilotError` otherwise."""
    values = await link.read_params(link_loss.PARAMS[cfg.autopilot])
    return link_loss.check_offboard_loss(cfg.autopilot, values, link_loss_bounds(cfg))


def sample_inputs(port: MissionPort, now_s: float, results: tuple[sv.Result, ...] = ()) -> sv.Inputs:
    """One sample of everything a step reads (takes at most one command off the port)."""
    tel = port.telemetry()
    own_age, target_age = port.track_ages_s(now_s)
    p = port.own_position_m()
    forwarded, sent = port.link_counters()
    takeoff_done, touchdown = port.control_status()
    mocap_fault, accept_needed = port.mocap_fault()
    return sv.sampled(
        sv.Inputs,
        {
            "now_s": now_s,
            "connected": port.connected(),
            "heartbeat_age_s": math.inf if tel.heartbeat_s is None else now_s - tel.heartbeat_s,
            "link_age_s": 0.0 if tel.link_s is None else now_s - tel.link_s,
            "armed": tel.armed,
            "in_air": tel.in_air,
            "armable": tel.armable,
            "offboard_mode": tel.offboard_mode,
            "flight_mode": tel.flight_mode,
            "own_age_s": own_age,
            "target_age_s": target_age,
            "own_z_m": None if p is None else float(p[2]),
            "fence_violation": "" if p is None else port.fence_violation(p),
            "peer_lost": port.peer_lost(now_s),
            "poses_forwarded": forwarded,
            "setpoints_sent": sent,
            "offboard_plugin_active": port.offboard_plugin_active(),
            "takeoff_done": takeoff_done,
            "touchdown": touchdown,
            "command": port.take_command(),
            "shutdown_requested": port.shutdown_requested(),
            "failsafe_reason": port.failsafe_reason(),
            "loop_stalled": port.loop_stalled(now_s),
            "control_died": port.control_died(),
            "mocap_fault": mocap_fault,
            "mocap_accept_needed": accept_needed,
            "results": results,
        },
    )


class MissionRunner:
    """Steps the supervisor on the event loop and carries out its actions through ``port``."""

    def __init__(
        self,
        port: MissionPort,
        params: sv.SupervisorParams,
        period_s: float = SUPERVISOR_PERIOD_S,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.port = port
        self.params = params
        self.period_s = period_s
        self._clock = clock
        self.state = sv.State.initial(clock(), params)
        self._results: list[sv.Result] = []
        self._tasks: set[asyncio.Task] = set()

    def step(self, now_s: float) -> bool:
        """One supervisor step at monotonic ``now_s``: sample the inputs once, step, carry out the
        actions. True when the supervisor said exit."""
        results, self._results = tuple(self._results), []
        inputs = sample_inputs(self.port, now_s, results)
        self.state, actions = sv.step(self.state, inputs, self.params)
        return self.execute(actions)

    async def run(self, add_job: Callable[[Callable[[], bool]], None] | None = None) -> None:
        """Step until the supervisor says exit. MAVSDK tasks still running then are cancelled.

        Without ``add_job`` the runner wakes once per :attr:`period_s` on its own. With it, the
        steps run in another periodic job of the event loop with the same period (the state
        publisher's, :meth:`~flightd.vehicle.outputs.StatePublisher.add_job`): ``add_job(job)``
        registers ``job()``, which that loop calls once per period and drops once it returns
        False. One wake-up then serves both; each step still samples its inputs once and acts
        on what it decided before the next step. A step that raises ends this coroutine with
        that exception, as it does without ``add_job``."""
        try:
            if add_job is None:
                while True:
                    now = self._clock()
                    if self.step(now):
                        return
                    await asyncio.sleep(max(0.0, self.period_s - (self._clock() - now)))
            else:
                await self._run_as_job(add_job)
        finally:
            for t in list(self._tasks):
                t.cancel()
            if self._tasks:
                await asyncio.gather(*self._tasks, return_exceptions=True)

    async def _run_as_job(self, add_job: Callable[[Callable[[], bool]], None]) -> None:
        done: asyncio.Future = asyncio.get_running_loop().create_future()

        def job() -> bool:
            if done.done():  # this coroutine was cancelled: drop the job
                return False
            try:
                if self.step(self._clock()):
                    done.set_result(None)
                    return False
            except BaseException as exc:  # the caller of run() gets it, as without add_job
                done.set_exception(exc)
                return False
            return True

        add_job(job)
        await done

    def execute(self, actions: tuple[sv.Action, ...]) -> bool:
        """Carry out ``actions`` in order; True when one of them is EXIT (done after the rest).
        A failing action is reported and does not keep the others from running."""
        exit_now = False
        for a in actions:
            try:
                if a.kind == sv.EXIT:
                    exit_now = True
                else:
                    self._do(a)
            except Exception as exc:  # one broken action must not skip the transition after it
                log.exception("mission action %s failed", a.kind)
                try:
                    self.port.error(f"{a.kind} failed: {type(exc).__name__}: {exc}")
                except Exception:
                    pass
        return exit_now

    def _do(self, a: sv.Action) -> None:
        port = self.port
        k = a.kind
        if k == sv.ENTER:
            port.enter(a.state, a.text)
        elif k == sv.ERROR:
            port.error(a.text)
        elif k == sv.SET_PHASE:
            port.set_phase(a.phase, a.ground_z_m)
        elif k == sv.START_COMMANDING:
            port.start_commanding()
        elif k == sv.STOP_COMMANDING:
            port.stop_commanding()
        elif k == sv.TRIP_FAILSAFE:
            port.trip_failsafe(a.text, a.failsafe)
        elif k == sv.CLEAR_FAILSAFE:
            port.clear_failsafe()
        elif k == sv.RELEASE_CONTROL:
            port.release_control(a.text)
        elif k == sv.ROTATE_LOG:
            port.rotate_flight_log()
        elif k == sv.ACCEPT_MOCAP:
            port.accept_mocap()
        elif k in sv.ASYNC_KINDS:
            self._launch(a)
        else:
            raise ValueError(f"unknown action kind {k!r}")

    def _launch(self, a: sv.Action) -> None:
        fn = getattr(
            self.port,
            {
                sv.ARM: "arm",
                sv.DISARM: "disarm",
                sv.START_OFFBOARD: "start_offboard",
                sv.STOP_OFFBOARD: "stop_offboard",
                sv.READ_LINK_LOSS: "read_offboard_loss",
            }[a.kind],
        )

        async def call() -> None:
            try:
                summary = await fn()
                result = sv.Result(a.seq, a.kind, True)
                if a.kind == sv.READ_LINK_LOSS:
                    log.info("offboard-loss check passed: %s", summary)
            except asyncio.CancelledError:
                raise
            except link_loss.LinkLossUnsafe as exc:  # names the parameter, its value and the drift
                result = sv.Result(a.seq, a.kind, False, str(exc))
            except AutopilotError as exc:  # its text says what failed and why
                detail = f"offboard-loss check: {exc}" if a.kind == sv.READ_LINK_LOSS else str(exc)
                result = sv.Result(a.seq, a.kind, False, detail)
            except Exception as exc:  # MAVSDK's own errors count as refusals too
                what = "offboard-loss check" if a.kind == sv.READ_LINK_LOSS else f"{a.kind} failed"
                result = sv.Result(a.seq, a.kind, False, f"{what}: {type(exc).__name__}: {exc}")
            self._results.append(result)

        task = asyncio.get_running_loop().create_task(call(), name=f"mission-{a.kind}-{a.seq}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
