"""Races between the daemon's threads, each driven at its exact point from the test (no
sleeps): the other thread's side runs from a hook at the instant the race needs.

- :meth:`Gate.trip` (the control or safety thread) against the supervisor reading the
  failsafe's reason (event loop, ``_SupervisorPort.failsafe_reason``).
- :meth:`ControlLoop.set_phase` (event loop) against the control thread taking the request.
"""

from __future__ import annotations

import asyncio
import threading
from types import SimpleNamespace

from flightd.vehicle import control_step as cs
from flightd.vehicle.control_loop import ControlLoop
from flightd.vehicle.daemon import Daemon, _SupervisorPort
from flightd.vehicle.gate import Gate
from flightd.vehicle.state import PeerInfo, PeerTable
from tests.helpers import offline_control_loop, offline_vehicle_config


def _cfg(tmp_path):
    return offline_vehicle_config(tmp_path / "v.yaml", {"log": {"flight_log": False}})


def _gate(cfg) -> Gate:
    return Gate(
        cfg,
        link=None,
        link_up=threading.Event(),
        stop_event=threading.Event(),
        on_trip=lambda r: None,
        log_event=lambda r: None,
    )


class _LockThatLooks:
    """``Gate.send_lock`` that runs ``look()`` each time it is let go: what another thread
    sees the instant the lock is free."""

    def __init__(self, look):
        self._lock = threading.Lock()
        self._look = look

    def __enter__(self):
        return self._lock.__enter__()

    def __exit__(self, *exc):
        self._lock.__exit__(*exc)
        self._look()


def test_a_tripped_gate_is_never_seen_with_another_trips_reason(tmp_path):
    """Whoever sees the gate tripped finds that trip's reason: the supervisor reads
    ``tripped`` then ``failsafe_reason`` lock-free (daemon._SupervisorPort.failsafe_reason),
    and a second failsafe after a rearm must not be reported with the first one's reason."""
    gate = _gate(_cfg(tmp_path))
    gate.trip("first")
    gate.rearm()
    seen: list[str] = []

    def look():
        if gate.tripped:  # as _SupervisorPort.failsafe_reason reads it
            seen.append(gate.failsafe_reason or "failsafe")

    gate.send_lock = _LockThatLooks(look)
    gate.trip("second")
    assert seen and set(seen) == {"second"}, seen


class _PhaseLoop(ControlLoop):
    """A control loop whose ``step`` attribute, read by ``_setpoint`` while it takes a phase
    request, runs ``on_step_read`` once: the event loop's ``set_phase`` at that instant."""

    on_step_read = None

    @property
    def step(self):
        hook, self.on_step_read = self.on_step_read, None
        if hook is not None:
            hook()
        return self._step_obj

    @step.setter
    def step(self, value):
        self._step_obj = value


def test_a_phase_asked_while_the_control_thread_takes_the_last_is_not_lost(tmp_path):
    """The supervisor's ``set_phase`` (event loop) landing while the control thread takes the
    previous request: the newer phase is begun at the next tick, not dropped."""
    cfg = _cfg(tmp_path)
    stop = threading.Event()
    cl, _own, _target = offline_control_loop(
        cfg, _gate(cfg), stop, on_death=lambda w: None, loop_cls=_PhaseLoop
    )
    cl.self_track.update(1.0, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), 1.0)
    cl.set_phase(cs.TAKEOFF)
    cl.on_step_read = lambda: cl.set_phase(cs.LAND, 0.0)
    cl._setpoint(1.0, None)
    assert cl.step.phase == cs.TAKEOFF
    cl._setpoint(1.01, None)
    assert cl.step.phase == cs.LAND


def _read_then_run_hook(name: str, default):
    """A property for attribute ``name`` that, once the instance's ``on_read`` is set, runs that
    hook (once) right after reading the value: another thread acting just after a reader looked."""
    key = "_" + name

    def get(self):
        value = self.__dict__.get(key, default)
        hook, self.on_read = self.on_read, None
        if hook is not None:
            hook()
        return value

    def put(self, value):
        self.__dict__[key] = value

    return property(get, put)


class _PeerInfoRacing(PeerInfo):
    """A peer whose ``lost_since_s``, once ``on_read`` is set, runs it right after the first
    read: the planner's thread applying the lost-peer rules (``PeerTable.refresh``, under the
    peer lock) just after an event-loop reader (the state publisher, the supervisor's
    ``peer_lost``, which read the table without that lock) looked at it."""

    on_read = None
    lost_since_s = _read_then_run_hook("lost_since_s", None)


def test_a_peer_back_in_the_formation_while_avoided_is_read_is_no_error():
    """``PeerTable.avoided`` on the event loop while the planner's thread finds the lost peer
    back (its ``lost_since_s`` cleared): either answer is right, an exception is not."""
    table = PeerTable([2], timeout_s=0.5, forget_s=10.0)
    info = table.peers[2] = _PeerInfoRacing(2)
    table.update_state(2, [1.0, 2.0, 3.0], True, "track", 0.0)
    table.refresh(1.0)  # stale: lost, avoided
    assert info.lost_since_s == 1.0 and 2 in table.avoided(1.0)
    table.update_state(2, [1.0, 2.0, 3.0], True, "track", 1.1)  # fresh again, flying
    info.on_read = lambda: table.refresh(1.2)  # back in the formation, on the planner's thread
    avoided = table.avoided(1.2)
    assert info.lost_since_s is None
    assert set(avoided) <= {2}


class _DiesWhileStopping(Daemon):
    """A daemon whose ``control_died``, once ``on_read`` is set, runs it right after the first
    read: the control thread dying just after the event loop looked at the flag."""

    on_read = None
    control_died = _read_then_run_hook("control_died", False)


def test_a_control_thread_dying_as_the_daemon_stops_still_exits_1(tmp_path):
    """The control thread dies (its ``_on_control_death``) just as the event loop, woken by a
    stop, decides the exit status: the daemon must exit 1, not 0."""
    d = _DiesWhileStopping(_cfg(tmp_path))
    d.stop_event.set()
    d.on_read = lambda: d._on_control_death("control thread died: RuntimeError: x")
    asyncio.run(d._wait_stop())
    assert d.control_died and d.exit_code == 1, d.exit_code


def test_the_supervisor_reads_the_mocap_fault_and_its_accept_flag_of_one_tick(tmp_path):
    """The supervisor (event loop) reads what the control thread says of its own mocap as
    ``(fault, accept_needed)``: after every write of either, that pair must be one the
    control thread means (accept needed exactly when the fault asks for a start), never the
    fault of one tick with the flag of another (which could pass the pre-flight check with
    a re-established track not accepted, or refuse the start that accepts it)."""
    from tests.test_mocap_health import Loop

    seen: list[tuple[str, bool]] = []
    names = {"mocap_fault", "mocap_accept_needed", "mocap_verdict"}

    class _Watched(ControlLoop):
        def __setattr__(self, name, value):
            super().__setattr__(name, value)
            if name in names and "_reported" in self.__dict__:  # after __init__
                seen.append(port.mocap_fault())

    lp = Loop(tmp_path, in_air=False, commanding=False)
    lp.cl.__class__ = _Watched
    port = _SupervisorPort(SimpleNamespace(control_loop=lp.cl))
    lp.run(0.0, 1.0)
    lp.run(1.0, 2.0, offset=(2.0, 0, 0))  # jumped
    lp.run(2.0, 3.5, offset=(2.0, 0, 0))  # re-established: start may accept it
    assert lp.cl.mocap_accept_needed
    lp.cl.accept_own_mocap()
    lp.run(3.5, 3.6, offset=(2.0, 0, 0))
    assert lp.cl.mocap_fault == "" and not lp.cl.mocap_accept_needed
    assert any(a for _, a in seen) and any("jumped" in f for f, _ in seen)
    torn = [(f, a) for f, a in seen if a != ("send start to accept it" in f)]
    assert not torn, torn
