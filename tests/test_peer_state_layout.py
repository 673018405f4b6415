"""The peer state's fast path (:func:`flightd.io.wire._own_layout_peer_state`, one regular
expression over the layout flightd's own encoder writes) against the full decoder: for every
payload, generated or mutated, :func:`~flightd.io.wire.decode_peer_state` gives exactly what
the full decoder gives (the same values to the bit, the same types) or the same DecodeError,
and the fast path accepts nothing the full decoder refuses. Pure: no I/O.
"""

from __future__ import annotations

import json
import math
import random
import re

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from flightd.errors import DecodeError
from flightd.io import wire
from tests import fuzzing as fz

MANY = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _exact(v):
    """``v`` with every value tagged by its type, floats by their bits (``-0.0`` is not ``0.0``)."""
    if type(v) is float:
        return ("f", v.hex())
    if type(v) is bool:
        return ("b", v)
    if type(v) is int:
        return ("i", v)
    if type(v) is str:
        return ("s", v)
    if type(v) is list:
        return ("l", tuple(map(_exact, v)))
    raise AssertionError(f"unexpected {type(v).__name__} in a PeerStateFields: {v!r}")


def _outcome(decode, payload):
    try:
        got = decode(payload)
    except DecodeError as e:
        return ("error", str(e))
    assert type(got) is wire.PeerStateFields
    return ("ok", tuple(map(_exact, got)))


#: the fast paths: the regular expression and, where it is built, the C matcher
MATCHERS = [wire._regex_peer_state] + ([wire._c_peer_state] if wire._c_peer_state else [])


def fast_path(payload):
    """The fast path's result (None: the full decoder's turn); both matchers must agree."""
    got = [m(payload) for m in MATCHERS]
    exact = [None if g is None else tuple(map(_exact, g)) for g in got]
    assert all(e == exact[0] for e in exact), (payload[:400], got)
    return got[0]


def check_same(payload) -> tuple:
    """decode_peer_state and the full decoder agree on ``payload``; a fast-path result (of
    either matcher) is one the full decoder gives too. Returns the outcome."""
    full = _outcome(wire._decoded_peer_state, payload)
    got = _outcome(wire.decode_peer_state, payload)
    assert got == full, payload[:400]
    fast = fast_path(payload)
    if fast is not None:
        assert full == ("ok", tuple(map(_exact, fast))), payload[:400]
    return full


def test_the_compiled_matcher_is_built():
    if wire._c_peer_state is None:
        pytest.skip("flightd.io._peer_state_c is not built (no C compiler): the regular expression runs")
    assert wire._own_layout_peer_state is wire._c_peer_state
    assert wire._c_peer_state("not bytes") is None and wire._c_peer_state(None) is None


def _usual(**kw) -> wire.VehicleState:
    values = dict(
        vehicle_id=2,
        stamp_s=1797584264.05813,
        mission_state="track",
        position_m=[-0.4367104440048214, 1.433004733688409, 1.5],
        velocity_m_s=[-0.42990142010652266, -0.13298409299760278, 0.0],
        q=[0.8035904006024245, 0.0, 0.0, -0.5951827182131845],
        reference_m=[-0.4267104440048214, 1.423004733688409, 1.5],
        yaw_ref_rad=-1.2749860137128213,
        flight_mode="OFFBOARD",
        armed=True,
        in_air=True,
        healthy=True,
        drops={},
        formation_slot=1,
        peers_active=(1, 3, 4),
        step_m=(0.012, -0.02),
    )
    values.update(kw)
    return wire.VehicleState(**values)


USUAL = wire.encode_state(_usual())


def test_own_encoder_payloads_take_the_fast_path():
    for s in (
        _usual(),
        _usual(reference_m=None, yaw_ref_rad=None, step_m=None, formation_slot=None),
        _usual(drops={"mocap/uav2/pose": 3, "mocap/uav2/pose:too_fast": 3}, last_error="lost: x"),
        _usual(peers_active=(), peers_avoided=(255,), formation_slot=254, vehicle_id=255),
        _usual(position_m=[-0.0, 1e-300, 5e-324], stamp_s=0.0, in_air=False, healthy=False),
        _usual(mission_state="x" * wire.MAX_NAME_CHARS, flight_mode=""),
    ):
        p = wire.encode_state(s)
        fast = fast_path(p)
        assert fast is not None, p
        assert check_same(p)[0] == "ok"
        assert tuple(map(_exact, fast)) == tuple(map(_exact, wire._decoded_peer_state(p)))
        assert type(wire.decode_peer_state(p)) is wire.PeerStateFields
    # what the state publisher sends: the same bytes from plain values
    p = wire.encode_state_values(
        2, 1.5, "track", [1.0, 2.0, 1.5], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], None, None,
        "OFFBOARD", True, True, True, "", {}, 1, False, [3], [], None,
    )  # fmt: skip
    assert fast_path(p) is not None


def test_fast_path_result_fields():
    got = wire.decode_peer_state(USUAL)
    assert got.vehicle_id == 2 and got.mission_state == "track" and got.in_air and got.healthy
    assert got.position_m == [-0.4367104440048214, 1.433004733688409, 1.5]
    norm = math.sqrt(sum(x * x for x in [0.8035904006024245, 0.0, 0.0, -0.5951827182131845]))
    assert got.q == [x / norm for x in [0.8035904006024245, 0.0, 0.0, -0.5951827182131845]]
    full = wire.decode_state(USUAL)
    assert got.position_m == full.position_m.tolist() and got.q == full.q.tolist()


def _sub(payload: bytes, old: bytes, new: bytes) -> bytes:
    assert old in payload, old
    return payload.replace(old, new, 1)


#: edits of the usual payload that the fast path must leave to the full decoder, each of which
#: the full decoder accepts (``ok``) or refuses (``error``)
EDITS = [
    (b'"stamp_s":1797584264.05813', b'"stamp_s":1797584264', "ok"),  # an integer where a float goes
    (b'"stamp_s":1797584264.05813', b'"stamp_s":17975842640581300000000000.0', "ok"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":1.797584264e+300', "ok"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":1e400', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":-1e999', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":' + b"9" * 400 + b".0", "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":NaN', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":Infinity', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":01.5', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":1.', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":.5', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":+1.5', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":1e', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":"1.5"', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":true', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s":1_0.5', "error"),
    (b'"stamp_s":1797584264.05813', b'"stamp_s": 1.5', "ok"),  # whitespace
    (b'"position_m":[', b'"position_m": [', "ok"),
    (b"{", b" {", "ok"),
    (b"]}", b"]}\n", "ok"),
    (b"]}", b"]} x", "error"),
    (b'"v":1,', b'"v":1.0,', "error"),
    (b'"v":1,', b'"v":2,', "error"),
    (b'"v":1,', b'"v":true,', "error"),
    (b'"v":1,', b"", "error"),
    (b'"vehicle_id":2', b'"vehicle_id":02', "error"),
    (b'"vehicle_id":2', b'"vehicle_id":256', "error"),
    (b'"vehicle_id":2', b'"vehicle_id":0', "error"),
    (b'"vehicle_id":2', b'"vehicle_id":2.0', "error"),
    (b'"vehicle_id":2', b'"vehicle_id":true', "error"),
    (b'"vehicle_id":2', b'"vehicle_id":2,"vehicle_id":2', "error"),  # a duplicate key
    (b'"mission_state":"track"', b'"mission_state":"tr\\u0061ck"', "ok"),  # an escape
    (b'"mission_state":"track"', b'"mission_state":"\\ud800"', "error"),  # a lone surrogate
    (b'"mission_state":"track"', b'"mission_state":"\\ud83d\\ude00"', "ok"),  # a pair
    (b'"mission_state":"track"', b'"mission_state":"tr\\nack"', "error"),
    (b'"mission_state":"track"', b'"mission_state":"tr\tack"', "error"),  # a raw control character
    (b'"mission_state":"track"', b'"mission_state":"tr\x7fack"', "error"),
    (b'"mission_state":"track"', b'"mission_state":"tr\\"ack"', "ok"),
    (b'"mission_state":"track"', '"mission_state":"trück"'.encode(), "ok"),
    (b'"mission_state":"track"', b'"mission_state":"tr\xffck"', "error"),  # not UTF-8
    (b'"mission_state":"track"', b'"mission_state":"' + b"x" * 65 + b'"', "error"),
    (b'"mission_state":"track"', b'"mission_state":null', "error"),
    (b'"flight_mode":"OFFBOARD"', b'"flight_mode":"' + b"x" * 65 + b'"', "error"),
    (b'"flight_mode":"OFFBOARD"', b'"flight_mode":"\\u0000"', "error"),
    (b'"last_error":""', b'"last_error":"\\ud800"', "error"),
    (b'"last_error":""', b'"last_error":"a\\nb"', "ok"),
    (b'"last_error":""', b'"last_error":"' + b"x" * 300 + b'"', "ok"),
    (b'"position_m":[-0.4367104440048214,', b'"position_m":[-0.0,', "ok"),
    (b'"position_m":[-0.4367104440048214,', b'"position_m":[-0,', "ok"),
    (b'"position_m":[-0.4367104440048214,', b'"position_m":[1E-5,', "ok"),
    (b'"position_m":[-0.4367104440048214,', b'"position_m":[1e+099,', "ok"),
    (b'"position_m":[-0.4367104440048214,', b'"position_m":[1e-99999,', "ok"),
    (b'"position_m":[-0.4367104440048214,', b'"position_m":[2e308,', "error"),
    (b'"position_m":[-0.4367104440048214,', b'"position_m":[', "error"),
    (b'"position_m":[-0.4367104440048214,', b'"position_m":[1.0,1.0,', "error"),
    (b'"velocity_m_s":[-0.42990142010652266,', b'"velocity_m_s":[1e999,', "error"),
    (b'"velocity_m_s":[-0.42990142010652266,', b'"velocity_m_s":[9e99,', "ok"),
    (b'"velocity_m_s":[-0.42990142010652266,', b'"velocity_m_s":[1,', "ok"),
    (b'"velocity_m_s":[-0.42990142010652266,', b'"velocity_m_s":[null,', "error"),
    (b'"q":[0.8035904006024245,', b'"q":[0.9,', "error"),  # norm not 1
    (b'"q":[0.8035904006024245,', b'"q":[0.80359,', "ok"),  # within 1e-2: renormalised
    (b'"q":[0.8035904006024245,', b'"q":[1,', "error"),
    (b'"q":[0.8035904006024245,', b'"q":[1e999,', "error"),
    (b'"reference_m":[-0.4267104440048214,1.423004733688409,1.5]', b'"reference_m":null', "ok"),
    (b'"reference_m":[-0.4267104440048214,', b'"reference_m":[1e400,', "error"),
    (b'"yaw_ref_rad":-1.2749860137128213', b'"yaw_ref_rad":null', "ok"),
    (b'"yaw_ref_rad":-1.2749860137128213', b'"yaw_ref_rad":-1e400', "error"),
    (b'"yaw_ref_rad":-1.2749860137128213', b'"yaw_ref_rad":-1', "ok"),
    (b'"armed":true', b'"armed":1', "error"),
    (b'"in_air":true', b'"in_air":True', "error"),
    (b'"healthy":true', b'"healthy":false', "ok"),
    (b'"drops":{}', b'"drops":{"a":1,"a":2}', "error"),  # a duplicate counter
    (b'"drops":{}', b'"drops":{"a":1,"b":2}', "ok"),
    (b'"drops":{}', b'"drops":{"a":9223372036854775807}', "ok"),
    (b'"drops":{}', b'"drops":{"a":9223372036854775808}', "error"),
    (b'"drops":{}', b'"drops":{"a":-1}', "error"),
    (b'"drops":{}', b'"drops":{"a":1.0}', "error"),
    (b'"drops":{}', b'"drops":{"\\ud800":1}', "error"),
    (b'"drops":{}', b'"drops":{"\\u0061":1,"a":1}', "error"),  # a duplicate behind an escape
    (b'"drops":{}', b'"drops":[]', "error"),
    (b'"formation_slot":1', b'"formation_slot":255', "error"),
    (b'"formation_slot":1', b'"formation_slot":254', "ok"),
    (b'"formation_slot":1', b'"formation_slot":null', "ok"),
    (b'"formation_slot":1', b'"formation_slot":-0', "ok"),
    (b'"formation_slot":1', b'"formation_slot":00', "error"),
    (b'"peers_active":[1,3,4]', b'"peers_active":[4,3,1]', "ok"),
    (b'"peers_active":[1,3,4]', b'"peers_active":[1,256]', "error"),
    (b'"peers_active":[1,3,4]', b'"peers_active":[0]', "error"),
    (b'"peers_active":[1,3,4]', b'"peers_active":[1.0]', "error"),
    (b'"peers_active":[1,3,4]', b'"peers_active":[1,]', "error"),
    (b',"peers_active":[1,3,4]', b"", "ok"),  # optional
    (b',"step_m":[0.012,-0.02]', b"", "ok"),
    (b'"step_m":[0.012,-0.02]', b'"step_m":[0.012]', "error"),
    (b'"step_m":[0.012,-0.02]', b'"step_m":[0.012,1e309]', "error"),
    (b'"target_lost":false', b'"target_lost":null', "error"),
    (b'"target_lost":false', b'"target_lost":false,"extra":1', "error"),
    (b'"target_lost":false', b'"target_lost":false,"target_lost":true', "error"),
]


@pytest.mark.parametrize(("old", "new", "want"), EDITS)
def test_edits_go_to_the_full_decoder(old, new, want):
    p = _sub(USUAL, old, new)
    assert check_same(p)[0] == want
    if want == "error":
        assert fast_path(p) is None


def test_key_order_and_oversize_go_to_the_full_decoder():
    o = json.loads(USUAL)
    moved = dict(reversed(list(o.items())))
    p = json.dumps(moved, separators=(",", ":")).encode()
    assert fast_path(p) is None and check_same(p)[0] == "ok"
    big = _sub(USUAL, b'"last_error":""', b'"last_error":"' + b"x" * wire.MAX_PAYLOAD_BYTES + b'"')
    assert fast_path(big) is None and check_same(big)[0] == "error"
    many = wire.encode_state(_usual(drops={f"k{i}": i for i in range(80)}))
    # more counters than the C matcher compares: it leaves them to the full decoder
    assert wire.decode_peer_state(many) == wire._decoded_peer_state(many) == wire._regex_peer_state(many)
    if wire._c_peer_state is not None:
        assert wire._c_peer_state(many) is None
        few = wire.encode_state(_usual(drops={f"k{i}": i for i in range(64)}))
        assert wire._c_peer_state(few) == wire._regex_peer_state(few) is not None
    dup = _sub(
        USUAL, b'"drops":{}', b'"drops":{' + b",".join(b'"k%d":1' % i for i in range(60)) + b',"k3":2}'
    )
    assert check_same(dup)[0] == "error"
    for kind in (bytearray, memoryview):
        assert check_same(kind(USUAL))[0] == "ok"
        assert fast_path(kind(USUAL)) is not None
    # a memoryview that ends inside a number: nothing is read beyond it
    cut = USUAL.index(b"1.5") + 3
    assert check_same(memoryview(USUAL)[:cut])[0] == "error"


ascii_names = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=64)
any_names = st.one_of(
    ascii_names,
    st.text(st.characters(codec="utf-8").filter(str.isprintable), max_size=70),
    st.sampled_from(['a"b', "a\\b", "x" * 64, "x" * 65, "\x7f", "é"]),
)
#: floats on every edge of the number grammar: repr's switch to exponents, sub-normals, -0.0
edge_floats = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False),
    st.floats(-1e12, 1e12),
    st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 1e16, 9999999999999998.0, 1e-5, 1e-4, 1e22, 1e99, 1e100]),
    st.sampled_from([1.7976931348623157e308, 2.2250738585072014e-308, 0.1, 1.5, 123456789012345678.0]),
)
vec3 = st.lists(edge_floats, min_size=3, max_size=3)
ids = st.lists(st.integers(1, 255), max_size=5, unique=True).map(tuple)


@st.composite
def layout_states(draw) -> wire.VehicleState:
    """States as flightd's encoder writes them, with values on the fast path's edges."""
    q = draw(
        st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: sum(x * x for x in v) > 0.1)
    )
    n = math.sqrt(sum(x * x for x in q))
    q = [x / n for x in q]
    if draw(st.booleans()):  # off unit norm, on both sides of the tolerance
        k = draw(st.sampled_from([1.0 + 1e-2, 1.0 - 1e-2, 1.0 + 0.99e-2, 1.0 + 1.01e-2, 1.5, 0.999]))
        q = [x * k for x in q]
    return wire.VehicleState(
        vehicle_id=draw(st.integers(1, 255)),
        stamp_s=draw(edge_floats),
        mission_state=draw(any_names),
        position_m=draw(vec3),
        velocity_m_s=draw(vec3),
        q=q,
        reference_m=draw(st.none() | vec3),
        yaw_ref_rad=draw(st.none() | edge_floats),
        flight_mode=draw(any_names),
        armed=draw(st.booleans()),
        in_air=draw(st.booleans()),
        healthy=draw(st.booleans()),
        last_error=draw(st.one_of(ascii_names, st.text(max_size=80))),
        drops=draw(
            st.dictionaries(
                st.one_of(ascii_names, st.text(max_size=20)),
                st.one_of(st.integers(0, 10**18), st.sampled_from([10**18 - 1, 2**63 - 1])),
                max_size=4,
            )
        ),
        formation_slot=draw(st.none() | st.integers(0, 254)),
        target_lost=draw(st.booleans()),
        peers_active=draw(ids),
        peers_avoided=draw(ids),
        step_m=draw(st.none() | st.lists(edge_floats, min_size=2, max_size=2)),
    )


def _plain(s: str) -> bool:
    return s.isascii() and s.isprintable() and '"' not in s and "\\" not in s


def _grammar_float(x: float) -> bool:
    """``repr(x)`` is a float the fast path's grammar takes (at most 20 integer digits and an
    exponent below 100)."""
    m = re.fullmatch(r"-?([0-9]+)(\.[0-9]+)?(e([-+])([0-9]+))?", repr(float(x)))
    assert m is not None, repr(x)
    return len(m.group(1)) <= 20 and (m.group(3) is None or m.group(4) == "-" or int(m.group(5)) < 100)


@MANY
@given(layout_states())
@example(_usual())
def test_generated_states_decode_the_same(s):
    p = wire.encode_state(s)
    outcome = check_same(p)
    floats = [s.stamp_s, *s.position_m, *s.velocity_m_s, *s.q]
    floats += [] if s.reference_m is None else list(s.reference_m)
    floats += [] if s.step_m is None else list(s.step_m)
    floats += [] if s.yaw_ref_rad is None else [s.yaw_ref_rad]
    usual = (
        outcome[0] == "ok"
        and all(map(_grammar_float, floats))
        and all(map(_plain, (s.mission_state, s.flight_mode, s.last_error, *s.drops)))
        and all(v < 10**18 for v in s.drops.values())
    )
    assert (fast_path(p) is not None) == usual, p


#: pieces that move a payload across the fast path's boundary
TOKENS = [
    b" ", b"\n", b"\t", b"\\u0041", b"\\ud800", b'\\"', b"\\\\", b"\x7f", b"\xc3\xa9", b"\xff",
    b"e", b"E", b"e+", b"e-", b"E+099", b"e100", b"e400", b"-", b"+", b"0", b"00", b".", b".0",
    b"-0.0", b"1e-400", b"9" * 25, b"1" * 400, b"NaN", b"Infinity", b"true", b"null", b"1,",
    b'"vehicle_id":2,', b'"v":1,', b'"drops":{"a":1},', b'"a":1,"a":2', b'"a":1', b"{}", b"[]",
    b",", b":", b'"', b"[", b"]", b"{", b"}",
]  # fmt: skip


@st.composite
def mutated(draw) -> bytes:
    s = draw(layout_states())
    b = bytearray(wire.encode_state(s))
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(b)))
        op = draw(st.integers(0, 3))
        if op == 0:
            b[i:i] = draw(st.sampled_from(TOKENS))
        elif op == 1 and i < len(b):
            del b[i : i + draw(st.integers(1, 4))]
        elif op == 2 and i < len(b):
            b[i] = draw(st.integers(0, 255))
        else:
            b[i : i + 1] = draw(st.sampled_from(TOKENS))
    return bytes(b)


@MANY
@given(mutated())
def test_mutated_payloads_decode_the_same(p):
    check_same(p)


def test_byte_mutations_decode_the_same():
    seeds = [USUAL, wire.encode_state(_usual(drops={"a": 1, "bb": 22}, reference_m=None))]
    seeds += fz.state_seeds()
    mut = fz.Mutator(random.Random(15), seeds, TOKENS + fz.JSON_TOKENS)
    fast = 0
    for _ in range(4000):
        p = mut.mutate()
        check_same(p)
        fast += fast_path(p) is not None
    assert fast > 0  # some mutations stay in the layout (a digit for a digit)
