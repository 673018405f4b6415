"""The ``/setpoint`` record: the writer thread's direct encoding gives the very bytes the
generic JSON path gives, for every kind of value a setpoint may carry."""

from __future__ import annotations

import json
import math
import random

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flightd.io.flightlog import encode_json
from flightd.vehicle.control_step import Setpoint
from flightd.vehicle.outputs import encode_setpoint, setpoint_record


def _sp(vals, note="", hover=0.5, ratio=0.0):
    return Setpoint(
        vals[0],
        vals[1],
        vals[2],
        vals[3],
        tuple(vals[4:7]),
        tuple(vals[7:10]),
        vals[10],
        tuple(vals[11:14]),
        note,
        hover,
        ratio,
    )


def test_same_bytes_as_the_generic_path_for_usual_setpoints():
    rng = random.Random(7)
    for _ in range(2000):
        vals = [rng.uniform(-1e3, 1e3) * 10 ** rng.randint(-8, 3) for _ in range(14)]
        sp = _sp(vals, rng.choice(["", "hold", "ramp"]), rng.random(), rng.random() * 3)
        phase = rng.choice(["track", "takeoff", "land"])
        assert encode_setpoint((sp, phase)) == encode_json(setpoint_record(sp, phase))


def test_same_bytes_for_the_unusual_values():
    base = [0.1 * i for i in range(14)]
    cases = []
    for bad in (math.nan, math.inf, -math.inf, 1e308, np.float64(0.25), np.float32(0.5), 3, True, -0.0):
        for where in (0, 5, 13):
            v = list(base)
            v[where] = bad
            cases.append(_sp(v))
    cases.append(_sp(base, note='quote " back \\ slash \n é ☃'))
    cases.append(_sp(base, hover=1, ratio=np.float64(2.0)))
    cases.append(_sp([1e308] * 14))  # finite values whose sum overflows
    for sp in cases:
        for phase in ("track", "ünïcode\t"):
            got = encode_setpoint((sp, phase))
            assert got == encode_json(setpoint_record(sp, phase))
            json.loads(got)  # and it is JSON


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=14, max_size=14),
    st.text(max_size=20),
    st.text(max_size=10),
)
def test_same_bytes_for_any_floats_and_strings(vals, note, phase):
    sp = _sp(vals, note)
    assert encode_setpoint((sp, phase)) == encode_json(setpoint_record(sp, phase))
