"""The mission state machine: named states, allowed transitions, one log line per transition.

Pure bookkeeping (no I/O besides ``logging``), on the event loop with the supervisor; the
supervisor (:mod:`flightd.vehicle.supervisor`, its table in ``docs/mission-states.md``) decides
*when* to move, this module decides *whether* a move is legal and records it. States, in flight
order::

    connect -> wait_mocap -> forward_mocap -> preflight -> ready
      -> arm -> warmup -> offboard -> takeoff -> track <-> hold -> land -> disarm -> landed -> preflight

plus ``failsafe`` (the daemon stopped commanding and handed the vehicle to the autopilot's
hold/land), ``passive`` (someone else flies: the pilot switched mode, or the daemon started
with the vehicle already armed or in the air) and ``shutdown``.

``ready`` waits for a ``start`` command (or starts by itself once when ``mission.autostart``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("flightd.mission")

CONNECT = "connect"
WAIT_MOCAP = "wait_mocap"
FORWARD_MOCAP = "forward_mocap"
PREFLIGHT = "preflight"
READY = "ready"
ARM = "arm"
WARMUP = "warmup"
OFFBOARD = "offboard"
TAKEOFF = "takeoff"
TRACK = "track"
HOLD = "hold"
LAND = "land"
DISARM = "disarm"
LANDED = "landed"
FAILSAFE = "failsafe"
PASSIVE = "passive"
SHUTDOWN = "shutdown"

STATES = (
    CONNECT,
    WAIT_MOCAP,
    FORWARD_MOCAP,
    PREFLIGHT,
    READY,
    ARM,
    WARMUP,
    OFFBOARD,
    TAKEOFF,
    TRACK,
    HOLD,
    LAND,
    DISARM,
    LANDED,
    FAILSAFE,
    PASSIVE,
    SHUTDOWN,
)

#: States in which the daemon sends setpoints (the control loop is "on").
COMMANDING = frozenset({WARMUP, OFFBOARD, TAKEOFF, TRACK, HOLD, LAND, DISARM})
#: States in which the autopilot is in offboard under our control.
FLYING = frozenset({TAKEOFF, TRACK, HOLD, LAND})

#: state -> the states it may move to. The supervisor's table (flightd/vehicle/supervisor.py)
#: decides the moves; this is what its rules can do, checked equal to it by a test.
ALLOWED: dict[str, frozenset[str]] = {
    CONNECT: frozenset({WAIT_MOCAP, PASSIVE, SHUTDOWN}),
    WAIT_MOCAP: frozenset({FORWARD_MOCAP, SHUTDOWN}),
    FORWARD_MOCAP: frozenset({PREFLIGHT, WAIT_MOCAP, SHUTDOWN}),
    PREFLIGHT: frozenset({READY, WAIT_MOCAP, SHUTDOWN}),
    READY: frozenset({ARM, PREFLIGHT, WAIT_MOCAP, SHUTDOWN}),
    ARM: frozenset({WARMUP, DISARM, FAILSAFE, SHUTDOWN}),
    WARMUP: frozenset({OFFBOARD, DISARM, FAILSAFE, SHUTDOWN}),
    OFFBOARD: frozenset({TAKEOFF, DISARM, FAILSAFE, SHUTDOWN}),
    TAKEOFF: frozenset({TRACK, HOLD, LAND, FAILSAFE, PASSIVE, SHUTDOWN}),
    TRACK: frozenset({HOLD, LAND, FAILSAFE, PASSIVE, SHUTDOWN}),
    HOLD: frozenset({TRACK, LAND, FAILSAFE, PASSIVE, SHUTDOWN}),
    LAND: frozenset({DISARM, FAILSAFE, PASSIVE, SHUTDOWN}),
    DISARM: frozenset({LANDED, FAILSAFE, SHUTDOWN}),
    LANDED: frozenset({PREFLIGHT, SHUTDOWN}),
    FAILSAFE: frozenset({LANDED, SHUTDOWN}),
    PASSIVE: frozenset({LANDED, SHUTDOWN}),
    SHUTDOWN: frozenset(),
}


class IllegalTransition(RuntimeError):
    pass


@dataclass(frozen=True)
class Transition:
    t_mono_s: float
    old: str
    new: str
    reason: str


class Mission:
    """Current state plus history. ``on_transition(Transition)`` hooks run after each move."""

    def __init__(self, vehicle_id: int, clock: Callable[[], float] = time.monotonic):
        self.vehicle_id = vehicle_id
        self.state = CONNECT
        self.entered_s = clock()
        self._clock = clock
        self.history: list[Transition] = []
        self.hooks: list[Callable[[Transition], None]] = []

    def can(self, new: str) -> bool:
        return new in ALLOWED[self.state]

    def to(self, new: str, reason: str = "") -> Transition:
        """Move to ``new``; raises IllegalTransition when the table forbids it."""
        if new not in ALLOWED:
            raise IllegalTransition(f"unknown state {new!r}")
        if new not in ALLOWED[self.state]:
            raise IllegalTransition(f"{self.state} -> {new} is not allowed ({reason})")
        tr = Transition(self._clock(), self.state, new, reason)
        self.state = new
        self.entered_s = tr.t_mono_s
        self.history.append(tr)
        log.info(
            "vehicle %d mission %s -> %s%s", self.vehicle_id, tr.old, tr.new, f" ({reason})" if reason else ""
        )
        for hook in self.hooks:
            try:
                hook(tr)
            except Exception:
                log.exception("transition hook failed")
        return tr

    def time_in_state_s(self) -> float:
        return self._clock() - self.entered_s

    @property
    def commanding(self) -> bool:
        return self.state in COMMANDING

    @property
    def flying(self) -> bool:
        return self.state in FLYING
