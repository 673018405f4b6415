"""``supervisor.sampled``: a per-step sample made without the frozen dataclass's per-field
setattr calls is the very object ``cls(**values)`` makes, and the supervisor decides the same on
it. Pure: no daemon, no I/O."""

from __future__ import annotations

import copy
import dataclasses
import math
import pickle

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.vehicle import mission as ms
from flightd.vehicle import mission_exec as mx
from flightd.vehicle import supervisor as sv

_age = st.one_of(
    st.just(math.inf), st.floats(0.0, 100.0), st.floats(allow_nan=False)
)  # nan != nan once pickled
_text = st.sampled_from(["", "x", "fence: z above max", "OFFBOARD", "HOLD"])
_INPUT_VALUES = {
    "now_s": st.floats(0.0, 1e6),
    "connected": st.booleans(),
    "heartbeat_age_s": _age,
    "link_age_s": _age,
    "armed": st.booleans(),
    "in_air": st.booleans(),
    "armable": st.booleans(),
    "offboard_mode": st.booleans(),
    "flight_mode": _text,
    "own_age_s": _age,
    "target_age_s": _age,
    "own_z_m": st.none() | st.floats(-1.0, 5.0),
    "fence_violation": _text,
    "peer_lost": st.booleans(),
    "poses_forwarded": st.integers(0, 10**6),
    "setpoints_sent": st.integers(0, 10**6),
    "offboard_plugin_active": st.booleans(),
    "takeoff_done": st.booleans(),
    "touchdown": st.booleans(),
    "command": st.none() | st.sampled_from(sv.COMMANDS),
    "shutdown_requested": st.booleans(),
    "failsafe_reason": st.none() | _text,
    "loop_stalled": st.booleans(),
    "control_died": st.booleans(),
    "mocap_fault": _text,
    "mocap_accept_needed": st.booleans(),
    "results": st.just(())
    | st.tuples(st.builds(sv.Result, st.integers(1, 5), st.sampled_from([sv.ARM]), st.booleans())),
}


def test_every_field_has_a_strategy():
    assert set(_INPUT_VALUES) == {f.name for f in dataclasses.fields(sv.Inputs)}


def _same(a, b) -> None:
    assert type(a) is type(b)
    assert a == b
    assert repr(a) == repr(b)
    assert hash(a) == hash(b)
    assert a.__dict__ == b.__dict__
    assert list(a.__dict__) == list(b.__dict__)  # the fields in the same order
    assert pickle.loads(pickle.dumps(a)) == b
    assert copy.copy(a) == b
    assert dataclasses.asdict(a) == dataclasses.asdict(b)


@settings(max_examples=400, deadline=None)
@given(st.fixed_dictionaries(_INPUT_VALUES), st.sampled_from(sorted(sv.TABLE)))
def test_sampled_inputs_are_the_dataclass_and_decide_the_same(values, mission):
    values = {f.name: values[f.name] for f in dataclasses.fields(sv.Inputs)}  # as sample_inputs
    fast = sv.sampled(sv.Inputs, dict(values))
    full = sv.Inputs(**values)
    _same(fast, full)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.now_s = 0.0
    _same(dataclasses.replace(fast, command=None), dataclasses.replace(full, command=None))
    params = sv.SupervisorParams.for_flight(1.5, 0.5)
    state = sv.State(mission=mission, entered_s=values["now_s"] - 3.0)
    assert sv.step(state, fast, params) == sv.step(state, full, params)


@settings(max_examples=100, deadline=None)
@given(
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    _text,
    st.none() | st.floats(0.0, 1e6),
    st.none() | st.floats(0.0, 1e6),
)
def test_sampled_telemetry_is_the_dataclass(armed, in_air, armable, offboard, mode, hb, link):
    values = dict(
        armed=armed,
        in_air=in_air,
        armable=armable,
        offboard_mode=offboard,
        flight_mode=mode,
        heartbeat_s=hb,
        link_s=link,
    )
    _same(sv.sampled(mx.Telemetry, dict(values)), mx.Telemetry(**values))


def test_a_sample_must_name_every_field_and_no_other():
    values = {f.name: None for f in dataclasses.fields(mx.Telemetry)}
    sv.sampled(mx.Telemetry, values)
    with pytest.raises(TypeError, match="not exactly"):
        sv.sampled(mx.Telemetry, {k: v for k, v in values.items() if k != "link_s"})  # has a default
    with pytest.raises(TypeError, match="not exactly"):
        sv.sampled(mx.Telemetry, {**values, "extra": 1})


def test_only_plain_frozen_dataclasses_are_sampled():
    @dataclasses.dataclass
    class Mutable:
        a: int = 0

    @dataclasses.dataclass(frozen=True)
    class Checked:
        a: int = 0

        def __post_init__(self):
            pass

    @dataclasses.dataclass(frozen=True, slots=True)
    class Slotted:
        a: int = 0

    for cls in (Mutable, Checked, Slotted, dict):
        with pytest.raises(TypeError, match="plain frozen"):
            sv.sampled(cls, {"a": 1})


class _Port:
    """A port of fixed readings (pure: sample_inputs only reads it)."""

    def __init__(self, command):
        self._command = command

    def telemetry(self):
        return mx.Telemetry(True, True, True, True, "OFFBOARD", 99.5, 99.9)

    def track_ages_s(self, now_s):
        return 0.01, 0.02

    def own_position_m(self):
        return (0.5, 0.25, 1.5)

    def link_counters(self):
        return 120, 340

    def control_status(self):
        return True, False

    def mocap_fault(self):
        return "", False

    def connected(self):
        return True

    def fence_violation(self, p):
        return ""

    def peer_lost(self, now_s):
        return False

    def offboard_plugin_active(self):
        return True

    def take_command(self):
        c, self._command = self._command, None
        return c

    def shutdown_requested(self):
        return False

    def failsafe_reason(self):
        return None

    def loop_stalled(self, now_s):
        return False

    def control_died(self):
        return False


def test_sample_inputs_reads_the_port_into_the_dataclass():
    got = mx.sample_inputs(_Port("hold"), 100.0)
    want = sv.Inputs(
        now_s=100.0,
        connected=True,
        heartbeat_age_s=100.0 - 99.5,
        link_age_s=100.0 - 99.9,
        armed=True,
        in_air=True,
        armable=True,
        offboard_mode=True,
        flight_mode="OFFBOARD",
        own_age_s=0.01,
        target_age_s=0.02,
        own_z_m=1.5,
        fence_violation="",
        peer_lost=False,
        poses_forwarded=120,
        setpoints_sent=340,
        offboard_plugin_active=True,
        takeoff_done=True,
        touchdown=False,
        command="hold",
        shutdown_requested=False,
        failsafe_reason=None,
        loop_stalled=False,
        control_died=False,
        mocap_fault="",
        mocap_accept_needed=False,
        results=(),
    )
    _same(got, want)
    params = sv.SupervisorParams.for_flight(1.5, 0.5)
    state = sv.State(mission=ms.TRACK, entered_s=90.0)
    assert sv.step(state, got, params) == sv.step(state, want, params)
