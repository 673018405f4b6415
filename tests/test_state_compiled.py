"""The compiled state encoder (flightd/io/_state_c.c) against the pure Python one, bit for bit.

For random and adversarial values in VehicleState's field order (the usual state, and states
with a value of every unusual kind: non-finite or overflowing floats, NumPy scalars and arrays,
float and int subclasses, bools for ints, huge ints, texts that need escaping or cannot be
encoded, unsorted peers, wrong lengths, mappings that are not dicts, oversize messages):

- the compiled ``encode`` returns either None or exactly the bytes of the Python fast path
  (``wire._usual_state_json``), and None wherever that returns None;
- ``wire.encode_state_values`` (compiled first) gives the same bytes, or the same exception type
  and text, as ``wire.encode_state_values_py`` (pure Python);
- for the usual state the compiled encoder does the work (it returns bytes).

Skipped where the extension is not built.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightd.io import wire

pytestmark = pytest.mark.skipif(
    wire._state_c is None, reason="the compiled state encoder (flightd/io/_state_c.c) is not built"
)

encode_c = wire._state_c.encode if wire._state_c is not None else None


class _F(float):
    pass


class _I(int):
    pass


class _S(str):
    pass


class _D(dict):
    pass


def _outcome(fn, values):
    try:
        return ("ok", fn(*values))
    except Exception as exc:  # the same refusal: type and text
        return ("error", type(exc).__name__, str(exc))


def _check(values) -> bytes | None:
    """Every property of the module docstring for one tuple of values; returns the C's answer."""
    values = tuple(values)
    got = encode_c(*values)
    try:
        text = wire._usual_state_json(*values)
    except Exception:
        text = None  # the Python fast path raises (a len() of None): the C must not write
    if got is not None:
        assert text is not None, values
        assert got == text.encode("utf-8"), values
    elif text is not None:
        # the C leaves out some usual states (texts to escape, huge ints, non-dict drops...):
        # only those, never a plain one of its own kinds
        pass
    assert _outcome(wire.encode_state_values, values) == _outcome(wire.encode_state_values_py, values)
    return got


# -- the usual state -----------------------------------------------------------------------------

_fin = st.floats(allow_nan=False, allow_infinity=False)
_name = st.text(
    alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x2FFF, blacklist_characters='"\\'),
    max_size=40,
)
_ids = st.lists(st.integers(1, 255), max_size=4, unique=True).map(sorted)


def _vec(n):
    return st.tuples(*[_fin] * n) | st.lists(_fin, min_size=n, max_size=n)


_usual = st.tuples(
    st.integers(1, 255),
    _fin,
    st.sampled_from(["track", "hold", "land", "ready", "failsafe"]) | _name,
    _vec(3),
    _vec(3),
    _vec(4),
    st.none() | _vec(3),
    st.none() | _fin,
    _name,
    st.booleans(),
    st.booleans(),
    st.booleans(),
    _name,
    st.dictionaries(_name, st.integers(0, 2**62), max_size=5),
    st.none() | st.integers(0, 254),
    st.booleans(),
    _ids.map(tuple) | _ids,
    _ids.map(tuple) | _ids,
    st.none() | _vec(2),
)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_usual)
def test_usual_state_is_written_by_the_c_byte_for_byte(values):
    got = _check(values)
    floats = [values[1], *values[3], *values[4], *values[5]]
    overflow = not math.isfinite(sum(floats)) or any(
        v is not None and not math.isfinite(sum(v)) for v in (values[6], values[18])
    )
    if not overflow:
        assert got is not None  # the usual state takes the compiled path


def test_a_tracking_state_takes_the_c():
    v = (
        1, 1797596007.7586744, "track", (0.4, 0.2, 1.5), [10.000000000009095, 0.0, -0.0],
        (0.99, 0.01, 0.02, 0.1), (0.12, 0.34, 1.5), 0.3, "OFFBOARD", True, True, True,
        "peer 3 lost (state stale): dropped", {"flightd/3/state/decode": 2, "é": 1}, 0, False,
        (2, 3, 4), [], [0.05, -0.02],
    )  # fmt: skip
    got = _check(v)
    assert got is not None and got == wire.encode_state(wire.VehicleState(*v))


# -- every unusual kind of value, in every field ------------------------------------------------

_odd_float = st.sampled_from(
    [
        math.nan,
        math.inf,
        -math.inf,
        1e308,
        -1e308,
        _F(1.0),
        np.float64(1.0),
        np.float32(0.5),
        1,
        True,
        None,
        "1.0",
    ]
)
_odd_int = st.sampled_from(
    [True, False, 2**63, -(2**63) - 1, 2**70, _I(3), np.int64(2), 1.0, None, "1", -1, 0]
)
_odd_text = st.sampled_from(
    [
        'a"b',
        "a\\b",
        "line\nbreak",
        "\x00",
        "\x1f",
        "\x7f",
        "\ud800",
        "é€😀",
        _S("track"),
        b"track",
        None,
        1,
        "",
    ]
)
_odd_vec = st.sampled_from(
    [
        None,
        (),
        (1.0, 2.0),
        (1.0, 2.0, 3.0, 4.0, 5.0),
        np.array([1.0, 2.0, 3.0]),
        np.array([1.0, 2.0, 3.0, 4.0]),
        (1.0, math.nan, 3.0),
        (1e308, 1e308, 0.0),
        (1.0, 2, 3.0),
        (_F(1.0), 2.0, 3.0),
        "abc",
        range(3),
        {0: 1.0, 1: 2.0, 2: 3.0},
    ]
)
_odd_ids = st.sampled_from(
    [(3, 2), [2, 2], (2, True), (2.0,), (2**63,), (-5, 1), None, "23", np.array([2, 3]), range(2, 4)]
)
_odd_drops = st.sampled_from(
    [None, [], _D(a=1), {1: 2}, {"a": True}, {"a": 1.0}, {"a": 2**64}, {'a"': 1}, {"\ud800": 1}, {_S("a"): 1}]
)
_ODD = {
    0: _odd_int,
    1: _odd_float,
    2: _odd_text,
    3: _odd_vec,
    4: _odd_vec,
    5: _odd_vec,
    6: _odd_vec,
    7: _odd_float,
    8: _odd_text,
    9: _odd_int,
    10: _odd_int,
    11: _odd_int,
    12: _odd_text,
    13: _odd_drops,
    14: _odd_int,
    15: _odd_int,
    16: _odd_ids,
    17: _odd_ids,
    18: _odd_vec,
}


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_usual, st.lists(st.sampled_from(sorted(_ODD)), min_size=1, max_size=3, unique=True), st.data())
def test_unusual_values_give_the_python_answer(values, fields, data):
    values = list(values)
    for k in fields:
        values[k] = data.draw(_ODD[k])
    _check(values)


def test_oversize_message_is_refused_as_the_python_refuses_it():
    base = list(
        (1, 1.0, "track", (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), None, None, "OFFBOARD",
         True, True, True, "", {}, None, False, (), (), None)
    )  # fmt: skip
    for n in (1000, 3000, 5000):  # about 64 KB lies between: the C grows its buffer, then stops
        values = list(base)
        values[13] = {f"flightd/{k}/state/decode": k for k in range(n)}
        _check(values)
    values = list(base)
    values[12] = "x" * (wire.MAX_PAYLOAD_BYTES + 10)
    assert encode_c(*values) is None
    with pytest.raises(ValueError, match="more than"):
        wire.encode_state_values(*values)


def test_wrong_argument_count_is_a_type_error():
    with pytest.raises(TypeError):
        encode_c(1, 2)
