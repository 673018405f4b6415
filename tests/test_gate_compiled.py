"""The compiled setpoint check (flightd/vehicle/_step_c.c) against the pure one, bit for bit.

``_step_c.tilt_deg`` is held to ``safety.tilt_deg`` by the bits of the result; ``setpoint_ok``
must say True exactly where ``safety.setpoint_problem`` gives "" for float inputs (random, at
the tilt bound to the last bits, at the thrust limits, non-finite), and never True elsewhere;
and two gates, one per check, must send the same setpoints and trip with the same reasons over
a table of setpoints. Skipped where the extension is not built.
"""

from __future__ import annotations

import math
import struct
import threading
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.vehicle import gate as gate_mod
from flightd.vehicle.control_step import Setpoint
from flightd.vehicle.gate import Gate
from flightd.vehicle.safety import setpoint_problem, tilt_deg
from tests.helpers import offline_vehicle_config

pytestmark = pytest.mark.skipif(
    "c" not in gate_mod.CHECKS, reason="the compiled setpoint check (flightd/vehicle/_step_c.c) is not built"
)

_step_c = gate_mod._step_c
MAX_TILT_DEG = 35.0


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


def sp_of(roll, pitch, yaw, thrust) -> Setpoint:
    z = (0.0, 0.0, 0.0)
    return Setpoint(roll, pitch, yaw, thrust, z, z, 0.0, z)


angles = st.floats(allow_nan=False, allow_infinity=False)
small_angles = st.floats(-200.0, 200.0, allow_nan=False)


@settings(max_examples=3000, deadline=None)
@given(st.one_of(angles, small_angles), st.one_of(angles, small_angles), st.one_of(angles, small_angles))
def test_tilt_is_the_pure_tilt_bit_for_bit(r, p, y):
    assert bits(_step_c.tilt_deg(r, p, y)) == bits(tilt_deg(r, p, y))


def _near(x: float, ulps: int) -> float:
    for _ in range(abs(ulps)):
        x = math.nextafter(x, math.inf if ulps > 0 else -math.inf)
    return x


def _agree(roll, pitch, yaw, thrust, bound) -> None:
    ok = _step_c.setpoint_ok(sp_of(roll, pitch, yaw, thrust), bound)
    assert ok is (setpoint_problem(roll, pitch, yaw, thrust, bound) == ""), (roll, pitch, yaw, thrust, bound)


special = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 5e-324, 1e308])
thrusts = st.one_of(
    st.floats(-0.5, 1.5),
    st.sampled_from([0.0, -0.0, 1.0, math.nextafter(1.0, 2.0), -5e-324, math.nan, math.inf]),
)
bounds = st.one_of(st.floats(0.0, 90.0), st.sampled_from([MAX_TILT_DEG, 0.0, math.nan, math.inf, -1.0]))


@settings(max_examples=4000, deadline=None)
@given(
    st.one_of(small_angles, angles, special),
    st.one_of(small_angles, angles, special),
    st.one_of(small_angles, angles, special),
    thrusts,
    bounds,
)
def test_ok_exactly_where_the_pure_check_finds_nothing(roll, pitch, yaw, thrust, bound):
    _agree(roll, pitch, yaw, thrust, bound)


@settings(max_examples=3000, deadline=None)
@given(
    bound=st.floats(1.0, 80.0),
    ulps=st.integers(-40, 40),
    frac=st.floats(0.0, 1.0),
    yaw=small_angles,
    axis=st.sampled_from(["roll", "pitch", "both"]),
)
def test_ok_at_the_tilt_bound_to_the_last_bits(bound, ulps, frac, yaw, axis):
    """Angles whose tilt lies within a few ulps of ``bound + 1e-6``, where a check that rounds
    differently or compares with another margin answers the other way."""
    edge = _near(bound + 1e-6, ulps)
    if axis == "roll":
        roll, pitch = edge, 0.0
    elif axis == "pitch":
        roll, pitch = 0.0, edge
    else:
        # cos(tilt) = cos(roll) cos(pitch): split the edge tilt between the two
        roll = frac * edge
        c = math.cos(math.radians(edge)) / math.cos(math.radians(roll))
        pitch = _near(math.degrees(math.acos(max(-1.0, min(1.0, c)))), ulps % 7 - 3)
    _agree(roll, pitch, yaw, 0.5, bound)
    _agree(-roll, pitch, yaw, 0.5, bound)


def test_not_a_float_is_left_to_the_pure_check():
    assert _step_c.setpoint_ok(sp_of(1.0, 2.0, 3.0, 0.5), MAX_TILT_DEG) is True
    # an int field, an int bound, a float subclass: not this path's to judge (the gate asks the pure check)
    assert _step_c.setpoint_ok(sp_of(1, 2.0, 3.0, 0.5), MAX_TILT_DEG) is False
    assert _step_c.setpoint_ok(sp_of(1.0, 2.0, 3.0, 0.5), 35) is False

    class F(float):
        pass

    assert _step_c.setpoint_ok(sp_of(1.0, F(2.0), 3.0, 0.5), MAX_TILT_DEG) is False
    assert _step_c.setpoint_ok(object(), MAX_TILT_DEG) is False  # no such fields
    with pytest.raises(TypeError):
        _step_c.setpoint_ok(sp_of(1.0, 2.0, 3.0, 0.5))
    with pytest.raises(ValueError):
        _step_c.tilt_deg(math.nan, 0.0, 0.0)


class _Link:
    def __init__(self, fail: bool = False):
        self.sent: list[tuple] = []
        self.setpoint_errors = 0
        self.fail = fail

    def send_attitude(self, roll_deg, pitch_deg, yaw_deg, thrust_norm) -> None:
        if self.fail:
            raise RuntimeError("link down")
        self.sent.append((roll_deg, pitch_deg, yaw_deg, thrust_norm))


def _gate(cfg, check: str, link: _Link):
    trips: list[str] = []
    g = Gate(
        cfg,
        link=link,
        link_up=threading.Event(),
        stop_event=threading.Event(),
        on_trip=trips.append,
        log_event=lambda rec: None,
        check=check,
    )
    return g, trips


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    d = tmp_path_factory.mktemp("gate")
    return offline_vehicle_config(d / "v.yaml", {"log": {"flight_log": False}})


#: setpoints the gate sends or refuses (and the thread of the table: each trip stays tripped)
TABLE = [
    sp_of(1.0, 2.0, 30.0, 0.5),
    sp_of(0.0, 0.0, 0.0, 0.0),
    sp_of(0.0, 0.0, 0.0, 1.0),
    sp_of(-20.0, 20.0, -179.0, 0.7),
    sp_of(1, 2, 3, 0.5),  # ints: the pure check judges them
    sp_of(math.nan, 0.0, 0.0, 0.5),
    sp_of(0.0, 0.0, math.inf, 0.5),
    sp_of(0.0, 0.0, 0.0, 1.5),
    sp_of(0.0, 0.0, 0.0, -0.1),
    sp_of(40.0, 0.0, 0.0, 0.5),
    sp_of(25.0, 25.0, 0.0, 0.5),  # 35.0 of tilt and more from two angles within it
]


@pytest.mark.parametrize("i", range(len(TABLE)))
def test_gates_of_both_checks_send_and_trip_alike(cfg, i):
    sp = TABLE[i]
    out = {}
    for check in ("c", "python"):
        link = _Link()
        g, trips = _gate(cfg, check, link)
        assert g.check == check
        g.start()
        sent = g.send(sp)
        out[check] = (sent, link.sent, trips, g.failsafe_reason, g.commanding, g.tripped)
    assert out["c"] == out["python"]


def test_a_fine_setpoint_is_not_sent_through_a_shut_gate_nor_a_failing_link(cfg):
    for check in ("c", "python"):
        link = _Link()
        g, trips = _gate(cfg, check, link)
        assert not g.send(TABLE[0]) and link.sent == [] and trips == []  # never opened
        g.start()
        assert g.send(TABLE[0]) and link.sent == [(1.0, 2.0, 30.0, 0.5)]
        g.stop()
        assert not g.send(TABLE[0]) and len(link.sent) == 1
        bad = _Link(fail=True)
        g, trips = _gate(cfg, check, bad)
        g.start()
        assert not g.send(TABLE[0]) and bad.setpoint_errors == 1 and trips == []


def test_the_choice_of_check(cfg, monkeypatch):
    link = _Link()
    monkeypatch.delenv(gate_mod.PURE_STEP_ENV, raising=False)
    assert _gate(cfg, "auto", link)[0].check == "c"
    monkeypatch.setenv(gate_mod.PURE_STEP_ENV, "1")
    assert _gate(cfg, "auto", link)[0].check == "python"
    assert _gate(cfg, "c", link)[0].check == "c"
    with pytest.raises(ValueError):
        _gate(cfg, "fast", link)


def test_replaced_fields_keep_the_verdict():
    """A setpoint changed after it was made (dataclasses.replace) is checked by its new fields."""
    sp = replace(sp_of(1.0, 2.0, 3.0, 0.5), thrust_norm=2.0)
    assert _step_c.setpoint_ok(sp, MAX_TILT_DEG) is False
    assert "thrust" in setpoint_problem(sp.roll_deg, sp.pitch_deg, sp.yaw_deg, sp.thrust_norm, MAX_TILT_DEG)
