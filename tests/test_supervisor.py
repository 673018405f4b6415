"""The mission supervisor, pure and table-driven: every command and every event in every state.

Each case starts from a *calm* sample for its state (inputs under which the state stays where it
is and does nothing), changes one thing (a command, or one event), takes one step and compares
the next state and the kinds of the actions emitted, in order, with the expectation written
here by hand. Then sequences the single step cannot show: retries with back-off, time-outs,
shutdown to exit, and that nothing of one flight is left over for the next.
"""

from __future__ import annotations

import ast
import math
from dataclasses import replace
from pathlib import Path

import pytest

from flightd.vehicle import control_step as cs
from flightd.vehicle import mission as ms
from flightd.vehicle import supervisor as sv

P = sv.SupervisorParams()
NOW = 100.0

GOOD = dict(
    connected=True,
    heartbeat_age_s=0.1,
    armable=True,
    own_age_s=0.01,
    target_age_s=0.01,
    own_z_m=0.0,
    poses_forwarded=100,
)
FLYING = dict(GOOD, armed=True, in_air=True, offboard_mode=True, flight_mode="OFFBOARD", setpoints_sent=500)
FLYING_PLUGIN = dict(FLYING, offboard_plugin_active=True)


def _pending(kind, seq, age_s=0.5):
    return (sv.Pending(kind, seq, NOW - age_s),)


def calm(state: str) -> tuple[sv.State, sv.Inputs]:
    """A state entered 0.5 s ago and a sample under which it stays and does nothing (LANDED
    always moves on to PREFLIGHT: its calm step does that)."""
    # the offboard-loss check passed 0.5 s ago (its re-read is not due)
    s = sv.State(mission=state, entered_s=NOW - 0.5, seq=10, link_loss="", link_loss_read_s=NOW - 0.5)
    kw: dict = {}
    if state == ms.CONNECT:
        kw = {}
    elif state == ms.WAIT_MOCAP:
        kw = dict(GOOD, own_age_s=math.inf, target_age_s=math.inf)
    elif state == ms.FORWARD_MOCAP:
        kw = dict(GOOD, poses_forwarded=0)
    elif state == ms.PREFLIGHT:
        kw = dict(GOOD, armable=False)
    elif state in (ms.READY, ms.LANDED):
        kw = dict(GOOD)
    elif state == ms.ARM:
        s = replace(s, pending=_pending(sv.ARM, 1), attempts=1)
        kw = dict(GOOD)
    elif state == ms.WARMUP:
        kw = dict(GOOD, armed=True)
    elif state == ms.OFFBOARD:
        s = replace(s, pending=_pending(sv.START_OFFBOARD, 2), attempts=1)
        kw = dict(GOOD, armed=True, setpoints_sent=100, offboard_plugin_active=True, flight_mode="POSCTL")
    elif state in (ms.TAKEOFF, ms.TRACK, ms.HOLD, ms.LAND):
        kw = dict(FLYING_PLUGIN)
    elif state == ms.DISARM:
        s = replace(s, pending=_pending(sv.DISARM, 3), last_disarm_s=NOW - 0.5)
        kw = dict(FLYING_PLUGIN, in_air=False, touchdown=True)
    elif state == ms.FAILSAFE:
        kw = dict(GOOD, armed=True, in_air=True, flight_mode="LAND", failsafe_reason="abort command")
    elif state == ms.PASSIVE:
        kw = dict(GOOD, armed=True, in_air=True, flight_mode="POSCTL")
    elif state == ms.SHUTDOWN:
        s = replace(s, exited=True, exit_at_s=NOW - 0.5)
        kw = dict(GOOD)
    return s, sv.Inputs(now_s=NOW, **kw)


def _event(name: str, s: sv.State, i: sv.Inputs) -> tuple[sv.State, sv.Inputs]:
    """Apply one command or event to a calm sample."""
    if name in sv.COMMANDS:
        return s, replace(i, command=name)
    if name == "mocap lost":
        return s, replace(i, own_age_s=1.0)
    if name == "target lost":
        return s, replace(i, target_age_s=1.0)
    if name == "peer lost":
        return s, replace(i, peer_lost=True)
    if name == "offboard left":
        return s, replace(i, offboard_mode=False, flight_mode="POSCTL")
    if name == "disarmed by someone":
        return replace(s, entered_s=NOW - 1.1), replace(i, armed=False)
    if name == "shutdown":
        return s, replace(i, shutdown_requested=True)
    if name == "loop overrun":
        return s, replace(i, loop_stalled=True)
    if name == "arm refused":
        # the answer to the pending arm where there is one (seq 1), else to none of ours
        return s, replace(i, results=(sv.Result(1, sv.ARM, False, "arm failed: COMMAND_DENIED"),))
    if name == "offboard refused":
        return s, replace(
            i, results=(sv.Result(2, sv.START_OFFBOARD, False, "offboard start failed: DENIED"),)
        )
    if name == "failsafe tripped":
        return s, replace(i, failsafe_reason="mocap of self stale (0.35 s > 0.3 s)")
    if name == "control died":
        return s, replace(i, control_died=True)
    if name == "link lost":
        return s, replace(i, link_age_s=1.0)
    if name == "link back":
        # lost 2 s ago; messages again and a heartbeat from after the loss
        return replace(s, link_lost_since_s=NOW - 2.0), replace(i, link_age_s=0.01, heartbeat_age_s=0.2)
    raise AssertionError(name)


CASES = [*sv.COMMANDS, *sv.EVENTS, "failsafe tripped", "control died"]

# fmt: off
# state -> {case: (next state or "=", "action kinds in order")}; a case not listed: ("=", "")
_ERR = ("=", "error")
_SHUT_NOW = (ms.SHUTDOWN, "enter exit")
_GROUND = {
    "start": _ERR, "land": _ERR, "hold": _ERR, "abort": _ERR,
    "shutdown": _SHUT_NOW, "control died": _SHUT_NOW,
}
_FS_TRIP = (ms.FAILSAFE, "trip_failsafe enter")
_FS_FOLLOW = (ms.FAILSAFE, "enter")
_PASSIVE = (ms.PASSIVE, "release_control error enter")
_FLYING = {
    "land": (ms.LAND, "set_phase enter"),
    "abort": _FS_TRIP,
    "mocap lost": _FS_TRIP,
    "offboard left": _PASSIVE,
    "disarmed by someone": _PASSIVE,
    "shutdown": (ms.LAND, "set_phase enter"),
    "loop overrun": _FS_TRIP,
    "failsafe tripped": _FS_FOLLOW,
    "control died": _FS_TRIP,
}
EXPECTED: dict[str, dict[str, tuple[str, str]]] = {
    ms.CONNECT: _GROUND,
    ms.WAIT_MOCAP: _GROUND,
    ms.FORWARD_MOCAP: {**_GROUND, "mocap lost": (ms.WAIT_MOCAP, "enter")},
    ms.PREFLIGHT: {**_GROUND, "mocap lost": (ms.WAIT_MOCAP, "enter")},
    ms.READY: {
        **_GROUND,
        "start": (ms.ARM, "rotate_flight_log clear_failsafe set_phase arm enter"),
        "mocap lost": (ms.WAIT_MOCAP, "enter"),
        "target lost": (ms.WAIT_MOCAP, "enter"),
    },
    ms.ARM: {
        "start": _ERR,
        "hold": _ERR,
        "land": (ms.DISARM, "disarm enter"),
        "abort": _FS_TRIP,
        "mocap lost": (ms.DISARM, "disarm enter"),
        "target lost": (ms.DISARM, "disarm enter"),
        "shutdown": (ms.DISARM, "disarm enter"),
        "arm refused": ("=", "error"),  # reported; retried after the back-off (test below)
        "failsafe tripped": _FS_FOLLOW,
        "control died": (ms.DISARM, "disarm enter"),
    },
    ms.WARMUP: {
        "start": _ERR,
        "hold": _ERR,
        "land": (ms.DISARM, "stop_commanding disarm enter"),
        "abort": _FS_TRIP,
        "mocap lost": _FS_TRIP,
        "disarmed by someone": (ms.DISARM, "stop_commanding enter"),
        "shutdown": (ms.DISARM, "stop_commanding disarm enter"),
        "loop overrun": _FS_TRIP,
        "failsafe tripped": _FS_FOLLOW,
        "control died": _FS_TRIP,
    },
    ms.OFFBOARD: {
        "start": _ERR,
        "hold": _ERR,
        # the defect of the old ladder: there a land here was latched and ignored (see below)
        "land": (ms.DISARM, "stop_commanding stop_offboard disarm enter"),
        "abort": _FS_TRIP,
        "mocap lost": _FS_TRIP,
        "disarmed by someone": (ms.DISARM, "stop_commanding stop_offboard enter"),
        "shutdown": (ms.DISARM, "stop_commanding stop_offboard disarm enter"),
        "loop overrun": _FS_TRIP,
        "offboard refused": ("=", "error"),  # reported; retried after the back-off (test below)
        "failsafe tripped": _FS_FOLLOW,
        "control died": _FS_TRIP,
    },
    ms.TAKEOFF: {**_FLYING, "start": _ERR, "hold": (ms.HOLD, "set_phase enter")},
    ms.TRACK: {**_FLYING, "start": _ERR, "hold": (ms.HOLD, "set_phase enter")},
    ms.HOLD: {**_FLYING, "start": (ms.TRACK, "set_phase enter"), "hold": _ERR},
    ms.LAND: {
        "start": _ERR,
        "hold": _ERR,
        "abort": _FS_TRIP,
        "mocap lost": _FS_TRIP,
        "offboard left": _PASSIVE,
        "disarmed by someone": (ms.DISARM, "enter"),
        "loop overrun": _FS_TRIP,
        "failsafe tripped": _FS_FOLLOW,
        "control died": _FS_TRIP,
    },
    ms.DISARM: {
        "start": _ERR,
        "hold": _ERR,
        "abort": _FS_TRIP,
        "mocap lost": _FS_TRIP,
        # disarmed, by us or anyone: landed (offboard stopped on the ground)
        "disarmed by someone": (ms.LANDED, "stop_commanding set_phase stop_offboard enter"),
        "loop overrun": _FS_TRIP,
        "failsafe tripped": _FS_FOLLOW,
        "control died": _FS_TRIP,
    },
    ms.LANDED: {
        **{c: (ms.PREFLIGHT, "read_link_loss enter") for c in CASES},
        **_GROUND,
    },
    ms.FAILSAFE: {"start": _ERR, "land": _ERR, "hold": _ERR, "shutdown": (ms.SHUTDOWN, "enter")},
    ms.PASSIVE: {"start": _ERR, "land": _ERR, "hold": _ERR, "abort": _ERR, "shutdown": _SHUT_NOW},
    ms.SHUTDOWN: {},
}
# fmt: on
# the autopilot link going silent and coming back: reported in every state but shutdown, the
# mission unchanged (what follows is the heartbeat's mode: `offboard left`); before connecting
# there is no link to lose
EXPECTED[ms.CONNECT] = dict(_GROUND)
for _state, _cases in EXPECTED.items():
    if _state not in (ms.SHUTDOWN, ms.CONNECT):
        _cases.setdefault("link lost", _ERR)
        _cases.setdefault("link back", _ERR)


@pytest.mark.parametrize("state", ms.STATES)
def test_calm_sample_is_calm(state):
    """The baseline the cases build on: nothing happens (LANDED: it moves on to PREFLIGHT)."""
    s, i = calm(state)
    s2, acts = sv.step(s, i, P)
    if state == ms.LANDED:
        assert s2.mission == ms.PREFLIGHT and [a.kind for a in acts] == [sv.READ_LINK_LOSS, sv.ENTER]
        assert s2.link_loss is None  # the next flight waits for a fresh offboard-loss check
    else:
        assert s2.mission == state and acts == (), acts


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("state", ms.STATES)
def test_every_command_and_event_in_every_state(state, case):
    """Every command (start, land, hold, abort) and event in every state: the next state and the
    actions, in order. ``land`` in OFFBOARD is the case the old if/elif ladder failed: it only
    latched the command there, the vehicle took off anyway, and the stale latch then aborted the
    next flight's warm-up. Here it stops offboard and disarms in the same step."""
    s, i = _event(case, *calm(state))
    want_state, want_kinds = EXPECTED[state].get(case, ("=", ""))
    s2, acts = sv.step(s, i, P)
    assert s2.mission == (state if want_state == "=" else want_state), (s2.mission, acts)
    assert [a.kind for a in acts] == want_kinds.split(), acts
    enters = [a for a in acts if a.kind == sv.ENTER]
    if enters:
        assert enters[-1].state == s2.mission and enters[-1].text  # every transition says why
        assert s2.mission in ms.ALLOWED[state]
    for a in acts:
        if a.kind == sv.ERROR:
            assert a.text
        if a.kind in sv.ASYNC_KINDS:
            assert a.seq >= s.seq
        if a.kind == sv.TRIP_FAILSAFE:
            assert a.failsafe in ("land", "hold") and a.text
        if a.kind == sv.SET_PHASE:
            assert a.phase in sv.PHASES


def test_table_lists_every_command_and_event_in_every_state_and_nothing_else():
    for state in ms.STATES:
        rules = sv.TABLE[state]
        ons = [r.on for r in rules]
        for name in (*sv.COMMANDS, *sv.EVENTS):
            assert name in ons, (state, name)
        assert len(ons) == len(set(ons)), (state, [o for o in ons if ons.count(o) > 1])
        for r in rules:
            assert r.on in sv.TRIGGERS, (state, r.on)
            assert r.doc or r.to is not None or r.do, (state, r.on)
    assert set(sv.TABLE) == set(ms.STATES)


def test_every_rule_applies_cleanly():
    """Each rule's action specs are known (the step would raise on an unknown one)."""
    for state, rules in sv.TABLE.items():
        s, i = calm(state)
        for r in rules:
            if not r.ignored:
                sv._apply(r, s, s, i, P, "why", [])


def test_mission_allowed_is_the_tables():
    assert sv.allowed_transitions() == ms.ALLOWED


def test_phase_names_are_the_control_steps():
    assert (sv.PHASE_IDLE, sv.PHASE_TAKEOFF, sv.PHASE_TRACK, sv.PHASE_HOLD, sv.PHASE_LAND) == (
        cs.IDLE,
        cs.TAKEOFF,
        cs.TRACK,
        cs.HOLD,
        cs.LAND,
    )


def test_supervisor_imports_only_the_stdlib_and_the_mission_names():
    tree = ast.parse(Path(sv.__file__).read_text())
    mods = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mods.add(node.module if node.level == 0 else "." + (node.module or ""))
    assert mods <= {"__future__", "math", "collections.abc", "dataclasses", "flightd.vehicle"}, mods
    assert all(
        a.name == "mission"
        for n in ast.walk(tree)
        if isinstance(n, ast.ImportFrom) and n.module == "flightd.vehicle"
        for a in n.names
    )


def test_params_refuse_bad_values_with_names():
    with pytest.raises(ValueError, match="arm_retry_backoff_s"):
        sv.SupervisorParams(arm_retry_backoff_s=-1.0)
    with pytest.raises(ValueError, match="failsafe_action"):
        sv.SupervisorParams(failsafe_action="explode")
    with pytest.raises(ValueError, match="land_timeout_s must be a number"):
        sv.SupervisorParams(land_timeout_s=True)
    p = sv.SupervisorParams.for_flight(1.5, 0.5)
    assert p.takeoff_min_s == pytest.approx(3.0) and p.takeoff_timeout_s == pytest.approx(33.0)


# ---------------------------------------------------------------------------------------------
# sequences


class Run:
    """Step the supervisor through a scripted world; records every action."""

    def __init__(self, state: sv.State, **inputs):
        self.s = state
        self.inputs = dict(inputs)
        self.t = NOW
        self.log: list[tuple[float, sv.Action]] = []

    def step(self, dt: float = 0.04, **once) -> tuple[sv.Action, ...]:
        self.t += dt
        self.s, acts = sv.step(self.s, sv.Inputs(now_s=self.t, **{**self.inputs, **once}), P)
        self.log += [(self.t, a) for a in acts]
        return acts

    def kinds(self, acts) -> list[str]:
        return [a.kind for a in acts]

    def pass_link_loss(self) -> tuple[sv.Action, ...]:
        """Answer the outstanding offboard-loss read: the check passes."""
        (q,) = [q for q in self.s.pending if q.kind == sv.READ_LINK_LOSS]
        return self.step(results=(sv.Result(q.seq, q.kind, True),))


def _ready_run(**kw) -> Run:
    return Run(sv.State(mission=ms.READY, entered_s=NOW - 1.0), **{**GOOD, **kw})


def test_arm_refused_is_retried_after_the_back_off_then_disarmed():
    r = _ready_run()
    acts = r.step(command="start")
    arm = next(a for a in acts if a.kind == sv.ARM)
    seen = [arm.seq]
    for attempt in range(1, P.arm_attempts + 1):
        acts = r.step(results=(sv.Result(seen[-1], sv.ARM, False, "arm failed: COMMAND_DENIED"),))
        assert sv.ERROR in r.kinds(acts) and sv.ARM not in r.kinds(acts)
        if attempt == P.arm_attempts:
            assert r.s.mission == ms.DISARM and sv.DISARM in r.kinds(acts)
            assert any("arming failed after 3 attempts" in a.text for a in acts if a.kind == sv.ERROR)
            break
        # nothing before the back-off has passed, even though every step is a new input
        assert r.kinds(r.step(dt=P.arm_retry_backoff_s / 3)) == []
        acts = r.step(dt=P.arm_retry_backoff_s)
        assert r.kinds(acts) == [sv.ARM] and r.s.mission == ms.ARM
        seen.append(acts[0].seq)
    assert len(set(seen)) == P.arm_attempts
    # disarmed (it never armed), no arm outstanding: landed, then preflight, then ready again
    r.step()
    assert r.s.mission == ms.LANDED
    r.step()
    assert r.s.mission == ms.PREFLIGHT
    r.pass_link_loss()
    assert r.s.mission == ms.READY


def test_arm_without_an_answer_counts_as_refused_once():
    r = _ready_run()
    r.step(command="start")
    acts = r.step(dt=P.command_timeout_s + 0.01)
    errors = [a.text for a in acts if a.kind == sv.ERROR]
    assert errors == [f"arm: no answer within {P.command_timeout_s:g} s"]
    # the late answer to that arm is not reported again and changes nothing
    acts = r.step(results=(sv.Result(1, sv.ARM, False, "arm failed: TIMEOUT"),))
    assert sv.ERROR not in r.kinds(acts)


def test_arm_acknowledged_but_never_armed_disarms_to_be_sure():
    r = _ready_run()
    r.step(command="start")
    assert r.kinds(r.step(results=(sv.Result(1, sv.ARM, True),))) == []
    assert r.kinds(r.step(dt=P.arm_confirm_timeout_s - 0.1)) == []
    acts = r.step(dt=0.2)
    assert r.s.mission == ms.DISARM and r.kinds(acts) == [sv.ERROR, sv.DISARM, sv.ENTER]


def test_offboard_refused_retried_once_then_stop_and_disarm():
    s = sv.State(mission=ms.WARMUP, entered_s=NOW - 2.0, seq=5)
    r = Run(s, **GOOD, armed=True, setpoints_sent=100)
    acts = r.step()
    assert r.s.mission == ms.OFFBOARD and r.kinds(acts) == [sv.START_OFFBOARD, sv.ENTER]
    r.inputs["offboard_plugin_active"] = True
    acts = r.step(
        results=(sv.Result(acts[0].seq, sv.START_OFFBOARD, False, "offboard start failed: DENIED"),)
    )
    assert r.kinds(acts) == [sv.ERROR]
    acts = r.step(dt=P.arm_retry_backoff_s + 0.01)
    assert r.kinds(acts) == [sv.START_OFFBOARD]
    acts = r.step(
        results=(sv.Result(acts[0].seq, sv.START_OFFBOARD, False, "offboard start failed: DENIED"),)
    )
    assert r.s.mission == ms.DISARM
    assert r.kinds(acts) == [sv.ERROR, sv.ERROR, sv.STOP_COMMANDING, sv.STOP_OFFBOARD, sv.DISARM, sv.ENTER]


def test_offboard_not_seen_in_time_stops_and_disarms():
    s, i = calm(ms.OFFBOARD)
    s = replace(s, pending=(), entered_s=NOW - P.offboard_confirm_timeout_s - 0.01)
    s2, acts = sv.step(s, i, P)
    assert s2.mission == ms.DISARM
    assert [a.kind for a in acts] == [sv.ERROR, sv.STOP_COMMANDING, sv.STOP_OFFBOARD, sv.DISARM, sv.ENTER]
    assert "did not enter offboard" in acts[0].text and "POSCTL" in acts[0].text


def test_land_during_offboard_confirmation_leaves_nothing_for_the_next_flight():
    """The old ladder's defect end to end: land while the offboard start is being confirmed ->
    stop and disarm at once; the next flight then arms, warms up and takes off normally."""
    r = Run(sv.State(mission=ms.WARMUP, entered_s=NOW - 2.0, seq=5), **GOOD, armed=True, setpoints_sent=100)
    r.step()
    assert r.s.mission == ms.OFFBOARD
    r.inputs["offboard_plugin_active"] = True
    acts = r.step(command="land")
    assert r.s.mission == ms.DISARM and sv.DISARM in r.kinds(acts)
    assert not any(a.kind == sv.SET_PHASE and a.phase == sv.PHASE_TAKEOFF for _, a in r.log)
    seqs = {a.kind: a.seq for a in acts if a.kind in sv.ASYNC_KINDS}
    r.inputs.update(armed=False, offboard_plugin_active=False)
    r.step(results=tuple(sv.Result(q, k, True) for k, q in seqs.items()))
    assert r.s.mission == ms.LANDED
    r.step()
    r.pass_link_loss()
    assert r.s.mission == ms.READY
    # the next flight, with no command in between, goes all the way up
    acts = r.step(command="start")
    r.inputs["armed"] = True
    r.step(results=(sv.Result(next(a.seq for a in acts if a.kind == sv.ARM), sv.ARM, True),))
    assert r.s.mission == ms.WARMUP
    r.step(dt=P.setpoint_warmup_s)
    assert r.s.mission == ms.OFFBOARD
    r.inputs.update(offboard_mode=True, flight_mode="OFFBOARD")
    acts = r.step()
    assert r.s.mission == ms.TAKEOFF and acts[0].phase == sv.PHASE_TAKEOFF


def test_takeoff_reaches_track_or_holds_on_timeout():
    s, i = calm(ms.TAKEOFF)
    s2, acts = sv.step(replace(s, entered_s=NOW - P.takeoff_min_s - 0.1), replace(i, takeoff_done=True), P)
    assert s2.mission == ms.TRACK and acts[0].phase == sv.PHASE_TRACK
    # done too early (still on the ramp): stays
    s2, _ = sv.step(s, replace(i, takeoff_done=True), P)
    assert s2.mission == ms.TAKEOFF
    s2, acts = sv.step(replace(s, entered_s=NOW - P.takeoff_timeout_s - 0.1), i, P)
    assert s2.mission == ms.HOLD and [a.kind for a in acts] == [sv.SET_PHASE, sv.ERROR, sv.ENTER]


def test_touchdown_disarms_and_a_stuck_landing_fails_safe():
    s, i = calm(ms.LAND)
    s2, acts = sv.step(s, replace(i, touchdown=True, in_air=False), P)
    assert s2.mission == ms.DISARM and [a.kind for a in acts] == [sv.DISARM, sv.ENTER]
    # touchdown while telemetry still says in air: disarm after touchdown_disarm_s
    s2, acts = sv.step(s, replace(i, touchdown=True), P)
    assert s2.mission == ms.LAND and acts == () and s2.touchdown_s == NOW
    s3, acts = sv.step(s2, replace(i, now_s=NOW + P.touchdown_disarm_s + 0.01, touchdown=True), P)
    assert s3.mission == ms.DISARM
    s2, acts = sv.step(replace(s, entered_s=NOW - P.land_timeout_s - 0.1), i, P)
    assert s2.mission == ms.FAILSAFE and acts[0].kind == sv.TRIP_FAILSAFE and acts[0].failsafe == "land"


def test_disarm_retried_every_period_and_reported_when_overdue():
    s, i = calm(ms.DISARM)
    s = replace(s, pending=())
    _, acts = sv.step(s, i, P)
    assert acts == ()  # the last request was 0.5 s ago
    _, acts = sv.step(s, replace(i, now_s=NOW + 0.6), P)
    assert [a.kind for a in acts] == [sv.DISARM]
    s = replace(s, entered_s=NOW - P.disarm_timeout_s - 1)
    _, acts = sv.step(s, replace(i, now_s=NOW + 0.6), P)
    assert [a.kind for a in acts] == [sv.ERROR, sv.DISARM]


def test_shutdown_in_flight_lands_disarms_and_exits():
    r = Run(sv.State(mission=ms.TRACK, entered_s=NOW - 5), **FLYING_PLUGIN)
    r.inputs["shutdown_requested"] = True
    r.step()
    assert r.s.mission == ms.LAND
    r.inputs.update(touchdown=True, in_air=False)
    acts = r.step()
    assert r.s.mission == ms.DISARM
    r.inputs.update(armed=False)
    acts = r.step(results=(sv.Result(acts[0].seq, sv.DISARM, True),))
    assert r.s.mission == ms.LANDED and sv.STOP_OFFBOARD in r.kinds(acts)
    stop = next(a for a in acts if a.kind == sv.STOP_OFFBOARD)
    acts = r.step()
    assert r.s.mission == ms.SHUTDOWN and sv.EXIT not in r.kinds(acts)  # offboard stop outstanding
    acts = r.step(results=(sv.Result(stop.seq, sv.STOP_OFFBOARD, True),))
    assert r.kinds(acts) == [sv.EXIT]
    assert r.kinds(r.step()) == []  # once


def test_shutdown_timeout_fails_safe_then_exits_after_the_grace():
    r = Run(sv.State(mission=ms.TRACK, entered_s=NOW - 5), **FLYING_PLUGIN, shutdown_requested=True)
    r.step()
    assert r.s.mission == ms.LAND
    acts = r.step(dt=P.shutdown_timeout_s)
    assert r.s.mission == ms.SHUTDOWN and r.kinds(acts) == [sv.TRIP_FAILSAFE, sv.ENTER]
    assert acts[0].failsafe == "land"
    assert r.kinds(r.step(dt=P.exit_grace_s / 2)) == []
    assert r.kinds(r.step(dt=P.exit_grace_s)) == [sv.EXIT]


def test_failsafe_and_passive_reach_landed_on_the_ground_and_clear_the_latch():
    for state in (ms.FAILSAFE, ms.PASSIVE):
        s, i = calm(state)
        i = replace(i, armed=False, in_air=False)
        s2, acts = sv.step(s, i, P)
        assert s2.mission == state  # not for on_ground_settle_s yet
        s2, acts = sv.step(replace(s, entered_s=NOW - P.on_ground_settle_s - 0.1), i, P)
        assert s2.mission == ms.LANDED and [a.kind for a in acts] == [sv.CLEAR_FAILSAFE, sv.ENTER]


def test_connected_to_a_flying_vehicle_goes_passive_and_cancels_autostart():
    p = sv.SupervisorParams(autostart=True)
    s = sv.State.initial(NOW, p)
    s2, acts = sv.step(s, sv.Inputs(now_s=NOW, **FLYING), p)
    assert s2.mission == ms.PASSIVE and not s2.autostart_pending
    assert "not taking control" in acts[-1].text


def test_autostart_starts_once():
    p = sv.SupervisorParams(autostart=True)
    s = sv.State(mission=ms.READY, entered_s=NOW, autostart_pending=True)
    s2, acts = sv.step(s, sv.Inputs(now_s=NOW, **GOOD), p)
    assert s2.mission == ms.ARM and not s2.autostart_pending and acts[-1].text == "autostart"


def test_preflight_problems_reported_once_each():
    s = sv.State(mission=ms.PREFLIGHT, entered_s=NOW - 3.0, link_loss_read_s=NOW)
    i = sv.Inputs(now_s=NOW, **{**GOOD, "armable": False})
    s, acts = sv.step(s, i, P)
    assert [a.text for a in acts] == ["pre-flight: autopilot not armable (pre-arm checks)"]
    s, acts = sv.step(s, replace(i, now_s=NOW + 0.04), P)
    assert acts == ()
    s, acts = sv.step(s, replace(i, now_s=NOW + 0.08, fence_violation="x=6.00 > 5"), P)
    assert [a.text for a in acts] == [
        "pre-flight: vehicle outside the geofence: x=6.00 > 5; autopilot not armable (pre-arm checks)"
    ]


# (state, inputs changed from the calm sample) -> (next state, action kinds): the mocap faults
# of docs/mocap-faults.md as the supervisor sees them
JUMP = "mocap of self jumped (...); a new track has been consistent for 2 s: send start to accept it"
MOCAP_CASES = [
    (ms.READY, dict(mocap_fault="mocap of self: mocap disagrees with the autopilot"), ms.PREFLIGHT, "enter"),
    (ms.READY, dict(mocap_fault=JUMP, mocap_accept_needed=True), ms.PREFLIGHT, "enter"),
    (ms.PREFLIGHT, dict(armable=True, mocap_fault="mocap of self late by 0.3 s"), ms.PREFLIGHT, ""),
    (ms.PREFLIGHT, dict(armable=True, mocap_fault=JUMP, mocap_accept_needed=True), ms.PREFLIGHT, ""),
    (
        ms.PREFLIGHT,
        dict(armable=True, mocap_fault=JUMP, mocap_accept_needed=True, command="start"),
        ms.PREFLIGHT,
        "accept_mocap error",
    ),
    (ms.PREFLIGHT, dict(armable=True, mocap_fault="late", command="start"), ms.PREFLIGHT, "error"),
    # accepted: the checks pass again and the next start flies
    (ms.PREFLIGHT, dict(armable=True), ms.READY, "enter"),
    # the accept is only for the own track on the ground: start means nothing else in flight
    (ms.TRACK, dict(mocap_fault=JUMP, mocap_accept_needed=True, command="start"), ms.TRACK, "error"),
    (
        ms.WAIT_MOCAP,
        dict(mocap_fault=JUMP, mocap_accept_needed=True, command="start"),
        ms.WAIT_MOCAP,
        "error",
    ),
]


@pytest.mark.parametrize(("state", "change", "want", "kinds"), MOCAP_CASES)
def test_mocap_faults_fail_preflight_and_start_accepts_a_reestablished_track(state, change, want, kinds):
    s, i = calm(state)
    s2, acts = sv.step(s, replace(i, **change), P)
    assert s2.mission == want and [a.kind for a in acts] == kinds.split(), acts
    if "mocap_fault" in change and want == ms.PREFLIGHT and state == ms.READY:
        assert change["mocap_fault"] in acts[-1].text
    if sv.ACCEPT_MOCAP in kinds:
        assert "start again to fly" in acts[-1].text


def test_mocap_fault_is_reported_with_the_preflight_problems():
    s = sv.State(mission=ms.PREFLIGHT, entered_s=NOW - 3.0)
    i = sv.Inputs(now_s=NOW, **{**GOOD, "mocap_fault": JUMP, "mocap_accept_needed": True})
    _, acts = sv.step(s, i, P)
    assert [a.text for a in acts] == [f"pre-flight: {JUMP}"]


def test_land_while_arming_waits_for_the_outstanding_arm_before_landed():
    s, i = calm(ms.ARM)
    s, _ = sv.step(s, replace(i, command="land"), P)
    assert s.mission == ms.DISARM
    s2, _ = sv.step(s, replace(i, now_s=NOW + 0.04), P)
    assert s2.mission == ms.DISARM  # the arm may still take effect: not landed yet
    s2, _ = sv.step(s, replace(i, now_s=NOW + 0.04, results=(sv.Result(1, sv.ARM, True),)), P)
    assert s2.mission == ms.LANDED


def test_table_markdown_lists_every_state():
    md = sv.table_markdown()
    for state in ms.STATES:
        assert f"## `{state}`" in md


# ---------------------------------------------------------------------------------------------
# the offboard-loss check (docs/fault-tests.md#checked-before-flight)

TOO_FAR = (
    "offboard-loss check: COM_OF_LOSS_T = 30 s lets the vehicle drift up to 3120.0 m before the "
    "autopilot acts (tilt 35 deg, speed 1 m/s), more than safety.link_loss_drift_max_m = 5 m"
)


def _link_loss_read(acts) -> sv.Action:
    (a,) = [a for a in acts if a.kind == sv.READ_LINK_LOSS]
    return a


def test_entering_preflight_reads_the_offboard_loss_parameters_and_waits_for_the_answer():
    s, i = calm(ms.FORWARD_MOCAP)
    s, acts = sv.step(s, replace(i, poses_forwarded=100), P)
    assert s.mission == ms.PREFLIGHT and [a.kind for a in acts] == [sv.READ_LINK_LOSS, sv.ENTER]
    assert s.link_loss is None and s.pending_kind(sv.READ_LINK_LOSS)
    read = _link_loss_read(acts)
    # every other check passes, but not without the answer
    s, acts = sv.step(s, replace(i, now_s=NOW + 0.04, poses_forwarded=100), P)
    assert s.mission == ms.PREFLIGHT and acts == ()
    assert "reading the autopilot's parameters" in sv.preflight_problems(
        replace(i, poses_forwarded=100), P, s
    )
    s, acts = sv.step(
        s, replace(i, now_s=NOW + 0.08, results=(sv.Result(read.seq, sv.READ_LINK_LOSS, True),)), P
    )
    assert s.mission == ms.READY and [a.kind for a in acts] == [sv.ENTER] and s.link_loss == ""


def test_an_offboard_loss_refusal_is_a_preflight_problem_reported_once_and_read_again():
    s = replace(calm(ms.PREFLIGHT)[0], link_loss=None, pending=_pending(sv.READ_LINK_LOSS, 9))
    i = sv.Inputs(now_s=NOW, **GOOD)
    s, acts = sv.step(s, replace(i, results=(sv.Result(9, sv.READ_LINK_LOSS, False, TOO_FAR),)), P)
    # the answer itself is no error (the report below is): and the checks fail with it
    assert s.mission == ms.PREFLIGHT and acts == () and s.link_loss == TOO_FAR
    t = NOW + P.preflight_report_s
    s, acts = sv.step(s, replace(i, now_s=t), P)
    assert [(a.kind, a.text) for a in acts] == [(sv.ERROR, f"pre-flight: {TOO_FAR}")]
    s, acts = sv.step(s, replace(i, now_s=t + 0.04, command="start"), P)
    assert s.mission == ms.PREFLIGHT and [a.kind for a in acts] == [sv.ERROR]
    assert "pre-flight checks fail" in acts[0].text
    # read again after link_loss_recheck_s; the refusal stands (not reported again) meanwhile
    s, acts = sv.step(s, replace(i, now_s=s.link_loss_read_s + P.link_loss_recheck_s), P)
    read = _link_loss_read(acts)
    assert [a.kind for a in acts] == [sv.READ_LINK_LOSS] and s.link_loss == TOO_FAR
    s, acts = sv.step(s, replace(i, now_s=s.link_loss_read_s + 0.04), P)
    assert acts == () and s.mission == ms.PREFLIGHT
    # fixed on the autopilot: the next answer passes and the vehicle is ready
    s, acts = sv.step(
        s,
        replace(i, now_s=s.link_loss_read_s + 0.08, results=(sv.Result(read.seq, sv.READ_LINK_LOSS, True),)),
        P,
    )
    assert s.mission == ms.READY


def test_a_refusal_while_ready_fails_the_checks_with_its_reason():
    s, i = calm(ms.READY)
    s, acts = sv.step(s, replace(i, now_s=NOW + P.link_loss_recheck_s), P)
    read = _link_loss_read(acts)
    assert s.mission == ms.READY and [a.kind for a in acts] == [sv.READ_LINK_LOSS]
    t = NOW + P.link_loss_recheck_s + 0.04
    s, acts = sv.step(
        s, replace(i, now_s=t, results=(sv.Result(read.seq, sv.READ_LINK_LOSS, False, TOO_FAR),)), P
    )
    assert s.mission == ms.PREFLIGHT and acts[-1].kind == sv.ENTER and TOO_FAR in acts[-1].text


def test_start_beats_the_recheck_in_ready():
    s, i = calm(ms.READY)
    s, acts = sv.step(s, replace(i, now_s=NOW + P.link_loss_recheck_s, command="start"), P)
    assert s.mission == ms.ARM and sv.READ_LINK_LOSS not in [a.kind for a in acts]


def test_an_unanswered_offboard_loss_read_refuses_with_its_own_reason():
    s = replace(calm(ms.PREFLIGHT)[0], link_loss=None, pending=_pending(sv.READ_LINK_LOSS, 9, age_s=0.0))
    i = sv.Inputs(now_s=NOW + P.command_timeout_s + 0.01, **GOOD)
    s, acts = sv.step(s, i, P)
    assert (
        s.link_loss == f"offboard-loss check: the parameters did not arrive within {P.command_timeout_s:g} s"
    )
    # reported once, as a pre-flight problem like every other (not as a refused command)
    assert [a.text for a in acts if a.kind == sv.ERROR] == [f"pre-flight: {s.link_loss}"]
    assert s.mission == ms.PREFLIGHT


def test_the_initial_state_has_no_offboard_loss_verdict():
    s = sv.State.initial(NOW, P)
    assert s.link_loss is None
    assert "offboard-loss check" in sv.preflight_problems(sv.Inputs(now_s=NOW, **GOOD), P, s)
