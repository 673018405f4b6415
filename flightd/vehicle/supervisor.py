"""The mission supervisor, pure: ``step(state, inputs, params) -> (state, actions)``.

Runs on whichever thread calls it (the daemon: its event loop, once per supervisor period, see
:mod:`flightd.vehicle.mission_exec`). No I/O, no clock, no asyncio, MAVSDK or Zenoh: everything
a decision reads arrives as one immutable :class:`Inputs` sampled once per step, everything the
supervisor remembers is in the immutable :class:`State`, and everything it wants done leaves as
a tuple of :class:`Action` for an executor to carry out. A MAVSDK command (arm, disarm, offboard
start / stop) is an action whose outcome comes back as a :class:`Result` in a later step's
inputs, matched by its ``seq``.

What each state accepts, and what each command or event does there, is the data in
:data:`TABLE`; :func:`step` does nothing the table does not say, in the table's order (the first
rule whose trigger holds wins the step). ``docs/mission-states.md`` is generated from it
(:func:`table_markdown`) and :data:`flightd.vehicle.mission.ALLOWED` equals
:func:`allowed_transitions` (both checked by tests).

The fast path stays outside: the control and safety threads trip the failsafe themselves (stop
sending under the send lock, hand the vehicle to the autopilot) and the supervisor learns of it
through ``Inputs.failsafe_reason``. Commands are de-duplicated upstream; each arrives in exactly
one step's ``Inputs.command`` and is acted on in that step or dropped, never latched.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

from flightd.vehicle import mission as ms

# ---------------------------------------------------------------------------------------------
# vocabulary

#: the operator's commands (``flightd ctl``)
COMMANDS = ("start", "land", "hold", "abort")

#: control phases (the names :mod:`flightd.vehicle.control_step` uses)
PHASE_IDLE, PHASE_TAKEOFF, PHASE_TRACK, PHASE_HOLD, PHASE_LAND = "idle", "takeoff", "track", "hold", "land"
PHASES = (PHASE_IDLE, PHASE_TAKEOFF, PHASE_TRACK, PHASE_HOLD, PHASE_LAND)

# action kinds
ENTER = "enter"  #: move the mission record to ``state`` (``text``: the reason); always last
ARM = "arm"  #: MAVSDK arm (async; outcome as a Result with the same ``seq``)
DISARM = "disarm"  #: MAVSDK disarm (async)
START_OFFBOARD = "start_offboard"  #: MAVSDK offboard start: PX4 OFFBOARD / ArduPilot GUIDED (async)
STOP_OFFBOARD = "stop_offboard"  #: MAVSDK offboard stop (async; the autopilot picks its hold mode)
START_COMMANDING = "start_commanding"  #: open the commanding gate: the control thread sends
STOP_COMMANDING = "stop_commanding"  #: close the gate: no setpoint of ours leaves after this
SET_PHASE = "set_phase"  #: the control thread enters ``phase`` (``ground_z_m`` where it needs one)
TRIP_FAILSAFE = "trip_failsafe"  #: stop sending, the safety thread commands ``failsafe`` (land/hold)
CLEAR_FAILSAFE = "clear_failsafe"  #: reset the gate's failsafe latch (vehicle disarmed on the ground)
RELEASE_CONTROL = "release_control"  #: go passive: stop sending, drop the offboard plugin, no mode command
ERROR = "error"  #: report ``text`` (``last_error``, log, flight log)
ROTATE_LOG = "rotate_flight_log"  #: start a new flight log file (one per flight)
ACCEPT_MOCAP = "accept_mocap"  #: the operator accepts the own mocap track re-established after a jump
EXIT = "exit"  #: the supervisor is done: the daemon exits
#: read the autopilot's offboard-loss parameters and check them against the drift bound (async;
#: the Result's ``detail`` says why it refuses, docs/fault-tests.md#checked-before-flight)
READ_LINK_LOSS = "read_link_loss"

#: action kinds that are MAVSDK commands: answered later by a Result
ASYNC_KINDS = frozenset({ARM, DISARM, START_OFFBOARD, STOP_OFFBOARD, READ_LINK_LOSS})

#: states in which the vehicle is armed or being armed
ARMED_OR_ARMING = frozenset(ms.COMMANDING | {ms.ARM})


# ---------------------------------------------------------------------------------------------
# parameters, inputs, state, actions


def _param(default, doc: str):
    """A parameter with its doc (unit first where it has one), shown in docs/mission-states.md."""
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class SupervisorParams:
    """Every time, count and switch a decision uses. Built by the daemon from its configuration
    (plain values: this module reads no config); the defaults are the daemon's own."""

    setpoint_warmup_s: float = _param(
        1.2,
        "s, idle setpoints streamed (armed, on the ground) before asking for offboard "
        "(``mission.setpoint_warmup_s``)",
    )
    offboard_confirm_timeout_s: float = _param(
        5.0, "s, from entering ``offboard`` until the heartbeat must show the offboard mode"
    )
    offboard_attempts: int = _param(
        2, "offboard-start requests per flight (the first plus retries after a refusal)"
    )
    takeoff_min_s: float = _param(
        3.0,
        "s, length of the take-off ramp, ``formation.altitude_m / control.takeoff_rate_m_s``: "
        "``track`` not before",
    )
    takeoff_timeout_s: float = _param(
        33.0, "s, in ``takeoff`` without reaching z_d: hold there instead (the ramp plus 30 s)"
    )
    altitude_m: float = _param(1.5, "m, z_d, ``formation.altitude_m`` (for the transition's reason text)")
    land_timeout_s: float = _param(
        30.0, "s, in ``land`` without touchdown: failsafe land (``mission.land_timeout_s``)"
    )
    disarm_timeout_s: float = _param(
        10.0,
        "s, in ``disarm`` still armed: reported on every retry from then on (``mission.disarm_timeout_s``)",
    )
    disarm_retry_s: float = _param(1.0, "s, between disarm requests while the vehicle stays armed")
    shutdown_timeout_s: float = _param(
        40.0,
        "s, from the first SIGTERM/SIGINT until the daemon gives up landing itself: failsafe land "
        "(``mission.shutdown_timeout_s``)",
    )
    exit_grace_s: float = _param(
        0.5, "s, in ``shutdown`` before exiting after a failsafe (the safety thread carries it out)"
    )
    arm_attempts: int = _param(3, "arm requests per flight, the first plus retries (``mission.arm_retries``)")
    arm_retry_backoff_s: float = _param(0.5, "s, after a refused arm before the next request")
    arm_confirm_timeout_s: float = _param(
        3.0, "s, after the arm is acknowledged until telemetry must show armed"
    )
    command_timeout_s: float = _param(
        10.0, 's, a MAVSDK command without an answer this long counts as refused ("no answer")'
    )
    autostart: bool = _param(False, "start once by itself when first ``ready`` (``mission.autostart``)")
    mocap_forward: bool = _param(True, "the own pose goes to the autopilot (``mocap.forward``)")
    forward_poses_needed: int = _param(
        15, "poses forwarded before the pre-flight checks (the autopilot's estimator must have one)"
    )
    mocap_timeout_s: float = _param(0.3, "s, own mocap older than this is stale (``safety.mocap_timeout_s``)")
    target_timeout_s: float = _param(
        0.5, "s, target mocap older than this is stale (``safety.target_timeout_s``)"
    )
    heartbeat_timeout_s: float = _param(
        3.5, "s, autopilot heartbeat older than this fails the pre-flight checks"
    )
    link_timeout_s: float = _param(
        0.5,
        "s, nothing from the autopilot this long: the link is lost (``flightd.io.autopilot.LINK_TIMEOUT_S``)",
    )
    link_loss_recheck_s: float = _param(
        5.0,
        "s, in ``preflight`` and ``ready``: the offboard-loss parameters are read and checked again "
        "this often (a fix made on the autopilot is seen without a restart)",
    )
    preflight_report_s: float = _param(
        2.0, "s, in ``preflight`` before failed checks are reported (each new text once)"
    )
    disarmed_grace_s: float = _param(
        1.0, 's, in a state before "not armed" counts as disarmed by someone else (telemetry lag)'
    )
    touchdown_disarm_s: float = _param(2.0, "s, after touchdown still reported in air: disarm anyway")
    on_ground_settle_s: float = _param(
        2.0, "s, in ``failsafe`` / ``passive`` disarmed and on the ground before ``landed``"
    )
    failsafe_action: str = _param(
        "land",
        'the autopilot\'s action for failsafes the supervisor trips itself, "land" or "hold" '
        "(``safety.failsafe``; ``abort`` and the time-outs always land)",
    )

    def __post_init__(self):
        bad = []
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("float", "int") and (isinstance(v, bool) or not isinstance(v, int | float)):
                bad.append(f"{f.name} must be a number, got {v!r}")
            elif f.type in ("float", "int") and not (math.isfinite(v) and v >= 0):
                bad.append(f"{f.name} must be finite and >= 0, got {v!r}")
        if not bad:
            if self.arm_attempts < 1 or self.offboard_attempts < 1:
                bad.append("arm_attempts and offboard_attempts must be >= 1")
            if self.failsafe_action not in ("land", "hold"):
                bad.append(f"failsafe_action must be 'land' or 'hold', got {self.failsafe_action!r}")
        if bad:
            raise ValueError("supervisor parameters: " + "; ".join(bad))

    @classmethod
    def for_flight(cls, altitude_m: float, takeoff_rate_m_s: float, **values) -> SupervisorParams:
        """Parameters with the take-off times derived from z_d (m) and the ramp rate (m/s): the
        ramp's length, and 30 s more before giving up on reaching z_d."""
        ramp_s = float(altitude_m) / float(takeoff_rate_m_s)
        return cls(
            altitude_m=float(altitude_m), takeoff_min_s=ramp_s, takeoff_timeout_s=ramp_s + 30.0, **values
        )


@dataclass(frozen=True)
class Result:
    """The outcome of an async action: ``seq`` and ``kind`` of the action, ``ok``, and when
    refused what the autopilot or MAVSDK said."""

    seq: int
    kind: str
    ok: bool
    detail: str = ""


@dataclass(frozen=True)
class Inputs:
    """Everything one step reads, sampled once. Times are monotonic seconds; ages are seconds
    (``inf``: never seen)."""

    now_s: float
    #: MAVSDK connected and the first telemetry in
    connected: bool = False
    heartbeat_age_s: float = math.inf
    #: since the last message of any kind from the autopilot (0: a port without that measure)
    link_age_s: float = 0.0
    armed: bool = False
    in_air: bool = False
    #: the autopilot's pre-arm checks pass
    armable: bool = False
    #: the heartbeat shows the mode the daemon flies in (PX4 OFFBOARD / ArduPilot GUIDED*)
    offboard_mode: bool = False
    #: the heartbeat's mode, by name (for messages)
    flight_mode: str = ""
    own_age_s: float = math.inf
    target_age_s: float = math.inf
    #: own z (m, ENU) from mocap; None before the first sample
    own_z_m: float | None = None
    #: "" inside the geofence, else which side is crossed
    fence_violation: str = ""
    #: some peer is lost in the air (the planner avoids its last position)
    peer_lost: bool = False
    poses_forwarded: int = 0
    setpoints_sent: int = 0
    #: our MAVSDK offboard plugin is active (started and not stopped)
    offboard_plugin_active: bool = False
    #: the control step's take-off ramp reached z_d within tolerance
    takeoff_done: bool = False
    #: the control step's landing reached the ground (idle thrust)
    touchdown: bool = False
    #: the operator's command this step (one of COMMANDS), or None
    command: str | None = None
    #: SIGTERM/SIGINT received (stays True)
    shutdown_requested: bool = False
    #: the reason of a failsafe tripped (by the fast path or an earlier action), None if not
    failsafe_reason: str | None = None
    #: the control loop missed its budget (safety thread's watchdog verdict)
    loop_stalled: bool = False
    #: the control thread is dead
    control_died: bool = False
    #: what fails about own mocap besides its age (a jump, a disagreement with the autopilot, a
    #: latency beyond the limit; docs/mocap-faults.md), "" when nothing
    mocap_fault: str = ""
    #: ``mocap_fault`` includes a track re-established after a jump that ``start`` may accept
    mocap_accept_needed: bool = False
    #: outcomes of async actions that arrived since the last step
    results: tuple[Result, ...] = ()


#: a frozen dataclass -> its field names, for :func:`sampled`
_FIELD_NAMES: dict[type, frozenset[str]] = {}
_object_new = object.__new__


def sampled(cls: type, values: dict):
    """``cls(**values)`` for a frozen dataclass (:class:`Inputs`, the executor's telemetry)
    where ``values`` names every field, as a per-step sample does: the same object (equal, the
    same hash and repr, frozen; given in the fields' order, even the same ``vars()``), made
    without the dataclass's ``object.__setattr__`` call per field (27 for :class:`Inputs`). A
    missing or unknown field is a TypeError (where ``cls(**values)`` would take a default for a
    missing one, a sample must give them all); a class with ``__post_init__`` or ``__slots__``
    is refused (its objects are not only their fields' dict)."""
    names = _FIELD_NAMES.get(cls)
    if names is None:
        params = getattr(cls, "__dataclass_params__", None)
        if params is None or not params.frozen or hasattr(cls, "__post_init__") or hasattr(cls, "__slots__"):
            raise TypeError(f"{cls.__name__}: not a plain frozen dataclass")
        names = _FIELD_NAMES[cls] = frozenset(f.name for f in fields(cls))
    if values.keys() != names:
        raise TypeError(f"{cls.__name__} sampled with fields {sorted(values)}, not exactly {sorted(names)}")
    obj = _object_new(cls)
    obj.__dict__.update(values)
    return obj


@dataclass(frozen=True)
class Pending:
    """An async action sent and not answered yet."""

    kind: str
    seq: int
    since_s: float


@dataclass(frozen=True)
class State:
    """What the supervisor remembers between steps. Times are monotonic seconds."""

    mission: str = ms.CONNECT
    #: when the mission entered this state
    entered_s: float = 0.0
    #: the reason of the last transition
    reason: str = ""
    #: sequence number of the next async action
    seq: int = 1
    #: async actions sent and not answered (or timed out) yet
    pending: tuple[Pending, ...] = ()
    #: answers received in this state: (kind, "" when done, else why it failed)
    outcomes: tuple[tuple[str, str], ...] = ()
    #: requests of this state's command (arm / offboard start) sent so far
    attempts: int = 0
    #: earliest time of the next retry after a refusal (-inf: no retry due)
    retry_at_s: float = -math.inf
    #: when the arm was acknowledged (waiting for telemetry to show armed)
    acked_s: float | None = None
    #: when touchdown was first seen in ``land``
    touchdown_s: float | None = None
    #: when the last disarm was sent
    last_disarm_s: float = -math.inf
    #: the pre-flight problems last reported (reported again only when they change)
    reported: str = ""
    #: m, ENU z of the ground, recorded when arming
    ground_z_m: float = 0.0
    #: ``mission.autostart`` not used yet (once per process)
    autostart_pending: bool = False
    #: when the shutdown request was first seen
    shutdown_s: float | None = None
    #: in ``shutdown``: when the daemon may exit
    exit_at_s: float = math.inf
    exited: bool = False
    #: when the autopilot link went silent (None: not lost); kept across states
    link_lost_since_s: float | None = None
    #: the offboard-loss check (docs/fault-tests.md#checked-before-flight): "" passed, the
    #: refusal's reason, or None while the first answer since entering ``preflight`` is out;
    #: kept across states until the next check answers
    link_loss: str | None = ""
    #: when the offboard-loss parameters were last asked for
    link_loss_read_s: float = -math.inf

    @classmethod
    def initial(cls, now_s: float, params: SupervisorParams) -> State:
        return cls(entered_s=now_s, autostart_pending=params.autostart, link_loss=None)

    def outcome(self, kind: str) -> str | None:
        """This state's answer to ``kind``: "" done, a reason when refused, None if none yet."""
        for k, text in self.outcomes:
            if k == kind:
                return text
        return None

    def pending_kind(self, kind: str) -> bool:
        return any(p.kind == kind for p in self.pending)


@dataclass(frozen=True)
class Action:
    """One thing for the executor to do. ``kind`` is one of the kinds above; the other fields
    are used by the kinds that say so."""

    kind: str
    text: str = ""
    state: str = ""
    phase: str = ""
    ground_z_m: float | None = None
    failsafe: str = ""
    seq: int = 0


# ---------------------------------------------------------------------------------------------
# pure checks


def own_fresh(i: Inputs, p: SupervisorParams) -> bool:
    return i.own_age_s <= p.mocap_timeout_s


def target_fresh(i: Inputs, p: SupervisorParams) -> bool:
    return i.target_age_s <= p.target_timeout_s


def link_loss_problem(s: State) -> str:
    """What the offboard-loss check says against flying ('' when it passed)."""
    if s.link_loss is None:
        return "offboard-loss check: reading the autopilot's parameters"
    return s.link_loss


def preflight_problems(i: Inputs, p: SupervisorParams, s: State | None = None) -> str:
    """The failed pre-flight checks, joined by '; ' ('' when all pass); with ``s`` the
    offboard-loss check's verdict too."""
    out = []
    if not own_fresh(i, p):
        out.append("mocap of self stale")
    elif i.fence_violation:
        out.append("vehicle outside the geofence: " + i.fence_violation)
    if i.mocap_fault:
        out.append(i.mocap_fault)
    if not target_fresh(i, p):
        out.append("mocap of target stale")
    if not i.heartbeat_age_s <= p.heartbeat_timeout_s:
        out.append("no autopilot heartbeat")
    if i.armed:
        out.append("vehicle already armed")
    if i.in_air:
        out.append("vehicle reports in air")
    if not i.armable:
        out.append("autopilot not armable (pre-arm checks)")
    if s is not None and (ll := link_loss_problem(s)):
        out.append(ll)
    return "; ".join(out)


# ---------------------------------------------------------------------------------------------
# triggers: name -> (doc, predicate). A predicate returns the reason text when it holds, else None.

Pred = Callable[[State, Inputs, SupervisorParams], "str | None"]


def _in_state_s(s: State, i: Inputs) -> float:
    return i.now_s - s.entered_s


def _cmd(name: str) -> Pred:
    return lambda s, i, p: f"{name} command" if i.command == name else None


def _t_failsafe(s, i, p):
    return None if i.failsafe_reason is None else (i.failsafe_reason or "failsafe")


def _t_shutdown_timeout(s, i, p):
    if s.shutdown_s is not None and i.now_s - s.shutdown_s > p.shutdown_timeout_s:
        return f"shutdown: landing did not finish within {p.shutdown_timeout_s:g} s"
    return None


def _t_mocap_lost(s, i, p):
    if own_fresh(i, p):
        return None
    age = "no sample" if math.isinf(i.own_age_s) else f"{i.own_age_s:.2f} s > {p.mocap_timeout_s:g} s"
    return f"mocap of self stale ({age})"


def _t_target_lost(s, i, p):
    return None if target_fresh(i, p) else "mocap of target stale"


def _t_offboard_left(s, i, p):
    if i.offboard_mode:
        return None
    return f"autopilot left offboard (now {i.flight_mode or 'unknown'}): not fighting for control"


def _t_disarmed(s, i, p):
    if not i.armed and _in_state_s(s, i) > p.disarmed_grace_s:
        return "vehicle disarmed by someone else"
    return None


def _t_connected_armed(s, i, p):
    if i.connected and (i.armed or i.in_air):
        return "vehicle already armed or in the air at start-up: not taking control"
    return None


def _t_forwarded(s, i, p):
    if not p.mocap_forward:
        return "mocap forwarding off"
    if i.poses_forwarded >= p.forward_poses_needed:
        return f"{i.poses_forwarded} poses forwarded to the autopilot"
    return None


def _t_checks_fail(s, i, p):
    return preflight_problems(i, p, s) or None


def _t_checks_report(s, i, p):
    problems = preflight_problems(i, p, s)
    if problems and _in_state_s(s, i) > p.preflight_report_s and problems != s.reported:
        return problems
    return None


def _t_refused(kind: str, last: bool) -> Pred:
    limit = (lambda p: p.arm_attempts) if kind == ARM else (lambda p: p.offboard_attempts)

    def pred(s, i, p):
        text = s.outcome(kind)
        if not text or (s.attempts >= limit(p)) != last:
            return None
        return text

    return pred


def _t_retry_due(kind: str) -> Pred:
    limit = (lambda p: p.arm_attempts) if kind == ARM else (lambda p: p.offboard_attempts)

    def pred(s, i, p):
        if (
            0 < s.attempts < limit(p)
            and not s.pending_kind(kind)
            and s.outcome(kind) is None
            and s.acked_s is None
            and s.retry_at_s != -math.inf  # only after a refusal
            and i.now_s >= s.retry_at_s
        ):
            return f"{kind} retry {s.attempts + 1} of {limit(p)}"
        return None

    return pred


def _t_arm_acked(s, i, p):
    return "arm acknowledged" if s.outcome(ARM) == "" else None


def _t_arm_not_confirmed(s, i, p):
    if s.acked_s is not None and not i.armed and i.now_s - s.acked_s > p.arm_confirm_timeout_s:
        return f"arm acknowledged but telemetry does not show armed within {p.arm_confirm_timeout_s:g} s"
    return None


def _t_warmup_done(s, i, p):
    if _in_state_s(s, i) >= p.setpoint_warmup_s and i.setpoints_sent > 0:
        return f"{i.setpoints_sent} setpoints streamed"
    return None


def _t_offboard_timeout(s, i, p):
    if not i.offboard_mode and _in_state_s(s, i) > p.offboard_confirm_timeout_s:
        return (
            f"autopilot did not enter offboard within {p.offboard_confirm_timeout_s:g} s "
            f"(mode {i.flight_mode or 'unknown'})"
        )
    return None


def _t_takeoff_done(s, i, p):
    if _in_state_s(s, i) > p.takeoff_min_s and i.takeoff_done:
        return f"reached z_d = {p.altitude_m:g} m"
    return None


def _t_takeoff_timeout(s, i, p):
    return "take-off timeout" if _in_state_s(s, i) > p.takeoff_timeout_s else None


def _t_touchdown_done(s, i, p):
    if i.touchdown and (
        not i.in_air or (s.touchdown_s is not None and i.now_s - s.touchdown_s > p.touchdown_disarm_s)
    ):
        return "touchdown"
    return None


def _t_touchdown_seen(s, i, p):
    return "touchdown, still in air" if i.touchdown and s.touchdown_s is None else None


def _t_land_timeout(s, i, p):
    if not i.touchdown and _in_state_s(s, i) > p.land_timeout_s:
        return f"landing did not finish within {p.land_timeout_s:g} s"
    return None


def _t_disarm_confirmed(s, i, p):
    return "disarmed" if not i.armed and not s.pending_kind(ARM) else None


def _t_disarm_retry(overdue: bool) -> Pred:
    def pred(s, i, p):
        if not i.armed or s.pending_kind(DISARM) or i.now_s - s.last_disarm_s < p.disarm_retry_s:
            return None
        if (_in_state_s(s, i) > p.disarm_timeout_s) != overdue:
            return None
        return "still armed"

    return pred


def _t_on_ground(s, i, p):
    if not i.armed and not i.in_air and _in_state_s(s, i) > p.on_ground_settle_s:
        return "vehicle on the ground and disarmed"
    return None


def _t_link_lost(s, i, p):
    if s.link_lost_since_s is None and i.connected and i.link_age_s > p.link_timeout_s:
        return (
            f"autopilot link lost: nothing from the autopilot for {i.link_age_s:.2f} s; "
            "setpoints not counted as sent"
        )
    return None


def _t_link_back(s, i, p):
    since = s.link_lost_since_s
    # back once a heartbeat newer than the loss is in: its mode, not the one from before the
    # loss, is what the rules read next
    if since is not None and i.link_age_s <= p.link_timeout_s and i.heartbeat_age_s < i.now_s - since:
        return f"autopilot link back after {i.now_s - since:.1f} s (mode {i.flight_mode or 'unknown'})"
    return None


def _t_link_loss_recheck(s, i, p):
    if s.pending_kind(READ_LINK_LOSS) or i.now_s - s.link_loss_read_s < p.link_loss_recheck_s:
        return None
    return "offboard-loss parameters read again"


def _t_exit_due(s, i, p):
    return "exit" if not s.exited and i.now_s >= s.exit_at_s and not s.pending else None


TRIGGERS: dict[str, tuple[str, Pred]] = {
    "start": ("command `start`", _cmd("start")),
    "land": ("command `land`", _cmd("land")),
    "hold": ("command `hold`", _cmd("hold")),
    "abort": ("command `abort`", _cmd("abort")),
    "failsafe tripped": ("the control or safety thread tripped the failsafe", _t_failsafe),
    "control died": (
        "the control thread is dead",
        lambda s, i, p: "control thread died" if i.control_died else None,
    ),
    "loop overrun": (
        "the control loop missed its budget",
        lambda s, i, p: "control loop stalled (no tick within its budget)" if i.loop_stalled else None,
    ),
    "shutdown timeout": ("`mission.shutdown_timeout_s` after SIGTERM/SIGINT", _t_shutdown_timeout),
    "shutdown": (
        "SIGTERM/SIGINT received",
        lambda s, i, p: "shutdown requested" if i.shutdown_requested else None,
    ),
    "offboard left": ("the heartbeat no longer shows the offboard mode", _t_offboard_left),
    "disarmed by someone": (
        "telemetry shows disarmed for longer than `disarmed_grace_s` in this state",
        _t_disarmed,
    ),
    "mocap lost": ("own mocap older than `safety.mocap_timeout_s`", _t_mocap_lost),
    "target lost": ("target mocap older than `safety.target_timeout_s`", _t_target_lost),
    "peer lost": ("a peer is lost in the air", lambda s, i, p: "peer lost" if i.peer_lost else None),
    "connected armed": ("connected, and the vehicle is armed or in the air", _t_connected_armed),
    "connected": (
        "MAVSDK connected, first telemetry in",
        lambda s, i, p: "autopilot connected" if i.connected else None,
    ),
    "mocap fresh": (
        "own and target mocap fresh",
        lambda s, i, p: "fresh mocap of self and target" if own_fresh(i, p) and target_fresh(i, p) else None,
    ),
    "poses forwarded": ("`forward_poses_needed` poses forwarded (or forwarding off)", _t_forwarded),
    "checks pass": (
        "every pre-flight check passes",
        lambda s, i, p: "pre-flight checks passed" if not preflight_problems(i, p, s) else None,
    ),
    "checks fail": ("a pre-flight check fails", _t_checks_fail),
    "checks fail (report)": (
        "checks fail for `preflight_report_s`, with a text not reported yet",
        _t_checks_report,
    ),
    "start (accept mocap)": (
        "command `start` while the own track re-established after a jump waits to be accepted",
        lambda s, i, p: "start command" if i.command == "start" and i.mocap_accept_needed else None,
    ),
    "autostart": (
        "`mission.autostart` and not used yet",
        lambda s, i, p: "autostart" if s.autostart_pending else None,
    ),
    "armed": (
        "telemetry shows armed",
        lambda s, i, p: "armed; streaming setpoints before offboard" if i.armed else None,
    ),
    "arm acknowledged": ("the arm command was accepted", _t_arm_acked),
    "arm refused": ("the arm was refused or unanswered, attempts left", _t_refused(ARM, last=False)),
    "arm refused (last)": ("the arm was refused or unanswered, no attempt left", _t_refused(ARM, last=True)),
    "arm retry due": ("`arm_retry_backoff_s` after a refusal", _t_retry_due(ARM)),
    "arm not confirmed": ("acknowledged, not armed after `arm_confirm_timeout_s`", _t_arm_not_confirmed),
    "warm-up done": ("`setpoint_warmup_s` in state and setpoints sent", _t_warmup_done),
    "offboard seen": (
        "the heartbeat shows the offboard mode",
        lambda s, i, p: f"autopilot in {i.flight_mode}" if i.offboard_mode else None,
    ),
    "offboard refused": (
        "offboard start refused or unanswered, attempts left",
        _t_refused(START_OFFBOARD, last=False),
    ),
    "offboard refused (last)": (
        "offboard start refused or unanswered, no attempt left",
        _t_refused(START_OFFBOARD, last=True),
    ),
    "offboard retry due": ("`arm_retry_backoff_s` after a refusal", _t_retry_due(START_OFFBOARD)),
    "offboard timeout": ("mode not seen `offboard_confirm_timeout_s` after entering", _t_offboard_timeout),
    "take-off done": ("the ramp is over and z is within tolerance of z_d", _t_takeoff_done),
    "take-off timeout": ("`takeoff_timeout_s` in take-off", _t_takeoff_timeout),
    "touchdown": ("touchdown and not in air (or `touchdown_disarm_s` since touchdown)", _t_touchdown_done),
    "touchdown, in air": ("touchdown first seen, telemetry still in air", _t_touchdown_seen),
    "land timeout": ("`mission.land_timeout_s` without touchdown", _t_land_timeout),
    "disarm confirmed": ("telemetry shows disarmed and no arm is outstanding", _t_disarm_confirmed),
    "still armed (overdue)": (
        "armed after `mission.disarm_timeout_s`, `disarm_retry_s` since the last request",
        _t_disarm_retry(overdue=True),
    ),
    "still armed": ("armed, `disarm_retry_s` since the last request", _t_disarm_retry(overdue=False)),
    "on the ground": ("disarmed and not in air for `on_ground_settle_s`", _t_on_ground),
    "landed": ("always (the next step)", lambda s, i, p: "landed, checking again"),
    "exit due": ("the exit time has come and no command is outstanding", _t_exit_due),
    "offboard-loss recheck due": (
        "no offboard-loss read outstanding and `link_loss_recheck_s` since the last",
        _t_link_loss_recheck,
    ),
    "link lost": ("connected, and nothing from the autopilot for `link_timeout_s`", _t_link_lost),
    "link back": ("after a loss: messages again, and a heartbeat newer than the loss", _t_link_back),
}

#: the events every state's table lists (accepted or ignored), besides the commands
EVENTS = (
    "mocap lost",
    "target lost",
    "peer lost",
    "offboard left",
    "disarmed by someone",
    "shutdown",
    "loop overrun",
    "arm refused",
    "offboard refused",
    "link lost",
    "link back",
)


# ---------------------------------------------------------------------------------------------
# the transition table


@dataclass(frozen=True)
class Rule:
    """What one trigger does in one state.

    ``to``: next state (None: stay). ``do``: action specs, in order; the kinds above, plus
    ``phase:P``, ``failsafe:land|hold|configured``, ``error:TEMPLATE`` (fields ``{reason}``,
    ``{state}``), ``stop_offboard?`` (only if our offboard is active or the mode is ours) and the
    bookkeeping ``=NAME`` (state only, nothing emitted). A rule with no ``to`` and no ``do`` is
    *ignored*: listed for the record, never matched. ``reason``: template of the transition
    reason (default: the trigger's)."""

    on: str
    to: str | None
    do: tuple[str, ...]
    doc: str
    reason: str = ""

    @property
    def ignored(self) -> bool:
        return self.to is None and not self.do


def _r(on: str, to: str | None, do: str = "", doc: str = "", reason: str = "") -> Rule:
    return Rule(on, to, tuple(x for x in do.split() if x), doc, reason)


def _ignored(on: str, doc: str) -> Rule:
    return Rule(on, None, (), doc)


def _refuse(cmd: str, why: str) -> Rule:
    return Rule(cmd, None, (f"error:{cmd} ignored in state {{state}}: {why}",), "reported, nothing else")


# Error templates are one token each in _r()'s `do` (split on spaces), so they are built as Rules.
def _with_error(
    on: str, to: str | None, before: str, error: str, after: str = "", doc: str = "", reason: str = ""
):
    return Rule(on, to, (*before.split(), f"error:{error}", *after.split()), doc, reason)


_SHUTDOWN_GROUND = _r("shutdown", ms.SHUTDOWN, "exit_now", "not commanding: exit at once")
_DIED_GROUND = _r(
    "control died", ms.SHUTDOWN, "exit_now", "nothing to land: exit (systemd restarts the daemon)"
)
_PEER_IGNORED = _ignored("peer lost", "the planner drops it and avoids its last position; no mission change")
_NOT_FLYING = "not flying"


def _ground_commands(state: str) -> tuple[Rule, ...]:
    return (
        _refuse("start", "starts only from `ready`"),
        _refuse("land", "on the ground"),
        _refuse("hold", _NOT_FLYING),
        _refuse("abort", "nothing to abort"),
    )


def _ground_ignored(*skip: str) -> tuple[Rule, ...]:
    docs = {
        "mocap lost": "no effect here",
        "target lost": "no effect here",
        "offboard left": "not in offboard",
        "disarmed by someone": "not armed",
        "loop overrun": "nothing commanded: the watchdog matters once the loop sends",
        "arm refused": "no arm outstanding here",
        "offboard refused": "no offboard start here",
    }
    return (*(_ignored(e, d) for e, d in docs.items() if e not in skip), _PEER_IGNORED)


#: the rules every commanding state begins with: the fast path's verdicts first
_FAILSAFE_FOLLOW = _r("failsafe tripped", ms.FAILSAFE, "", "follow the fast path (it has stopped sending)")
_LOOP_FAILSAFE = _r(
    "loop overrun", ms.FAILSAFE, "failsafe:configured", "trip the failsafe (the safety thread does too)"
)
_MOCAP_FAILSAFE = _r(
    "mocap lost", ms.FAILSAFE, "failsafe:configured", "trip the failsafe (the control thread does too)"
)
_DIED_FAILSAFE = _r(
    "control died", ms.FAILSAFE, "failsafe:configured", "trip the failsafe (the dying thread does too)"
)
_ABORT = _r("abort", ms.FAILSAFE, "failsafe:land", "stop offboard, autopilot LAND")
_SHUTDOWN_TIMEOUT = _r("shutdown timeout", ms.SHUTDOWN, "failsafe:land =exit_grace", "autopilot LAND, exit")
_PASSIVE_LEFT = _with_error(
    "offboard left",
    ms.PASSIVE,
    "release_control",
    "passive: {reason}",
    doc="do not fight the pilot: stop, no mode command",
)
_PASSIVE_DISARMED = _with_error(
    "disarmed by someone",
    ms.PASSIVE,
    "release_control",
    "passive: {reason}",
    doc="stop sending, no mode command",
)
_TARGET_HOLD = _ignored(
    "target lost", "the control step holds where it is, facing the target's last position"
)

_ABORT_ON_GROUND = "stop_commanding stop_offboard? disarm"


def _flying(state: str) -> tuple[Rule, ...]:
    """TAKEOFF, TRACK, HOLD: the shared rules, then each one's own."""
    own: dict[str, tuple[Rule, ...]] = {
        ms.TAKEOFF: (
            _r("hold", ms.HOLD, "phase:hold", "hover where it is"),
            _refuse("start", "already flying"),
            _r("take-off done", ms.TRACK, "phase:track", "the planner flies"),
            _with_error(
                "take-off timeout",
                ms.HOLD,
                "phase:hold",
                "take-off did not reach z_d in time: holding",
                doc="hover where it is",
            ),
        ),
        ms.TRACK: (
            _r("hold", ms.HOLD, "phase:hold", "hover where it is"),
            _refuse("start", "already tracking"),
        ),
        ms.HOLD: (
            _r("start", ms.TRACK, "phase:track", "resume tracking"),
            _refuse("hold", "already holding"),
        ),
    }
    return (
        _FAILSAFE_FOLLOW,
        _PASSIVE_LEFT,
        _PASSIVE_DISARMED,
        _LOOP_FAILSAFE,
        _DIED_FAILSAFE,
        _MOCAP_FAILSAFE,
        _ABORT,
        _SHUTDOWN_TIMEOUT,
        _r("shutdown", ms.LAND, "phase:land", "land on our controller, then exit"),
        _r("land", ms.LAND, "phase:land", "land where it is on our controller"),
        *own[state],
        _TARGET_HOLD,
        _PEER_IGNORED,
        _ignored("arm refused", "no arm outstanding here"),
        _ignored("offboard refused", "late answer: the mode decides"),
    )


def _before_takeoff_common(state: str) -> tuple[Rule, ...]:
    """WARMUP and OFFBOARD: armed on the ground, streaming setpoints."""
    return (
        _FAILSAFE_FOLLOW,
        _LOOP_FAILSAFE,
        _DIED_FAILSAFE,
        _MOCAP_FAILSAFE,
        _ABORT,
        _SHUTDOWN_TIMEOUT,
        _r(
            "shutdown",
            ms.DISARM,
            _ABORT_ON_GROUND,
            "on the ground: stop, disarm, then exit",
            reason="shutdown on the ground",
        ),
        _r(
            "land",
            ms.DISARM,
            _ABORT_ON_GROUND,
            "not in the air yet: stop, disarm (acted on at once, never latched)",
            reason=f"land command during {state}",
        ),
        _r(
            "disarmed by someone",
            ms.DISARM,
            "stop_commanding stop_offboard?",
            "stop sending",
            reason=f"disarmed during {state}",
        ),
        _refuse("start", "already starting"),
        _refuse("hold", "not in the air yet"),
    )


TABLE: dict[str, tuple[Rule, ...]] = {
    ms.CONNECT: (
        _SHUTDOWN_GROUND,
        _DIED_GROUND,
        _r(
            "connected armed",
            ms.PASSIVE,
            "=autostart_used",
            "someone else flies: never take control; autostart off",
        ),
        _r("connected", ms.WAIT_MOCAP, "", ""),
        *_ground_commands(ms.CONNECT),
        *_ground_ignored(),
    ),
    ms.WAIT_MOCAP: (
        _SHUTDOWN_GROUND,
        _DIED_GROUND,
        _r("mocap fresh", ms.FORWARD_MOCAP, "", "the pose goes to the autopilot (it did since connecting)"),
        *_ground_commands(ms.WAIT_MOCAP),
        *_ground_ignored(),
    ),
    ms.FORWARD_MOCAP: (
        _SHUTDOWN_GROUND,
        _DIED_GROUND,
        _r("mocap lost", ms.WAIT_MOCAP, "", ""),
        _r(
            "poses forwarded",
            ms.PREFLIGHT,
            "=link_loss_pending read_link_loss",
            "the estimator has a pose; read and check the offboard-loss parameters",
        ),
        *_ground_commands(ms.FORWARD_MOCAP),
        *_ground_ignored("mocap lost"),
    ),
    ms.PREFLIGHT: (
        _SHUTDOWN_GROUND,
        _DIED_GROUND,
        _r("mocap lost", ms.WAIT_MOCAP, "", ""),
        _r("checks pass", ms.READY, "", ""),
        _with_error(
            "start (accept mocap)",
            None,
            "accept_mocap",
            "mocap of self: new track accepted by {reason}; send start again to fly",
            doc="accept the new own track (docs/mocap-faults.md); the checks run again",
        ),
        _with_error("checks fail (report)", None, "", "pre-flight: {reason}", "=reported", doc="report once"),
        _refuse("start", "pre-flight checks fail"),
        _refuse("land", "on the ground"),
        _refuse("hold", _NOT_FLYING),
        _refuse("abort", "nothing to abort"),
        _r("offboard-loss recheck due", None, "read_link_loss", "read and check them again"),
        *_ground_ignored("mocap lost"),
    ),
    ms.READY: (
        _SHUTDOWN_GROUND,
        _DIED_GROUND,
        _r("mocap lost", ms.WAIT_MOCAP, "", "", reason="mocap lost while ready: {reason}"),
        _r("target lost", ms.WAIT_MOCAP, "", "", reason="mocap lost while ready: {reason}"),
        _r("checks fail", ms.PREFLIGHT, "", "", reason="pre-flight check failed: {reason}"),
        _r(
            "start",
            ms.ARM,
            "rotate_flight_log =ground_z clear_failsafe phase:idle arm =autostart_used",
            "new flight log; record the ground; arm (attempt 1)",
        ),
        _r(
            "autostart",
            ms.ARM,
            "rotate_flight_log =ground_z clear_failsafe phase:idle arm =autostart_used",
            "as `start`, once per process",
        ),
        _refuse("land", "on the ground"),
        _refuse("hold", _NOT_FLYING),
        _refuse("abort", "nothing to abort"),
        _r(
            "offboard-loss recheck due",
            None,
            "read_link_loss",
            "read and check them again (a refusal makes `checks fail`)",
        ),
        *_ground_ignored("mocap lost", "target lost"),
    ),
    ms.ARM: (
        _FAILSAFE_FOLLOW,
        _ABORT,
        _SHUTDOWN_TIMEOUT,
        _r(
            "shutdown",
            ms.DISARM,
            "disarm",
            "on the ground: disarm, then exit",
            reason="shutdown on the ground",
        ),
        _r(
            "control died",
            ms.DISARM,
            "disarm",
            "no control loop: never take off",
            reason="arming stopped: {reason}",
        ),
        _r(
            "land",
            ms.DISARM,
            "disarm",
            "stop arming: disarm (acted on at once)",
            reason="land command while arming",
        ),
        _r(
            "mocap lost",
            ms.DISARM,
            "disarm",
            "never take off without mocap",
            reason="arming stopped: {reason}",
        ),
        _r(
            "target lost",
            ms.DISARM,
            "disarm",
            "never take off without the target",
            reason="arming stopped: {reason}",
        ),
        _r("armed", ms.WARMUP, "start_commanding", "stream idle setpoints"),
        _with_error(
            "arm refused (last)",
            ms.DISARM,
            "",
            "arming failed after {attempts} attempts: {reason}",
            "=clear_outcome disarm",
            doc="make sure it stays disarmed",
            reason="arming failed",
        ),
        _r("arm refused", None, "=backoff =clear_outcome", "retry after `arm_retry_backoff_s`"),
        _r("arm acknowledged", None, "=acked =clear_outcome", "wait for telemetry to show armed"),
        _with_error(
            "arm not confirmed",
            ms.DISARM,
            "",
            "{reason}",
            "disarm",
            doc="make sure it stays disarmed",
            reason="arming not confirmed",
        ),
        _r("arm retry due", None, "arm", "arm again"),
        _refuse("start", "already starting"),
        _refuse("hold", "not in the air yet"),
        _ignored("loop overrun", "nothing commanded yet: the watchdog matters once the loop sends"),
        _ignored("offboard left", "not in offboard yet"),
        _ignored("disarmed by someone", "not armed yet"),
        _ignored("offboard refused", "no offboard start here"),
        _PEER_IGNORED,
    ),
    ms.WARMUP: (
        *_before_takeoff_common("warm-up"),
        _r("warm-up done", ms.OFFBOARD, "start_offboard", "ask for the offboard mode (attempt 1)"),
        _ignored("target lost", "the take-off goes on; the control step holds facing the last position"),
        _ignored("offboard left", "not in offboard yet"),
        _ignored("arm refused", "already armed"),
        _ignored("offboard refused", "no offboard start here"),
        _PEER_IGNORED,
    ),
    ms.OFFBOARD: (
        *_before_takeoff_common("offboard start"),
        _r("offboard seen", ms.TAKEOFF, "phase:takeoff", "ramp up to z_d"),
        _with_error(
            "offboard refused (last)",
            ms.DISARM,
            "",
            "offboard refused: {reason}",
            _ABORT_ON_GROUND + " =clear_outcome",
            doc="stop, disarm",
            reason="offboard refused",
        ),
        _r("offboard refused", None, "=backoff =clear_outcome", "retry after `arm_retry_backoff_s`"),
        _r("offboard retry due", None, "start_offboard", "ask again"),
        _with_error(
            "offboard timeout",
            ms.DISARM,
            "",
            "{reason}",
            _ABORT_ON_GROUND,
            doc="stop, disarm",
            reason="offboard not confirmed",
        ),
        _ignored("target lost", "the take-off goes on; the control step holds facing the last position"),
        _ignored("offboard left", "waits for the mode (see offboard timeout)"),
        _ignored("arm refused", "already armed"),
        _PEER_IGNORED,
    ),
    ms.TAKEOFF: _flying(ms.TAKEOFF),
    ms.TRACK: _flying(ms.TRACK),
    ms.HOLD: _flying(ms.HOLD),
    ms.LAND: (
        _FAILSAFE_FOLLOW,
        _PASSIVE_LEFT,
        _LOOP_FAILSAFE,
        _DIED_FAILSAFE,
        _MOCAP_FAILSAFE,
        _ABORT,
        _SHUTDOWN_TIMEOUT,
        _r("touchdown", ms.DISARM, "disarm", "disarm"),
        _r("touchdown, in air", None, "=touchdown", "disarm after `touchdown_disarm_s` at the latest"),
        _r(
            "disarmed by someone",
            ms.DISARM,
            "",
            "the land detector disarmed it, or someone else did",
            reason="disarmed while landing",
        ),
        _r("land timeout", ms.FAILSAFE, "failsafe:land", "autopilot LAND"),
        _ignored("shutdown", "already landing; exits once disarmed"),
        _ignored("land", "already landing"),
        _refuse("hold", "landing"),
        _refuse("start", "landing"),
        _TARGET_HOLD,
        _PEER_IGNORED,
        _ignored("arm refused", "no arm outstanding here"),
        _ignored("offboard refused", "late answer: the mode decides"),
    ),
    ms.DISARM: (
        _FAILSAFE_FOLLOW,
        _LOOP_FAILSAFE,
        _DIED_FAILSAFE,
        _MOCAP_FAILSAFE,
        _ABORT,
        _SHUTDOWN_TIMEOUT,
        _r(
            "disarm confirmed",
            ms.LANDED,
            "stop_commanding phase:idle stop_offboard?",
            "leave offboard on the ground: MAVSDK would re-send our setpoint, the next arming be refused",
        ),
        _with_error(
            "still armed (overdue)",
            None,
            "",
            "disarm not confirmed in time; still trying",
            "disarm",
            doc="report, disarm again",
        ),
        _r("still armed", None, "disarm", "disarm again"),
        _ignored("shutdown", "exits once disarmed"),
        _ignored("land", "already on the ground"),
        _refuse("hold", "on the ground"),
        _refuse("start", "still disarming"),
        _ignored("offboard left", "on the ground"),
        _ignored("disarmed by someone", "being disarmed"),
        _ignored("target lost", "no effect on the ground"),
        _PEER_IGNORED,
        _ignored("arm refused", "being disarmed"),
        _ignored("offboard refused", "being disarmed"),
    ),
    ms.LANDED: (
        _SHUTDOWN_GROUND,
        _DIED_GROUND,
        *_ground_commands(ms.LANDED),
        _r(
            "landed",
            ms.PREFLIGHT,
            "=link_loss_pending read_link_loss",
            "check again for the next flight, the offboard-loss parameters too",
        ),
        *_ground_ignored(),
    ),
    ms.FAILSAFE: (
        _r("shutdown", ms.SHUTDOWN, "=exit_grace", "exit (after `exit_grace_s`)"),
        _r("on the ground", ms.LANDED, "clear_failsafe", "the autopilot has landed it"),
        _refuse("start", "land and disarm first"),
        _refuse("land", "the autopilot is in charge"),
        _refuse("hold", "the autopilot is in charge"),
        _ignored("abort", "already failed safe"),
        _ignored("failsafe tripped", "already failed safe"),
        *(
            _ignored(e, "the autopilot is in charge")
            for e in EVENTS
            if e not in ("shutdown", "peer lost", "link lost", "link back")
        ),
        _PEER_IGNORED,
    ),
    ms.PASSIVE: (
        _r("shutdown", ms.SHUTDOWN, "exit_now", "not commanding: exit at once"),
        _r("on the ground", ms.LANDED, "clear_failsafe", "someone else has landed it"),
        _refuse("start", "someone else flies"),
        _refuse("land", "someone else flies"),
        _refuse("hold", "someone else flies"),
        _refuse("abort", "someone else flies"),
        *(
            _ignored(e, "someone else flies")
            for e in EVENTS
            if e not in ("shutdown", "peer lost", "link lost", "link back")
        ),
        _PEER_IGNORED,
    ),
    ms.SHUTDOWN: (
        _r("exit due", None, "exit =exited", "the daemon exits"),
        *(_ignored(c, "exiting") for c in COMMANDS),
        *(_ignored(e, "exiting") for e in EVENTS),
    ),
}


_LINK_LOST = _with_error(
    "link lost",
    None,
    "",
    "{reason}",
    "=link_lost",
    doc="report; setpoints sent meanwhile are not counted as sent (the published state shows the "
    "vehicle unhealthy); nothing reaches the autopilot, whose own offboard-loss failsafe decides",
)
_LINK_BACK = _with_error(
    "link back",
    None,
    "",
    "{reason}",
    "=link_back",
    doc="report; the fresh heartbeat decides: still offboard, the flight goes on; "
    "left offboard, `offboard left` makes it passive (never re-taking control)",
)
# shutdown lists every event as ignored already
TABLE = {
    state: (
        (*rules, _ignored("link lost", "not connected yet"), _ignored("link back", "not connected yet"))
        if state == ms.CONNECT
        else rules
        if state == ms.SHUTDOWN
        else (*rules, _LINK_LOST, _LINK_BACK)
    )
    for state, rules in TABLE.items()
}

#: state -> the rules of :data:`TABLE` that can match, in the table's order, each with its
#: trigger's test (the ignored ones are listed for the record only): what :func:`step` walks
_MATCHING: dict[str, tuple[tuple[Rule, Callable], ...]] = {}


def _matching(state: str) -> tuple[tuple[Rule, Callable], ...]:
    """The rules of ``state`` that can match and their triggers' tests (built on first use)."""
    rules = _MATCHING.get(state)
    if rules is None:
        rules = _MATCHING[state] = tuple((r, TRIGGERS[r.on][1]) for r in TABLE[state] if not r.ignored)
    return rules


def allowed_transitions() -> dict[str, frozenset[str]]:
    """state -> the states its rules can move to: what :data:`mission.ALLOWED` must equal. The
    fast path's own move to FAILSAFE is covered: every state it can trip in follows it here."""
    out = {}
    for state, rules in TABLE.items():
        out[state] = frozenset(r.to for r in rules if r.to is not None and r.to != state)
    return out


# ---------------------------------------------------------------------------------------------
# step


def _bookkeep(s: State, i: Inputs, p: SupervisorParams) -> tuple[State, list[Action]]:
    """Before the rules, in every state: take in the answers to async actions (each refusal or
    time-out reported once), and note the first sight of a shutdown request."""
    out: list[Action] = []
    if not i.results and not s.pending and (s.shutdown_s is not None or not i.shutdown_requested):
        return s, out  # nothing to take in: the state as it is (the usual step)
    pending = list(s.pending)
    outcomes = list(s.outcomes)
    link_loss = s.link_loss
    for r in i.results:
        match = next((q for q in pending if q.seq == r.seq and q.kind == r.kind), None)
        if match is None:
            continue  # the answer to a command that already timed out: it was reported then
        pending.remove(match)
        if r.kind == READ_LINK_LOSS:
            # a verdict, not a command: the pre-flight checks report it
            link_loss = "" if r.ok else (r.detail or "offboard-loss check refused")
            continue
        outcomes = [o for o in outcomes if o[0] != r.kind]
        outcomes.append((r.kind, "" if r.ok else (r.detail or f"{r.kind} refused")))
        if not r.ok:
            out.append(Action(ERROR, text=r.detail or f"{r.kind} refused"))
    for q in list(pending):
        if i.now_s - q.since_s > p.command_timeout_s:
            pending.remove(q)
            text = f"{q.kind}: no answer within {p.command_timeout_s:g} s"
            if q.kind == READ_LINK_LOSS:
                link_loss = (
                    f"offboard-loss check: the parameters did not arrive within {p.command_timeout_s:g} s"
                )
                continue
            outcomes = [o for o in outcomes if o[0] != q.kind]
            outcomes.append((q.kind, text))
            out.append(Action(ERROR, text=text))
    shutdown_s = s.shutdown_s
    if i.shutdown_requested and shutdown_s is None:
        shutdown_s = i.now_s
    s = replace(
        s, pending=tuple(pending), outcomes=tuple(outcomes), shutdown_s=shutdown_s, link_loss=link_loss
    )
    return s, out


def _enter(s: State, new: str, reason: str, now_s: float) -> State:
    return replace(
        s,
        mission=new,
        entered_s=now_s,
        reason=reason,
        outcomes=(),
        attempts=0,
        retry_at_s=-math.inf,
        acked_s=None,
        touchdown_s=None,
        reported="",
        exit_at_s=now_s if new == ms.SHUTDOWN else math.inf,
    )


def _async(s: State, kind: str, now_s: float, out: list[Action]) -> State:
    if s.pending_kind(kind):
        return s  # never a second request while one is outstanding
    out.append(Action(kind, seq=s.seq))
    s = replace(s, seq=s.seq + 1, pending=(*s.pending, Pending(kind, s.seq, now_s)))
    if kind in (ARM, START_OFFBOARD):
        s = replace(s, attempts=s.attempts + 1, retry_at_s=-math.inf)
    if kind == DISARM:
        s = replace(s, last_disarm_s=now_s)
    if kind == READ_LINK_LOSS:
        s = replace(s, link_loss_read_s=now_s)
    return s


def _apply(
    rule: Rule, old: State, s: State, i: Inputs, p: SupervisorParams, reason: str, out: list[Action]
) -> State:
    """Carry out one rule: the state's bookkeeping and the actions, in the rule's order, then
    the transition, then an exit."""
    enter_reason = (rule.reason or "{reason}").format(reason=reason, state=old.mission)
    if rule.to is not None and rule.to != old.mission:
        s = _enter(s, rule.to, enter_reason, i.now_s)
    fmt = {"reason": reason, "state": old.mission, "attempts": old.attempts}
    late: list[Action] = []  # EXIT comes after the transition
    for spec in rule.do:
        if spec.startswith("error:"):
            out.append(Action(ERROR, text=spec[len("error:") :].format(**fmt)))
        elif spec.startswith("phase:"):
            phase = spec[len("phase:") :]
            ground = s.ground_z_m if phase in (PHASE_IDLE, PHASE_TAKEOFF, PHASE_LAND) else None
            out.append(Action(SET_PHASE, phase=phase, ground_z_m=ground))
        elif spec.startswith("failsafe:"):
            how = spec[len("failsafe:") :]
            out.append(
                Action(TRIP_FAILSAFE, text=reason, failsafe=p.failsafe_action if how == "configured" else how)
            )
        elif spec in (ARM, DISARM, START_OFFBOARD, STOP_OFFBOARD, READ_LINK_LOSS):
            s = _async(s, spec, i.now_s, out)
        elif spec == "stop_offboard?":
            if i.offboard_plugin_active or i.offboard_mode:
                s = _async(s, STOP_OFFBOARD, i.now_s, out)
        elif spec in (
            START_COMMANDING,
            STOP_COMMANDING,
            CLEAR_FAILSAFE,
            RELEASE_CONTROL,
            ROTATE_LOG,
            ACCEPT_MOCAP,
        ):
            out.append(Action(spec, text=reason if spec == RELEASE_CONTROL else ""))
        elif spec == EXIT:
            late.append(Action(EXIT))
        elif spec == "exit_now":
            if not s.pending:  # else the SHUTDOWN state's exit rule waits for the answers
                late.append(Action(EXIT))
                s = replace(s, exited=True)
        elif spec == "=ground_z":
            s = replace(s, ground_z_m=s.ground_z_m if i.own_z_m is None else float(i.own_z_m))
        elif spec == "=autostart_used":
            s = replace(s, autostart_pending=False)
        elif spec == "=backoff":
            s = replace(s, retry_at_s=i.now_s + p.arm_retry_backoff_s)
        elif spec == "=clear_outcome":
            s = replace(s, outcomes=())
        elif spec == "=acked":
            s = replace(s, acked_s=i.now_s)
        elif spec == "=touchdown":
            s = replace(s, touchdown_s=i.now_s)
        elif spec == "=reported":
            s = replace(s, reported=reason)
        elif spec == "=exit_grace":
            s = replace(s, exit_at_s=i.now_s + p.exit_grace_s)
        elif spec == "=exited":
            s = replace(s, exited=True)
        elif spec == "=link_lost":
            s = replace(s, link_lost_since_s=i.now_s - i.link_age_s)
        elif spec == "=link_back":
            s = replace(s, link_lost_since_s=None)
        elif spec == "=link_loss_pending":
            s = replace(s, link_loss=None)
        else:  # pragma: no cover - the table test checks every spec
            raise ValueError(f"unknown action spec {spec!r} in {old.mission}/{rule.on}")
    if rule.to is not None and rule.to != old.mission:
        out.append(Action(ENTER, state=rule.to, text=enter_reason))
    out.extend(late)
    return s


def step(state: State, inputs: Inputs, params: SupervisorParams) -> tuple[State, tuple[Action, ...]]:
    """One decision: the new state and the actions to carry out, in order. Deterministic."""
    s, out = _bookkeep(state, inputs, params)
    applied = None
    for rule, trigger in _matching(s.mission):
        reason = trigger(s, inputs, params)
        if reason is None:
            continue
        s = _apply(rule, state, s, inputs, params, reason, out)
        applied = (rule, reason)
        break
    cmd = inputs.command
    # a rule on "<command> (...)" is a variant of that command's (``start (accept mocap)``)
    taken = None if applied is None else applied[0].on.split(" (", 1)[0]
    if cmd is not None and taken != cmd and _accepts(state.mission, cmd):
        # an earlier rule won the step: the command is not kept for later, and the operator
        # is told (the failsafe, a pilot or a shutdown came first)
        why = "nothing" if applied is None else applied[1]
        out.insert(
            len(out) - _trailing_enter(out),
            Action(ERROR, text=f"{cmd} dropped in state {state.mission}: {why}"),
        )
    return s, tuple(out)


def _accepts(state: str, command: str) -> bool:
    """Whether ``state`` has a rule that acts on ``command`` (not an ignored one)."""
    return any(r.on == command and not r.ignored for r in TABLE[state])


def _trailing_enter(out: list[Action]) -> int:
    """How many actions at the end are the transition and the exit (reports go before them)."""
    n = 0
    for a in reversed(out):
        if a.kind not in (ENTER, EXIT):
            break
        n += 1
    return n


def first_rule(state: State, inputs: Inputs, params: SupervisorParams) -> Rule | None:
    """The rule :func:`step` would apply (None: nothing happens but the bookkeeping)."""
    s, _ = _bookkeep(state, inputs, params)
    for rule, trigger in _matching(s.mission):
        if trigger(s, inputs, params) is not None:
            return rule
    return None


# ---------------------------------------------------------------------------------------------
# the table as reference text


def _fmt_do(state: str, rule: Rule) -> str:
    parts = []
    for spec in rule.do:
        if spec.startswith("error:"):
            text = spec[6:].format(state=state, reason="<reason>", attempts="<n>")
            parts.append(f'error "{text}"')
        elif spec.startswith("="):
            continue
        elif spec == "exit_now":
            parts.append("exit")
        else:
            parts.append(f"`{spec.replace('failsafe:configured', 'failsafe:safety.failsafe')}`")
    return ", ".join(parts)


def table_markdown() -> str:
    """``docs/mission-states.md``: the table, one section per state, in flight order."""
    lines = [
        "# Mission states",
        "",
        "<!-- generated by flightd.vehicle.supervisor.table_markdown(); edit the table there -->",
        "",
        "The mission supervisor (`flightd/vehicle/supervisor.py`) decides when to arm, take off,",
        "land, fail safe and give up control. Once per supervisor period it reads one sample of",
        "its inputs and applies the **first** rule of the current state whose trigger holds; a",
        "rule marked *ignored* is listed for the record and never applies. Commands (`flightd ctl`)",
        "are acted on in the step they arrive or dropped: nothing is latched for later. A command",
        "that an earlier rule beats to its step is reported (`<command> dropped in state ...`).",
        "",
        "In every state, before the rules: each refused or unanswered MAVSDK command (arm, disarm,",
        "offboard start / stop) is reported once as an error; no command is sent again while the",
        "same one is outstanding.",
        "",
        "The control and safety threads trip the failsafe on their own (stale own mocap, geofence,",
        "a bad setpoint, a stalled loop: see the safety section of `docs/daemon.md`); the",
        "supervisor follows (`failsafe tripped`).",
        "",
        "Actions: `phase:P` sets the control phase; `failsafe:A` trips the failsafe with the",
        "autopilot action A (`safety.failsafe`: the configured one); `stop_offboard?` stops",
        "offboard only when our offboard plugin is active or the mode is ours; `release_control`",
        "stops sending and drops the offboard plugin without a mode command (passive);",
        "`read_link_loss` reads the autopilot's offboard-loss parameters and checks the drift they",
        "allow (`safety.link_loss_drift_max_m`, docs/fault-tests.md): a refusal is a pre-flight",
        "problem until a later read passes.",
        "",
        "Flight order:",
        "",
        "```",
        "connect -> wait_mocap -> forward_mocap -> preflight -> ready",
        "  -> arm -> warmup -> offboard -> takeoff -> track <-> hold -> land -> disarm -> landed",
        "failsafe | passive -> landed          shutdown: exit",
        "```",
        "",
        "Triggers:",
        "",
        "| trigger | holds when |",
        "|---|---|",
    ]
    used = {r.on for rules in TABLE.values() for r in rules}
    for name, (doc, _) in TRIGGERS.items():
        if name in used:
            lines.append(f"| {name} | {doc} |")
    for state in ms.STATES:
        lines += ["", f"## `{state}`", "", "| on | next | actions | why |", "|---|---|---|---|"]
        for r in TABLE[state]:
            if r.ignored:
                lines.append(f"| {r.on} | *ignored* | | {r.doc} |")
            else:
                nxt = f"`{r.to}`" if r.to is not None else "(stays)"
                lines.append(f"| {r.on} | {nxt} | {_fmt_do(state, r)} | {r.doc} |")
    lines += [
        "",
        "## Parameters",
        "",
        "`flightd/vehicle/supervisor.py: SupervisorParams`; the daemon fills in the configuration",
        "keys named, the rest are fixed.",
        "",
        "| parameter | default | what |",
        "|---|---|---|",
    ]
    for f in fields(SupervisorParams):
        lines.append(f"| `{f.name}` | {f.default!r} | {f.metadata['doc'].replace('``', '`')} |")
    return "\n".join(lines) + "\n"


__all__ = [
    "ARMED_OR_ARMING",
    "ASYNC_KINDS",
    "COMMANDS",
    "EVENTS",
    "TABLE",
    "TRIGGERS",
    "Action",
    "Inputs",
    "Pending",
    "Result",
    "Rule",
    "State",
    "SupervisorParams",
    "allowed_transitions",
    "first_rule",
    "link_loss_problem",
    "preflight_problems",
    "step",
    "table_markdown",
]


if __name__ == "__main__":  # python -m flightd.vehicle.supervisor > docs/mission-states.md
    print(table_markdown(), end="")
