"""Properties of the mission supervisor over random sequences of inputs and commands (pure).

A small world answers the supervisor's actions (arm arms, offboard start switches the mode, a
take-off lifts off, a failsafe lands and disarms) while hypothesis draws the time steps, the
operator's commands, how each MAVSDK command is answered (done, refused, never) and glitches
(mocap or target lost, the pilot switching mode or disarming, a stalled loop, a dead control
thread, a stale answer, SIGTERM). Over every sequence:

- it never arms without fresh own mocap and target;
- it never commands after going passive (or failing safe), until a new start on the ground;
- a land or abort is acted on in the next step from every state where the vehicle is armed or
  arming;
- shutdown always reaches SHUTDOWN, and the exit, within its bound;
- no action is emitted twice for one input: never twice in one step, never a MAVSDK command
  while the same one is outstanding, never the same report again without anything new.
"""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.vehicle import mission as ms
from flightd.vehicle import supervisor as sv

P = sv.SupervisorParams(autostart=False)
COMMANDING_KINDS = {sv.START_COMMANDING, sv.ARM, sv.START_OFFBOARD}
UP_PHASES = {sv.PHASE_TAKEOFF, sv.PHASE_TRACK, sv.PHASE_HOLD}
LAND_OK = {ms.LAND, ms.DISARM, ms.LANDED, ms.FAILSAFE, ms.PASSIVE, ms.SHUTDOWN}
ABORT_OK = {ms.FAILSAFE, ms.PASSIVE, ms.SHUTDOWN}
# from SIGTERM to SHUTDOWN, and to the exit (a failsafe's grace, a command left unanswered)
SHUTDOWN_BOUND_S = P.shutdown_timeout_s
EXIT_BOUND_S = P.shutdown_timeout_s + P.exit_grace_s + P.command_timeout_s

GLITCHES = (
    "own lost",
    "target lost",
    "pilot mode",
    "pilot disarm",
    "stall",
    "stale answer",
    "not armable",
    "peer lost",
)
#: glitches that end a run (rarer, so that runs get to fly first)
FINAL_GLITCHES = ("died", "sigterm")

step_st = st.tuples(
    st.sampled_from([0.04, 0.04, 0.2, 0.2, 0.5, 1.0, 3.0, 8.0]),  # dt, s
    st.sampled_from([None] * 14 + list(sv.COMMANDS) + ["start"] * 3),  # command
    st.sampled_from(["done"] * 6 + ["refused", "never"]),  # answer to outstanding commands
    st.sampled_from([None] * 80 + list(GLITCHES) * 2 + list(FINAL_GLITCHES)),
)


class World:
    """A vehicle that does what it is told, unless a glitch says otherwise."""

    def __init__(self, flying_at_start: bool):
        self.t = 0.0
        self.armed = self.in_air = flying_at_start
        self.offboard_mode = False
        self.mode = "POSCTL" if flying_at_start else "HOLD"
        self.commanding = False
        self.phase = sv.PHASE_IDLE
        self.phase_since = 0.0
        self.failsafe_reason: str | None = None
        self.failsafe_since = math.inf
        self.shutdown = False
        self.died = False
        self.setpoints = 0
        self.plugin_active = False
        self.pilot_s = 0.0  # how long the pilot has flown (mode POSCTL)
        self.outstanding: list[tuple[sv.Action, float]] = []  # async actions, emission time

    def inputs(self, dt, command, answer, glitch) -> sv.Inputs:
        self.t += dt
        own_age = 1.0 if glitch == "own lost" else 0.01
        target_age = 1.0 if glitch == "target lost" else 0.01
        if glitch == "pilot mode":
            self.offboard_mode, self.mode = False, "POSCTL"
        if glitch == "pilot disarm":
            self.armed = self.in_air = False
        if glitch == "died":
            self.died = True
        if glitch == "sigterm":
            self.shutdown = True
        armable = glitch != "not armable"
        # the fast path: it trips only while the gate is open
        if self.commanding and (own_age > P.mocap_timeout_s or self.died or glitch == "stall"):
            self._trip("fast path")
        if self.commanding:
            self.setpoints += int(dt * 100) + 1
        # a failsafe lands the vehicle by itself after a while, and so does a pilot
        if self.t - self.failsafe_since > 3.0:
            self.armed = self.in_air = False
        if self.mode == "POSCTL":
            self.pilot_s += dt
            if self.pilot_s > 5.0:  # the pilot has landed it and leaves it in HOLD
                self.armed = self.in_air = False
                self.mode = "HOLD"
        else:
            self.pilot_s = 0.0
        results = []
        keep = []
        for a, t0 in self.outstanding:
            if answer == "never":
                keep.append((a, t0))
                continue
            ok = answer == "done"
            results.append(sv.Result(a.seq, a.kind, ok, "" if ok else f"{a.kind} failed: DENIED"))
            if ok:
                self._effect(a)
        self.outstanding = keep
        if glitch == "stale answer":
            results.append(sv.Result(10_000, sv.ARM, True))
        touchdown = self.phase == sv.PHASE_LAND and self.t - self.phase_since > 2.0
        if touchdown:
            self.in_air = False
        return sv.Inputs(
            now_s=self.t,
            connected=True,
            heartbeat_age_s=0.2,
            armed=self.armed,
            in_air=self.in_air,
            armable=armable,
            offboard_mode=self.offboard_mode,
            flight_mode=self.mode,
            own_age_s=own_age,
            target_age_s=target_age,
            own_z_m=1.2 if self.in_air else 0.0,
            peer_lost=glitch == "peer lost",
            poses_forwarded=100,
            setpoints_sent=self.setpoints,
            offboard_plugin_active=self.plugin_active,
            takeoff_done=self.phase == sv.PHASE_TAKEOFF and self.t - self.phase_since > 3.0,
            touchdown=touchdown,
            command=command,
            shutdown_requested=self.shutdown,
            failsafe_reason=self.failsafe_reason,
            loop_stalled=glitch == "stall",
            control_died=self.died,
            results=tuple(results),
        )

    def _trip(self, reason: str) -> None:
        if self.failsafe_reason is None:
            self.failsafe_reason = reason
            self.failsafe_since = self.t
        self.commanding = False
        self.offboard_mode, self.mode = False, "LAND"

    def _effect(self, a: sv.Action) -> None:
        if a.kind == sv.ARM:
            self.armed = True
        elif a.kind == sv.DISARM:
            self.armed = self.in_air = False
        elif a.kind == sv.START_OFFBOARD and self.armed:
            self.offboard_mode, self.mode, self.plugin_active = True, "OFFBOARD", True
        elif a.kind == sv.STOP_OFFBOARD:
            self.plugin_active = False
            if self.offboard_mode:
                self.offboard_mode, self.mode = False, "HOLD"

    def carry_out(self, actions) -> None:
        for a in actions:
            if a.kind in sv.ASYNC_KINDS:
                self.outstanding.append((a, self.t))
            elif a.kind == sv.START_COMMANDING and self.failsafe_reason is None:
                self.commanding = True
            elif a.kind in (sv.STOP_COMMANDING, sv.RELEASE_CONTROL):
                self.commanding = False
                if a.kind == sv.RELEASE_CONTROL:
                    self.plugin_active = False
            elif a.kind == sv.TRIP_FAILSAFE:
                self._trip(a.text)
            elif a.kind == sv.CLEAR_FAILSAFE:
                self.failsafe_reason, self.failsafe_since = None, math.inf
            elif a.kind == sv.SET_PHASE:
                self.phase, self.phase_since = a.phase, self.t
                if a.phase == sv.PHASE_TAKEOFF:
                    self.in_air = True


class Checker:
    """Steps the supervisor against a world and checks the properties on every step."""

    def __init__(self, world: World, ambush: tuple[str, str] | None = None):
        self.w = world
        #: (state, command): send the command the first time the supervisor is in that state
        self.ambush = ambush
        self.s = sv.State.initial(0.0, P)
        self.released = False  # passive or failed safe, no new start on the ground since
        self.sigterm_s: float | None = None
        self.exited_s: float | None = None
        self.outstanding: dict[int, tuple[str, float]] = {}  # seq -> kind, emission time
        self.last_errors: set[str] = set()
        self.last_sent: dict[str, tuple[float, float]] = {}  # kind -> (time, entered_s of its state)
        self.history: list[str] = [self.s.mission]

    def step(self, dt, command, answer, glitch) -> None:
        w, old = self.w, self.s
        if self.ambush is not None and old.mission == self.ambush[0]:
            command, self.ambush = self.ambush[1], None
        i = w.inputs(dt, command, answer, glitch)
        if i.shutdown_requested and self.sigterm_s is None:
            self.sigterm_s = i.now_s
        new, acts = sv.step(old, i, P)
        assert sv.step(old, i, P) == (new, acts)  # deterministic
        kinds = [a.kind for a in acts]

        # never arms without fresh own mocap and target
        if sv.ARM in kinds:
            assert sv.own_fresh(i, P) and sv.target_fresh(i, P), (old.mission, i)

        # never commands after going passive / failing safe, until a new start on the ground
        if self.released and old.mission == ms.READY and command == "start" and sv.ARM in kinds:
            self.released = False
        if self.released:
            bad = [
                a
                for a in acts
                if a.kind in COMMANDING_KINDS or (a.kind == sv.SET_PHASE and a.phase in UP_PHASES)
            ]
            assert not bad, (old.mission, bad, self.history[-8:])
        if new.mission in (ms.PASSIVE, ms.FAILSAFE):
            self.released = True
        if new.mission == ms.PASSIVE and old.mission in ms.COMMANDING:
            assert sv.RELEASE_CONTROL in kinds or sv.STOP_COMMANDING in kinds

        # land / abort acted on in the next step wherever the vehicle is armed or arming
        if command in ("land", "abort") and old.mission in sv.ARMED_OR_ARMING:
            ok = LAND_OK if command == "land" else ABORT_OK
            assert new.mission in ok, (command, old.mission, new.mission, acts)
            assert sv.ARM not in kinds and sv.START_OFFBOARD not in kinds
            assert not any(a.kind == sv.SET_PHASE and a.phase in UP_PHASES for a in acts)

        # no action twice for one input
        assert len(set(acts)) == len(acts), acts
        for seq, (_, t0) in list(self.outstanding.items()):
            if i.now_s - t0 > P.command_timeout_s:
                del self.outstanding[seq]
        for r in i.results:
            self.outstanding.pop(r.seq, None)
        for a in acts:
            if a.kind in sv.ASYNC_KINDS:
                busy = [k for k, _ in self.outstanding.values() if k == a.kind]
                assert not busy, (a, old.mission, self.outstanding)
                self.outstanding[a.seq] = (a.kind, i.now_s)
                # retries within one state are spaced: arm and offboard start by the back-off,
                # disarm by its retry period
                t_prev, entered_prev = self.last_sent.get(a.kind, (-math.inf, None))
                if entered_prev == old.entered_s and new.mission == old.mission:
                    gap_s = P.disarm_retry_s if a.kind == sv.DISARM else P.arm_retry_backoff_s
                    assert i.now_s - t_prev >= gap_s, (a, old.mission)
                self.last_sent[a.kind] = (i.now_s, new.entered_s)
        errors = {a.text for a in acts if a.kind == sv.ERROR}
        if command is None and not i.results and dt < P.disarm_retry_s:
            assert not errors & self.last_errors, (errors & self.last_errors, old.mission)
        self.last_errors = errors

        # every move is one the mission record allows
        if new.mission != old.mission:
            assert new.mission in ms.ALLOWED[old.mission]
        if sv.EXIT in kinds:
            assert new.mission == ms.SHUTDOWN and self.exited_s is None
            self.exited_s = i.now_s
        w.carry_out(acts)
        self.s = new
        self.history.append(new.mission)

    def finish_with_sigterm(self) -> None:
        """SIGTERM (if none came yet), then steps at 0.5 s with answers: SHUTDOWN and the exit
        within their bounds, from wherever the sequence left it."""
        if self.exited_s is not None:
            return
        t_end = self.w.t + EXIT_BOUND_S + 2.0
        glitch = "sigterm"
        while self.w.t < t_end and self.exited_s is None:
            self.step(0.5, None, "done", glitch)
            glitch = None
            if self.w.t > self.sigterm_s + SHUTDOWN_BOUND_S + 0.5:
                assert self.s.mission == ms.SHUTDOWN, self.history[-10:]
        assert self.exited_s is not None and self.exited_s <= self.sigterm_s + EXIT_BOUND_S + 0.5, (
            self.sigterm_s,
            self.exited_s,
            self.history[-10:],
        )


@settings(max_examples=250, deadline=None)
@given(
    flying_at_start=st.sampled_from([False, False, False, True]),
    steps=st.lists(step_st, min_size=30, max_size=150),
    ambush=st.none()
    | st.tuples(st.sampled_from(sorted(sv.ARMED_OR_ARMING)), st.sampled_from(["land", "abort"])),
)
def test_supervisor_properties_hold_over_random_sequences(flying_at_start, steps, ambush):
    """Random sequences; in some, a land or abort is sent the first time a given armed or
    arming state is reached (so every such state meets both often)."""
    c = Checker(World(flying_at_start), ambush)
    for spec in steps:
        if c.exited_s is not None:
            break
        c.step(*spec)
    c.finish_with_sigterm()


def test_the_world_flies_a_whole_mission():
    """The world model above is good enough to fly: start, take off, track, land, disarm."""
    c = Checker(World(flying_at_start=False))
    for _ in range(10):
        c.step(0.2, None, "done", None)
    c.step(0.2, "start", "done", None)
    for _ in range(60):
        c.step(0.2, None, "done", None)
    assert c.s.mission == ms.TRACK, c.history
    c.step(0.2, "land", "done", None)
    for _ in range(30):
        c.step(0.2, None, "done", None)
    assert {ms.TAKEOFF, ms.TRACK, ms.LAND, ms.DISARM, ms.LANDED} <= set(c.history)
    assert c.s.mission == ms.READY, c.history[-10:]
    c.finish_with_sigterm()
